"""Filters with Bailey's linear-space weights against the same filters in log space, paired by seed.

Bailey's FastSLAM code multiplies the particle weights by raw likelihoods in linear space and
normalises them by their sum. When every particle's product underflows, the sum is
0, the weights become NaN, Neff is NaN, and the filter never resamples again. This script emulates
that arithmetic. It swaps ``services.pose_filter.weights.normalise`` for a linear-space version in
this process only, so every other part of the filters is the shipped code. It then runs each
variant on the same seeds in both arithmetics.

The error is ``best_rmse_position_m``, the highest-weight particle's, which is Bailey's estimate:
with NaN weights the weighted mean is undefined, and argmax picks the first particle. This is the
experiment behind the README's finding that the paper's PSO gain at 5 particles appears only against
a baseline with underflowing weights. Example::

    python3 benchmarks/bailey_weights.py --seeds 30 --particles 5 --variants fastslam1 pso fastslam2
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np

from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.studies.paired import Column, median_of, paired_table
from swarmslam.common.tools.offline import run_offline
from swarmslam.common.world import bailey_map
from swarmslam.services.pose_filter import weights as W


def normalise_linear(logw: np.ndarray) -> np.ndarray:
    """Bailey's normalisation: the weights in linear space divided by their sum (NaN once all underflow)."""
    with np.errstate(all="ignore"):
        w = np.exp(logw)
        return np.log(w / np.sum(w))


@contextlib.contextmanager
def linear_weights(on: bool) -> Iterator[None]:
    """Within the block, the pose filter normalises its weights in linear space (when ``on``)."""
    saved = W.normalise
    if on:
        W.normalise = normalise_linear
    try:
        yield
    finally:
        W.normalise = saved


def run_one(variant: str, seed: int, args: argparse.Namespace, linear: bool) -> dict[str, Any]:
    """One offline run in the chosen arithmetic: the best-particle error and the resampling count."""
    cfg = RunConfig(
        run_id=f"{variant}-{seed}",
        seed=seed,
        world=args.world,
        scenario=load_scenario(args.scenario),
        filter=make_filter_config(variant, particles=args.particles),
    )
    with linear_weights(linear):
        s = run_offline(cfg)
    return {"error": s["best_rmse_position_m"], "resamples": s["resamples"]}


def table(results: dict[tuple[str, str], list[dict[str, Any]]], baseline: str) -> str:
    """Per arithmetic and variant: median, runs over 10 m, resamplings, and the paired test against the baseline."""
    groups = {f"{arith} {variant}": rs for (arith, variant), rs in results.items()}
    return paired_table(
        groups,
        error="error",
        baseline=lambda name: f"{name.split()[0]} {baseline}",
        columns=[Column("resamp", 8, ".0f", median_of("resamples"))],
        label="weights variant",
        label_width=20,
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=30, help="number of seeds (first-seed .. first-seed + N - 1)")
    ap.add_argument("--first-seed", type=int, default=1, help="first seed (default 1)")
    ap.add_argument("--particles", type=int, default=5, help="particles per filter (default 5)")
    ap.add_argument(
        "--variants", nargs="+", default=["fastslam1", "pso", "fastslam2"], help="variants; the first is the baseline"
    )
    ap.add_argument("--scenario", default="bailey", help="scenario preset (default bailey)")
    ap.add_argument("--world", help="world file (default Bailey's map in the data folder, $SWARMSLAM_DATA)")
    args = ap.parse_args(argv)
    args.world = args.world or str(bailey_map())
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results: dict[tuple[str, str], list[dict[str, Any]]] = {
        (a, v): [] for a in ("log", "linear") for v in args.variants
    }
    for seed in seeds:
        for arith in ("log", "linear"):
            for v in args.variants:
                r = run_one(v, seed, args, linear=arith == "linear")
                results[(arith, v)].append(r)
                print(
                    f"seed {seed:>3} {arith:<7}{v:<11} best-particle rmse {r['error']:7.2f} m  "
                    f"resamples {r['resamples']}",
                    flush=True,
                )
    print(
        f"\nbest_rmse_position_m, {args.scenario}, {args.particles} particles, seeds {seeds.start}..{seeds.stop - 1}; "
        f"win/p against {args.variants[0]} in the same arithmetic"
    )
    print(table(results, args.variants[0]))


if __name__ == "__main__":
    main()
