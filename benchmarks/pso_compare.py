"""Paired comparison of the PSO sampler against FastSLAM 1.0 (and others) with the offline engine.

Every variant runs on the same seeds, so for a given seed all see the same noisy controls and scans
(the simulator's noise depends on the seed alone, common/rng.py). Runs are sequential in this one
process: the timing column is then per run on one core. The measured tables are in the docstring of
services/pose_filter/pso.py; they come from::

    nice -n 10 python3 benchmarks/pso_compare.py --seeds 30 --particles 5 \\
        --variants fastslam1 pso-paper pso-corrected fastslam2
    nice -n 10 python3 benchmarks/pso_compare.py --seeds 10 --particles 20 --known-map \\
        --variants fastslam1 fastslam2 pso-paper pso-corrected

Variants: ``fastslam1``, ``fastslam2``, ``pso-paper``, ``pso-corrected`` (the PSO sampler with that
weighting rule). The table gives, per variant, the median and quartiles of ``rmse_position_m``, the
runs over 10 m, the win rate against the first variant (paired by seed, strictly lower RMSE), a
Wilcoxon signed-rank p-value of the paired differences, the median number of scans the swarm fired
on, and the median wall time per run.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.studies.paired import Column, median_of, paired_table
from swarmslam.common.tools.offline import run_offline
from swarmslam.common.world import bailey_map


def filter_for(name: str, args: argparse.Namespace) -> Any:
    """The FilterConfig of variant ``name`` (``pso-paper`` = PSO sampler with paper weights)."""
    common = {"particles": args.particles, "known_map": args.known_map}
    if name.startswith("pso-"):
        return make_filter_config(
            "pso",
            weighting=name.removeprefix("pso-"),
            swarms=args.swarms,
            pso_threshold_quantile=args.quantile,
            pso_max_iter=args.max_iter,
            **common,
        )
    return make_filter_config(name, **common)


def run_one(name: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    """One offline run: its summary plus the wall time in seconds."""
    cfg = RunConfig(
        run_id=f"{name}-{seed}",
        seed=seed,
        world=args.world,
        scenario=load_scenario(args.scenario),
        filter=filter_for(name, args),
    )
    t0 = time.perf_counter()
    summary = run_offline(cfg)
    return {**summary, "wall_s": time.perf_counter() - t0}


def table(results: dict[str, list[dict[str, Any]]]) -> str:
    """Median, quartiles, runs > 10 m, win rate and paired test against the first variant."""
    cols = [
        Column("fired", 7, ".0f", median_of("pso_fired_scans")),
        Column("resamp", 7, ".0f", median_of("resamples")),
        Column("wall s", 8, ".2f", median_of("wall_s")),
    ]
    return paired_table(results, columns=cols)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="number of seeds (1..N)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--particles", type=int, default=5)
    ap.add_argument("--variants", nargs="+", default=["fastslam1", "pso-paper", "pso-corrected"])
    ap.add_argument("--known-map", action="store_true", help="mapper starts from the true landmarks")
    ap.add_argument("--swarms", type=int, default=1)
    ap.add_argument("--quantile", type=float, default=None, help="PSO stop threshold χ² quantile")
    ap.add_argument("--max-iter", type=int, default=None, help="PSO iteration cap")
    ap.add_argument("--scenario", default="bailey")
    ap.add_argument("--world", help="world file (default Bailey's map in the data folder, $SWARMSLAM_DATA)")
    ap.add_argument("--json", default=None, help="also write every run's summary to this file")
    args = ap.parse_args(argv)
    args.world = args.world or str(bailey_map())
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results: dict[str, list[dict[str, Any]]] = {v: [] for v in args.variants}
    for seed in seeds:
        for name in args.variants:
            r = run_one(name, seed, args)
            results[name].append(r)
            print(
                f"seed {seed:>3} {name:<15} rmse {r['rmse_position_m']:7.2f} m  "
                f"fired {r.get('pso_fired_scans', 0):>4}  {r['wall_s']:6.2f} s",
                flush=True,
            )
    print()
    print(
        f"rmse_position_m, {args.scenario}, {args.particles} particles, seeds {seeds.start}..{seeds.stop - 1}"
        f"{', known map' if args.known_map else ''}; win/p against {args.variants[0]}"
    )
    print(table(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1, default=float)


if __name__ == "__main__":
    main()
