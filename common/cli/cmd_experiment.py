"""``swarmslam experiment``: Monte Carlo runs of several variants and scenarios, offline, on Dask.

The library function is ``common.studies.experiment.run_experiment``; this module turns the options
(or a named preset with options on top) into run specs and prints what happened.
"""

from __future__ import annotations

import argparse
from typing import Any

from swarmslam.common.cli.options import warnings_to_stderr
from swarmslam.common.config import VARIANTS
from swarmslam.common.studies.dask_runner import SCHEDULER_ENV
from swarmslam.common.studies.experiment import (
    DIVERGENCE_BOUND_M,
    EXPERIMENT_FILE,
    PRESETS,
    RESULTS_CSV,
    RESULTS_PARQUET,
    RUNS_DIR,
    TRACES_DIR,
    make_specs,
    run_experiment,
)


def name_list(text: str) -> list[str]:
    """A comma-separated list of names."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError("give at least one name")
    return items


def int_list(text: str) -> list[int]:
    """A comma-separated list of positive integers."""
    try:
        items = [int(t) for t in name_list(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, not {text!r}") from None
    if any(m < 1 for m in items):
        raise argparse.ArgumentTypeError("the numbers must be positive")
    return items


def register(sub: Any) -> None:
    presets = "; ".join(f"{p.name}: {p.description} ({p.runs} runs)" for p in PRESETS.values())
    p = sub.add_parser(
        "experiment",
        help="Monte Carlo runs of several variants, scenarios and particle counts, offline and in parallel",
        description="Run every combination of --scenario, --variants, --particles (and --weighting) over seeds "
        "SEED0 .. SEED0 + RUNS - 1 (and every world of --worlds), each through the services' own step functions "
        "in one process (no bus), as tasks on Dask distributed: a local cluster of --workers processes started "
        f"here, or the workers of the scheduler at --scheduler (or ${SCHEDULER_ENV}); with a progress bar and an "
        "ETA. A run that kills its worker is retried on another; one that kills workers again and again is "
        "recorded as failed. Each finished run is stored in "
        f"DIR/{RUNS_DIR}/<key>.json (configuration, metrics, wall time, or the error of a failed run) and "
        f"DIR/{TRACES_DIR}/<key>.npz (per-scan errors, 2-sigma bounds, NEES, R, paths, final map); a rerun skips "
        f"the stored runs (failed ones are retried), so an interrupted experiment resumes. Afterwards "
        f"DIR/{RESULTS_PARQUET} and DIR/{RESULTS_CSV} hold one row per stored run (with the source revision that "
        f"made it), and DIR/{EXPERIMENT_FILE} the settings and wall time of each invocation (one that was "
        "interrupted stays listed as unfinished). The simulator's noise depends on the seed alone, so runs "
        "with the same seed are paired. Exits 1 when a run failed (its error is stored, and the next invocation "
        "retries it). Render the figures and verdicts with 'swarmslam report DIR'. "
        f"Presets: {presets}.",
    )
    p.add_argument(
        "--preset", choices=sorted(PRESETS), help="a named suite; the list options below replace its own lists"
    )
    p.add_argument(
        "--scenario",
        type=name_list,
        metavar="LIST",
        help="comma-separated scenario presets or preset .json files (see 'swarmslam scenarios'); default paper",
    )
    p.add_argument(
        "--variants",
        type=name_list,
        metavar="LIST",
        help=f"comma-separated filter variants out of {', '.join(VARIANTS)}, and the smoother's isam2 and batch "
        "(run once per scenario and seed, whatever --particles; the report compares every filter with them); "
        "default fastslam1,fastslam2,nf-pso",
    )
    p.add_argument("--particles", type=int_list, metavar="LIST", help="comma-separated particle counts; default 5,20")
    p.add_argument(
        "--weighting",
        type=name_list,
        metavar="paper|corrected",
        help="PSO weighting rule(s), comma-separated: the paper's likelihood weights or the importance-corrected "
        "ones; applies to the PSO variants only (the others run once); default paper",
    )
    p.add_argument("--runs", type=int, metavar="N", help="seeds per configuration; default the preset's, else 10")
    p.add_argument("--seed0", type=int, default=1, metavar="S", help="first seed (default 1)")
    p.add_argument(
        "--world",
        metavar="FILE",
        help="world: Bailey's .mat, a JSON world or a shipped one (default, small); default Bailey's map, "
        "bailey/example_webmap.mat in the data folder ($SWARMSLAM_DATA, else shared/data beside the checkout)",
    )
    p.add_argument(
        "--worlds",
        metavar="FAMILY:N",
        help="run on N generated worlds of a family instead of --world (see 'swarmslam world generate --help'); "
        "they are generated in memory from --world-seed, identified by their content hash, and written to DIR/worlds/",
    )
    p.add_argument("--world-seed", type=int, default=1, metavar="S", help="seed of the --worlds family (default 1)")
    p.add_argument("--loops", type=int, metavar="L", help="laps of the waypoint loop instead of the scenarios' own")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder (created; reused to resume)")
    p.add_argument(
        "--workers",
        type=int,
        metavar="W",
        help="worker processes of the local Dask cluster, one thread each with BLAS and OpenMP single-threaded "
        "(default: this machine's CPUs; 0: run in this process, without Dask, for debugging); ignored with --scheduler",
    )
    p.add_argument(
        "--scheduler",
        metavar="tcp://HOST:8786",
        help=f"submit the runs to this Dask scheduler's workers instead of a local cluster (default ${SCHEDULER_ENV} "
        "if set); the workers need this swarmslam version installed, no data files: each task carries its world",
    )
    p.add_argument(
        "--divergence-bound",
        type=float,
        default=DIVERGENCE_BOUND_M,
        metavar="M",
        help=f"a run diverged when its final position error exceeds M metres (default {DIVERGENCE_BOUND_M:g})",
    )
    p.add_argument("--no-retry", action="store_true", help="keep stored failed runs instead of running them again")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    preset = PRESETS[args.preset] if args.preset else None
    scenarios = args.scenario or (list(preset.scenarios) if preset else ["paper"])
    variants = args.variants or (list(preset.variants) if preset else ["fastslam1", "fastslam2", "nf-pso"])
    particles = args.particles or (list(preset.particles) if preset else [5, 20])
    runs = args.runs if args.runs is not None else (preset.runs if preset else 10)
    loops = args.loops if args.loops is not None else (preset.loops if preset else None)
    specs = make_specs(scenarios, variants, particles, runs, args.seed0, args.weighting or ["paper"])
    n_worlds = 1
    if args.worlds:
        from swarmslam.common.studies.worlds import parse_family

        if args.world:
            print("swarmslam experiment: give --world or --worlds, not both")
            return 2
        try:
            n_worlds = parse_family(args.worlds)[1]
        except ValueError as exc:
            print(f"swarmslam experiment: --worlds: {exc}")
            return 2
    where = f" x {n_worlds} worlds of {args.worlds}" if args.worlds else ""
    print(
        f"swarmslam experiment: {len(specs) * n_worlds} runs ({', '.join(scenarios)} x {', '.join(variants)} x "
        f"{', '.join(map(str, particles))} particles x {runs} seeds from {args.seed0}{where}) into {args.out}"
    )
    with warnings_to_stderr("experiment"):
        res = run_experiment(
            specs,
            args.out,
            world=args.world,
            worlds=args.worlds,
            world_seed=args.world_seed,
            loops=loops,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=not args.quiet,
            divergence_bound_m=args.divergence_bound,
            retry_failed=not args.no_retry,
            label=args.preset or "",
        )
    print(f"  world        {res.world}")
    if res.world_note:
        print(f"  note         {res.world_note}")
    print(f"  ran          {res.ran} ({res.failed} failed) in {res.wall_s:.1f} s; skipped {res.skipped} stored")
    for key, err in res.failures[:10]:
        print(f"  FAILED       {key}: {err}")
    if len(res.failures) > 10:
        print(f"  ...          {len(res.failures) - 10} more failures in {res.results_csv}")
    print(f"  results      {res.results_parquet or '(pyarrow missing: no parquet)'}, {res.results_csv}")
    print(f"  report       swarmslam report {args.out}")
    return 1 if res.failed else 0
