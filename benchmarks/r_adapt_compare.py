"""Paired comparison of the measurement-noise adaptation rules (static, anfis, covmatch) offline.

Every variant runs on the same seeds, so for a given seed all see the same noisy controls and scans
(common/rng.py). Runs are sequential in this one process. Example (the issue's setting)::

    nice -n 10 python3 benchmarks/r_adapt_compare.py --seeds 20 --particles 20 --plot r_over_time.png
    nice -n 10 python3 benchmarks/r_adapt_compare.py --seeds 10 --known-map
    nice -n 10 python3 benchmarks/r_adapt_compare.py --seeds 10 --variants static anfis anfis-innovation

Variants: ``static`` (FastSLAM 1.0, R fixed at the scenario's filter value), ``anfis`` and
``covmatch`` (FastSLAM 1.0 with that rule, ``FilterConfig.r_statistic`` = paired); a suffix
``-innovation`` selects the paper's raw innovation statistic instead (services/mapper/anfis_r.py).
``static-true`` is the control: static R, but set to the simulator's true R from the start (what an
adaptation that reaches the truth would end at), so it shows what reaching the truth is worth.
The first table gives the final R as standard deviations (median and quartiles over seeds) and
its relative error against the truth, |σ̂/σ - 1| (median, and the runs within 15 % on both
elements); the second ``rmse_position_m`` with the win rate and a Wilcoxon signed-rank p-value
against the first variant, paired by seed. ``--plot`` draws σr and σθ over time (median and
quartiles over seeds) from the per-scan map messages.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Any

import numpy as np

from swarmslam.common.config import FilterConfig, RunConfig, load_scenario, make_filter_config
from swarmslam.common.studies.paired import Column, median_of, paired_table
from swarmslam.common.tools.offline import run_offline
from swarmslam.common.world import bailey_map

RULES = {"static": "fastslam1", "anfis": "anfis", "covmatch": "covmatch"}


def filter_for(name: str, args: argparse.Namespace) -> FilterConfig:
    """The FilterConfig of variant ``name`` (``anfis-innovation``: anfis on raw innovations)."""
    if name == "static-true":
        return make_filter_config("fastslam1", particles=args.particles, known_map=args.known_map)
    rule, _, statistic = name.partition("-")
    if rule not in RULES or statistic not in ("", "paired", "innovation"):
        raise SystemExit(f"unknown variant {name!r}: use static, anfis or covmatch, optionally -innovation")
    return make_filter_config(
        RULES[rule],
        particles=args.particles,
        known_map=args.known_map,
        window=args.window,
        anfis_learning_rate=args.learning_rate,
        anfis_gain=args.gain,
        r_statistic=statistic or None,
    )


def run_one(name: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    """One offline run: its summary, wall time, and R per scan as (t, σr m, σθ deg) rows."""
    scenario = load_scenario(args.scenario)
    if name == "static-true":  # the filter's R is the truth (None: take the simulator's)
        scenario = dataclasses.replace(scenario, filter_sigma_r=None, filter_sigma_b_deg=None)
    cfg = RunConfig(
        run_id=f"{name}-{seed}",
        seed=seed,
        world=args.world,
        scenario=scenario,
        filter=filter_for(name, args),
    )
    r_rows: list[tuple[float, float, float]] = []

    def sink(service: str, topic: str, msg: dict[str, Any]) -> None:
        if topic == "map":
            r = msg["r"]
            r_rows.append((msg["t"], float(np.sqrt(r[0, 0])), float(np.degrees(np.sqrt(r[1, 1])))))

    t0 = time.perf_counter()
    summary = run_offline(cfg, sink=sink)
    return {**summary, "wall_s": time.perf_counter() - t0, "r_over_time": np.array(r_rows)}


def rel_error(r: dict[str, Any]) -> np.ndarray:
    """|σ̂/σ - 1| of the final R, range and bearing (2,)."""
    return np.abs(np.array(r["r_final_sigma"]) / np.array(r["r_true_sigma"]) - 1.0)


def r_table(results: dict[str, list[dict[str, Any]]]) -> str:
    head = (
        f"{'variant':<20}{'σr m':>7}{'q25':>7}{'q75':>7}{'σθ °':>8}{'q25':>8}{'q75':>8}"
        f"{'err r':>9}{'err θ':>9}{'≤15%':>7}"
    )
    lines = [head, "-" * len(head)]
    for name, rs in results.items():
        sr = np.array([r["r_final_sigma"][0] for r in rs])
        sb = np.array([r["r_final_sigma"][1] for r in rs])
        err = np.array([rel_error(r) for r in rs])
        ok = int(np.sum(np.all(err <= 0.15, axis=1)))
        qr, qb = np.percentile(sr, [50, 25, 75]), np.percentile(sb, [50, 25, 75])
        er = np.median(err, axis=0)
        lines.append(
            f"{name:<20}{qr[0]:>7.3f}{qr[1]:>7.3f}{qr[2]:>7.3f}{qb[0]:>8.2f}{qb[1]:>8.2f}{qb[2]:>8.2f}"
            f"{100 * er[0]:>8.1f}%{100 * er[1]:>8.1f}%{ok:>4}/{len(rs)}"
        )
    return "\n".join(lines)


def rmse_table(results: dict[str, list[dict[str, Any]]]) -> str:
    """Median, quartiles, mean, runs > 10 m, win rate and paired test against the first variant."""
    cols = [
        Column("mean", 7, ".2f", lambda rs: float(np.mean([r["rmse_position_m"] for r in rs]))),
        Column("wall s", 8, ".2f", median_of("wall_s")),
    ]
    return paired_table(results, columns=cols, label_width=20)


def plot(results: dict[str, list[dict[str, Any]]], path: str, title: str) -> None:
    """σr and σθ over time: median and quartile band over seeds per variant, truth dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    truth = next(iter(results.values()))[0]["r_true_sigma"]
    for name, rs in results.items():
        n = min(len(r["r_over_time"]) for r in rs)
        stack = np.stack([r["r_over_time"][:n] for r in rs])  # (seeds, scans, 3)
        t = stack[0, :, 0]
        for ax, col in zip(axes, (1, 2), strict=True):
            q25, med, q75 = np.percentile(stack[:, :, col], [25, 50, 75], axis=0)
            (line,) = ax.plot(t, med, label=name)
            ax.fill_between(t, q25, q75, color=line.get_color(), alpha=0.2, linewidth=0)
    for ax, col, unit in zip(axes, (0, 1), ("σr [m]", "σθ [deg]"), strict=True):
        ax.axhline(truth[col], color="k", linestyle="--", linewidth=1, label="truth")
        ax.axhspan(0.85 * truth[col], 1.15 * truth[col], color="k", alpha=0.06)
        ax.set_ylabel(unit)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title, fontsize=10)
    axes[1].set_xlabel("sim time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="number of seeds (first-seed .. first-seed + N - 1)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--particles", type=int, default=20)
    ap.add_argument("--variants", nargs="+", default=["static", "anfis", "covmatch"])
    ap.add_argument("--scenario", default="paper-wrong-r")
    ap.add_argument("--world", help="world file (default Bailey's map in the data folder, $SWARMSLAM_DATA)")
    ap.add_argument("--known-map", action="store_true", help="mapper starts from the true landmarks")
    ap.add_argument("--window", type=int, default=None, help="innovation window N (eq. 33)")
    ap.add_argument("--learning-rate", type=float, default=None, help="ANFIS learning rate η (eq. 43)")
    ap.add_argument("--gain", type=float, default=None, help="ANFIS initial gain (Table 1 singletons)")
    ap.add_argument("--plot", default=None, metavar="FILE.png", help="draw R over time to this file")
    ap.add_argument("--json", default=None, help="also write every run's summary to this file")
    args = ap.parse_args(argv)
    args.world = args.world or str(bailey_map())
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results: dict[str, list[dict[str, Any]]] = {v: [] for v in args.variants}
    for seed in seeds:
        for name in args.variants:
            r = run_one(name, seed, args)
            results[name].append(r)
            sr, sb = r["r_final_sigma"]
            print(
                f"seed {seed:>3} {name:<20} rmse {r['rmse_position_m']:7.2f} m  R {sr:.3f} m {sb:.2f}°  "
                f"{r['wall_s']:6.2f} s",
                flush=True,
            )
    truth = results[args.variants[0]][0]["r_true_sigma"]
    setting = (
        f"{args.scenario}, {args.particles} particles, seeds {seeds.start}..{seeds.stop - 1}"
        f"{', known map' if args.known_map else ''}"
    )
    print(f"\nfinal R, {setting}; truth {truth[0]:.3f} m, {truth[1]:.2f}°")
    print(r_table(results))
    print(f"\nrmse_position_m, {setting}; win/p against {args.variants[0]}")
    print(rmse_table(results))
    if args.plot:
        plot(results, args.plot, f"R over time, {setting}")
        print(f"\nplot: {args.plot}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {k: [{**r, "r_over_time": r["r_over_time"].tolist()} for r in rs] for k, rs in results.items()},
                f,
                indent=1,
                default=float,
            )


if __name__ == "__main__":
    main()
