"""The paper's claims (a) and (b) over many generated worlds: the study of docs/results/worlds.md.

``--study full`` is the benchmark-sized study: 30 worlds of the ``loops`` family x 10 seeds, Bailey's
sensor (scenario ``bailey``, 2 laps), FastSLAM 1.0, FastSLAM 2.0 and NF-PSO at 5 and 20 particles,
and the PSO with both weighting rules at 5: 2,400 runs, some hours of CPU, resumable (rerun the same
command to continue). ``--study claims`` tests claims (c) and (d) on the first 10 of those worlds in
their own scenarios (``paper-lownoise``, ``paper-wrong-r``: the paper's sensor, range 20 m), FastSLAM
1.0 against NF-PSO at 5 particles, 10 seeds: 400 runs (claim (e), consistency, is read from the full
study's runs). ``--study small`` is the one measured here: 6 worlds x 5 seeds, FastSLAM 1.0
against the PSO at 5 particles, one lap. Both end with ``swarmslam report`` on the folder, whose
"Many worlds" section holds the per-world and pooled verdicts::

    python3 benchmarks/worlds_study.py --study small --out /tmp/worlds-small
    python3 benchmarks/worlds_study.py --study full --out /tmp/worlds-full [--scheduler tcp://HOST:8786]
    python3 benchmarks/worlds_study.py --study claims --out /tmp/worlds-claims

The script builds the FastSLAM/NF-PSO specs and the PSO specs apart, so that only the PSO runs with
both weighting rules (``swarmslam experiment --weighting paper,corrected`` would apply both to
NF-PSO too).
"""

from __future__ import annotations

import argparse
import json
import time

from swarmslam.common.studies.experiment import make_specs, run_experiment
from swarmslam.common.studies.report import build_report

STUDIES = {
    "full": {"worlds": "loops:30", "runs": 10, "loops": None},
    "claims": {"worlds": "loops:10", "runs": 10, "loops": None},
    "small": {"worlds": "loops:6", "runs": 5, "loops": 1},
}


CLAIMS_SCENARIOS = ["paper-lownoise", "paper-wrong-r"]
"""Claim (c) reads paper-lownoise, claim (d) paper-wrong-r."""


def specs_for(study: str, scenario: str, runs: int) -> list:
    """The run specs of a study (seed-major, so an interrupted study is already paired)."""
    if study == "claims":
        return make_specs(CLAIMS_SCENARIOS, ["fastslam1", "nf-pso"], [5], runs)
    if study == "small":
        return make_specs([scenario], ["fastslam1", "pso"], [5], runs)
    return make_specs([scenario], ["fastslam1", "fastslam2", "nf-pso"], [5, 20], runs) + make_specs(
        [scenario], ["pso"], [5], runs, weightings=["paper", "corrected"]
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--study", choices=sorted(STUDIES), default="small", help="which study (default small)")
    p.add_argument("--out", required=True, help="output folder (reused to resume)")
    p.add_argument(
        "--scenario", default="bailey", help="scenario of the full and small studies (default bailey: Bailey's sensor)"
    )
    p.add_argument("--world-seed", type=int, default=1, help="seed of the world family (default 1)")
    p.add_argument(
        "--runs",
        type=int,
        metavar="N",
        help="seeds per configuration instead of the study's; rerun with a larger N to add seeds",
    )
    p.add_argument("--workers", type=int, help="local Dask workers (default: this machine's CPUs)")
    p.add_argument("--scheduler", help="a Dask scheduler's address instead of a local cluster")
    args = p.parse_args()
    st = STUDIES[args.study]
    specs = specs_for(args.study, args.scenario, args.runs or st["runs"])
    t0 = time.perf_counter()
    res = run_experiment(
        specs,
        args.out,
        worlds=st["worlds"],
        world_seed=args.world_seed,
        loops=st["loops"],
        workers=args.workers,
        scheduler=args.scheduler,
        label=f"worlds-{args.study}",
    )
    main_scenario = "paper-wrong-r" if args.study == "claims" else args.scenario
    report = build_report(args.out, proposed="pso" if args.study == "small" else None, main_scenario=main_scenario)
    cpu = sum(r.get("cpu_s") or 0.0 for r in res.records)
    print(
        json.dumps(
            {
                "ran": res.ran,
                "skipped": res.skipped,
                "failed": res.failed,
                "wall_s": round(time.perf_counter() - t0, 1),
                "cpu_s_of_runs": round(cpu, 1),
                "report": str(report.path),
            }
        )
    )
    return 1 if res.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
