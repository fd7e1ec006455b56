"""The factor-graph smoother against FastSLAM 1.0 on the same simulated streams, seed by seed.

Per seed, two passes over the simulator's messages:

1. the offline engine with FastSLAM 1.0 and the smoother beside it (``run_offline(cfg,
   smoother=True)``, exactly what ``swarmslam run --smoother`` computes): FastSLAM's RMS position
   error over every control step and at the scan times (its ``metrics``), its map RMS, and the
   smoother's iSAM2 online and batch figures as the evaluator scores them;
2. the smoother's step module driven directly, timed: the wall time of each iSAM2 update (the
   scan's factors and one ``update``), the final iSAM2 estimate, and the batch
   Levenberg-Marquardt ``optimize()`` alone. Its figures must equal pass 1's (checked).

Errors are RMS position errors (m) at the scan times unless named otherwise; χ²/dof is the batch
fit's. Prints one JSON line per seed and a table of medians (with ranges). Example, the table in
docs/results/smoother.md (Bailey's map, 2 laps, 100 particles, seeds 1-5, about 40 s a seed)::

    python3 benchmarks/smoother_compare.py --seeds 1 2 3 4 5 --out /tmp/smoother.jsonl
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common.association import known_only
from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.models import MotionModel
from swarmslam.common.tools.offline import run_offline, sim_source
from swarmslam.common.world import bailey_map
from swarmslam.services.smoother.step import BATCH, ISAM2, Smoother


def rms(est: np.ndarray, true: np.ndarray) -> float:
    d = est[:, :2] - true[:, :2]
    return math.sqrt(float(np.mean(np.sum(d * d, axis=1))))


def pipeline_pass(cfg: RunConfig) -> dict[str, Any]:
    """FastSLAM 1.0 with the smoother beside it, as the evaluator scores them."""
    errs: list[float] = []

    def sink(service: str, topic: str, msg: dict[str, Any]) -> None:
        if topic == "metrics" and msg["pos_err"] is not None:
            errs.append(msg["pos_err"])

    t0 = time.perf_counter()
    s = run_offline(cfg, sink=sink, smoother=True)
    sm = s["smoother"]
    return {
        "fs1_rmse_steps_m": s["rmse_position_m"],
        "fs1_rmse_scans_m": math.sqrt(float(np.mean(np.square(errs)))),
        "fs1_map_rmse_m": s["map_rmse_m"],
        "isam2_online_m": sm["online_rmse_position_m"],
        "batch_m": sm["smoothed_rmse_position_m"],
        "batch_map_rmse_m": sm["map_rmse_m"],
        "chi2_per_dof": sm["chi2_per_dof"],
        "batch_iterations": sm["batch_iterations"],
        "scans": sm["scans_scored"],
        "pipeline_wall_s": time.perf_counter() - t0,
    }


def timed_pass(cfg: RunConfig) -> dict[str, Any]:
    """The smoother's step alone, with wall times of the iSAM2 updates and of the batch optimize()."""
    sm: Smoother | None = None
    truth: dict[int, np.ndarray] = {}
    lms: dict[int, np.ndarray] = {}
    online, steps, updates = [], [], []
    for _, topic, msg in sim_source(cfg):
        if topic == "world":
            motion = MotionModel(msg["motion_model"], msg["wheelbase"], msg.get("encoder_offset") or 0.0)
            sm = Smoother(cfg.filter, cfg.scenario, msg["start_pose"], motion, final=BATCH)
            lms = {int(i): p for i, p in zip(msg["ids"], msg["landmarks"], strict=True)}
        elif topic == "control":
            assert sm is not None
            sm.predict(msg["u"], msg["dt"])
        elif topic == "truth":
            truth[msg["step"]] = msg["pose"]
        elif topic == "scan":
            assert sm is not None
            scan = known_only(msg)
            t0 = time.perf_counter()
            res = sm.update(scan["ids"], scan["z"])
            updates.append(time.perf_counter() - t0)
            online.append(res.pose)
            steps.append(msg["step"])
    assert sm is not None
    true = np.array([truth[s] for s in steps])
    sm.final_kind = ISAM2
    isam2_final = sm.finish()
    opt = sm.batch_optimizer()
    t0 = time.perf_counter()
    opt.optimize()
    batch_s = time.perf_counter() - t0
    sm.final_kind = BATCH
    batch = sm.finish()
    map_rms = math.sqrt(
        float(np.mean([np.sum((m - lms[int(i)]) ** 2) for i, m in zip(batch.ids, batch.means, strict=True)]))
    )
    return {
        "timed_isam2_online_m": rms(np.array(online), true),
        "isam2_final_m": rms(isam2_final.path, true),
        "timed_batch_m": rms(batch.path, true),
        "timed_batch_map_rmse_m": map_rms,
        "update_median_ms": 1e3 * statistics.median(updates),
        "update_p95_ms": 1e3 * float(np.percentile(updates, 95)),
        "update_max_ms": 1e3 * max(updates),
        "batch_optimize_s": batch_s,
    }


def run_seed(seed: int, args: argparse.Namespace) -> dict[str, Any]:
    cfg = RunConfig(
        run_id=f"smoother-compare-{seed}",
        seed=seed,
        world=args.world,
        scenario=load_scenario(args.scenario),
        filter=make_filter_config("fastslam1", particles=args.particles),
        keyframe_every=0,
    )
    row = {"seed": seed, **pipeline_pass(cfg), **timed_pass(cfg)}
    for a, b in (("isam2_online_m", "timed_isam2_online_m"), ("batch_m", "timed_batch_m")):
        if not math.isclose(row[a], row[b], rel_tol=1e-9):
            raise RuntimeError(f"seed {seed}: the pipeline's {a} {row[a]} differs from the step's {row[b]}")
    return row


COLUMNS = [
    ("FastSLAM 1.0, all steps", "fs1_rmse_steps_m", ".2f"),
    ("FastSLAM 1.0, at scans", "fs1_rmse_scans_m", ".2f"),
    ("iSAM2 online, at scans", "isam2_online_m", ".2f"),
    ("iSAM2 final, at scans", "isam2_final_m", ".2f"),
    ("batch LM, at scans", "batch_m", ".2f"),
    ("map RMS, FastSLAM 1.0", "fs1_map_rmse_m", ".2f"),
    ("map RMS, batch LM", "batch_map_rmse_m", ".2f"),
    ("χ²/dof, batch", "chi2_per_dof", ".3f"),
    ("iSAM2 update, median (ms)", "update_median_ms", ".2f"),
    ("iSAM2 update, 95th pct (ms)", "update_p95_ms", ".2f"),
    ("batch optimize() (s)", "batch_optimize_s", ".2f"),
]


def table(rows: list[dict[str, Any]]) -> str:
    """One line per figure: the median over seeds and the range."""
    lines = ["| figure | median | range |", "|---|---|---|"]
    for label, key, fmt in COLUMNS:
        v = [r[key] for r in rows]
        lines.append(f"| {label} | {statistics.median(v):{fmt}} | {min(v):{fmt}} - {max(v):{fmt}} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5], help="seeds to run (default 1-5)")
    p.add_argument("--particles", type=int, default=100, help="FastSLAM 1.0's particles (default 100)")
    p.add_argument("--scenario", default="bailey", help="noise and sensor preset (default bailey)")
    p.add_argument(
        "--world",
        default=None,
        help="world file (default Bailey's map, bailey/example_webmap.mat in the data folder, $SWARMSLAM_DATA)",
    )
    p.add_argument("--out", type=Path, help="also append the per-seed JSON lines to this file")
    args = p.parse_args(argv)
    args.world = args.world or str(bailey_map())
    rows = []
    for seed in args.seeds:
        row = run_seed(seed, args)
        rows.append(row)
        line = json.dumps(row, sort_keys=True)
        print(line, flush=True)
        if args.out:
            with args.out.open("a") as f:
                f.write(line + "\n")
    print(table(rows))


if __name__ == "__main__":
    main()
