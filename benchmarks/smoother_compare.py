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

With ``--recording FILE`` (an imported recording, e.g. ``swarmslam import utias ... --out r2.mcap``)
the same figures come from that recording, its stored configuration, instead of the simulator:
``reprocess`` with the smoother alone (``batch``: iSAM2 online and batch as the evaluator scores
them) and with FastSLAM 1.0 per seed (the median over seeds is the row's), then the timed pass over
the recorded inputs, once with the smoother's own factors (Huber for a source without a simulator)
and once with Gaussian range-bearing factors for comparison. Scores use the scans with valid truth,
at the point the truth refers to (``world.truth_point``). The MRCLAM table in docs/results/smoother.md::

    python3 benchmarks/smoother_compare.py --recording r2.mcap --seeds 1 2 3 --out /tmp/smoother-mrclam.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common.association import known_only
from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.intervals import split_steps
from swarmslam.common.messages import decode
from swarmslam.common.models import sensor_poses
from swarmslam.common.recording import read_recording
from swarmslam.common.tools.offline import run_offline, sim_source
from swarmslam.common.tools.replay import REPROCESS_TOPICS, load_recording, recorded_config, reprocess
from swarmslam.common.world import bailey_map
from swarmslam.services.evaluator.step import aligned_errors
from swarmslam.services.smoother.node import build_smoother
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
        **smoother_figures(sm),
        "pipeline_wall_s": time.perf_counter() - t0,
    }


def smoother_figures(sm: dict[str, Any]) -> dict[str, Any]:
    """The columns every row takes from the evaluator's smoother summary."""
    return {
        "isam2_online_m": sm["online_rmse_position_m"],
        "batch_m": sm["smoothed_rmse_position_m"],
        "batch_map_rmse_m": sm["map_rmse_m"],
        "chi2_per_dof": sm["chi2_per_dof"],
        "batch_iterations": sm["batch_iterations"],
        "scans": sm["scans_scored"],
    }


def timed_pass(
    cfg: RunConfig, source: Iterable[tuple[str, dict[str, Any]]], huber: float | None | str = "auto"
) -> dict[str, Any]:
    """The smoother's step alone over ``source`` (topic, message), with wall times of the iSAM2 updates
    and of the batch optimize(); ``huber`` as ``build_smoother``'s. Scored at the scans whose truth is
    valid, at the truth's point."""
    sm: Smoother | None = None
    truth: dict[int, np.ndarray] = {}
    lms: dict[int, np.ndarray] = {}
    point = None
    online, steps, updates = [], [], []
    for topic, msg in source:
        if topic == "world":
            sm = build_smoother(cfg, msg, BATCH, huber)
            lms = {int(i): p for i, p in zip(msg["ids"], msg["landmarks"], strict=True)}
            point = msg.get("truth_point")
        elif topic == "control":
            assert sm is not None
            for u, dt in zip(msg["u"], msg["dt"], strict=True):
                sm.predict(u, float(dt))
        elif topic == "truth":
            for m in split_steps(topic, msg):
                if m.get("valid", True):
                    truth[m["step"]] = m["pose"]
        elif topic == "scan":
            assert sm is not None
            scan = msg if sm.ml else known_only(msg)
            t0 = time.perf_counter()
            res = sm.update(scan["ids"], scan["z"])
            updates.append(time.perf_counter() - t0)
            online.append(res.pose)
            steps.append(msg["step"])
    assert sm is not None
    scored = [k for k, s in enumerate(steps) if s in truth]
    true = sensor_poses(np.array([truth[steps[k]] for k in scored]), point)

    def score(path: np.ndarray) -> float:
        return rms(sensor_poses(np.asarray(path)[scored], point), true)

    sm.final_kind = ISAM2
    isam2_final = sm.finish()
    opt = sm.batch_optimizer()
    t0 = time.perf_counter()
    opt.optimize()
    batch_s = time.perf_counter() - t0
    sm.final_kind = BATCH
    batch = sm.finish()
    known = [(m, lms[int(i)]) for i, m in zip(batch.ids, batch.means, strict=True) if int(i) in lms]
    map_rms = math.sqrt(float(np.mean([np.sum((m - t) ** 2) for m, t in known]))) if known else math.nan
    est_map = {int(i): m for i, m in zip(batch.ids, batch.means, strict=True)}
    fit = aligned_errors(est_map, lms, batch.path[scored], np.array([truth[steps[k]] for k in scored]))
    return {
        # the batch fit after moving its frame onto the truth's by the rigid fit of the map (None without one)
        "batch_aligned_m": fit and fit["aligned_rmse_position_m"],
        "batch_aligned_map_m": fit and fit["aligned_map_rmse_m"],
        "alignment_rotation_deg": fit and fit["alignment_rotation_deg"],
        "alignment_shift_m": fit and fit["alignment_shift_m"],
        "timed_isam2_online_m": score(np.array(online)),
        "isam2_final_m": score(isam2_final.path),
        "timed_batch_m": score(batch.path),
        "timed_batch_map_rmse_m": map_rms,
        "timed_chi2_per_dof": batch.chi2 / batch.dof if batch.dof > 0 else math.nan,
        "update_median_ms": 1e3 * statistics.median(updates),
        "update_p95_ms": 1e3 * float(np.percentile(updates, 95)),
        "update_max_ms": 1e3 * max(updates),
        "batch_optimize_s": batch_s,
    }


def sim_messages(cfg: RunConfig) -> Iterable[tuple[str, dict[str, Any]]]:
    """The simulator's messages of a run, as (topic, message)."""
    return ((topic, msg) for _, topic, msg in sim_source(cfg))


def recorded_messages(rec: Any) -> Iterable[tuple[str, dict[str, Any]]]:
    """A recording's input messages, decoded, in file order."""
    return ((m.topic, decode(m.topic, m.data)) for m in rec.messages if m.topic != "smoother_pose")


def fs1_pass(rec: Any, cfg: RunConfig, seed: int) -> dict[str, Any]:
    """FastSLAM 1.0 over the recording with the recorded filter settings, ``seed``: its RMS position error
    over the steps with valid truth (the summary's) and at the scans (its metrics), and its map RMS."""
    with tempfile.TemporaryDirectory() as tmp:
        s = reprocess(rec, tmp, config=dataclasses.replace(cfg, seed=seed), smoother=False)
        errs = [
            m["pos_err"]
            for m in (
                decode("metrics", r.data) for r in read_recording(Path(tmp) / "run.mcap", topics=["metrics"]).messages
            )
            if m["pos_err"] is not None
        ]
    return {
        "seed": seed,
        "fs1_rmse_steps_m": s["rmse_position_m"],
        "fs1_rmse_scans_m": math.sqrt(float(np.mean(np.square(errs)))),
        "fs1_map_rmse_m": s["map_rmse_m"],
        "fs1_aligned_m": s.get("aligned_rmse_position_m"),
    }


def run_recording(path: Path, args: argparse.Namespace) -> dict[str, Any]:
    """The smoother (once: it is deterministic) and FastSLAM 1.0 (per seed) over one recording."""
    rec = load_recording(path, topics=REPROCESS_TOPICS)
    base = recorded_config(rec)
    cfg = dataclasses.replace(
        base, filter=dataclasses.replace(base.filter, variant="fastslam1", particles=args.particles)
    )
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        sm = reprocess(
            rec,
            tmp,
            config=dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, variant=BATCH)),
            record=False,
        )["smoother"]
    row: dict[str, Any] = {
        "recording": str(path),
        **smoother_figures(sm),
        "smoother_wall_s": time.perf_counter() - t0,
        **timed_pass(cfg, recorded_messages(rec)),
    }
    gauss = timed_pass(cfg, recorded_messages(rec), huber=None)
    row.update({f"gaussian_{k}": gauss[k] for k in ("timed_isam2_online_m", "isam2_final_m", "timed_batch_m")})
    for a, b in (("isam2_online_m", "timed_isam2_online_m"), ("batch_m", "timed_batch_m")):
        if not math.isclose(row[a], row[b], rel_tol=1e-9):
            raise RuntimeError(f"{path}: the evaluator's {a} {row[a]} differs from the step's {row[b]}")
    runs = [fs1_pass(rec, cfg, seed) for seed in args.seeds]
    row["fs1_runs"] = runs
    for k in ("fs1_rmse_steps_m", "fs1_rmse_scans_m", "fs1_map_rmse_m", "fs1_aligned_m"):
        v = [r[k] for r in runs if r[k] is not None]
        row[k] = statistics.median(v) if v else None
    return row


def run_seed(seed: int, args: argparse.Namespace) -> dict[str, Any]:
    cfg = RunConfig(
        run_id=f"smoother-compare-{seed}",
        seed=seed,
        world=args.world,
        scenario=load_scenario(args.scenario),
        filter=make_filter_config("fastslam1", particles=args.particles),
        keyframe_every=0,
    )
    row = {"seed": seed, **pipeline_pass(cfg), **timed_pass(cfg, sim_messages(cfg))}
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
    ("Gaussian factors: iSAM2 online", "gaussian_timed_isam2_online_m", ".2f"),
    ("Gaussian factors: batch LM", "gaussian_timed_batch_m", ".2f"),
    ("map RMS, FastSLAM 1.0", "fs1_map_rmse_m", ".2f"),
    ("map RMS, batch LM", "batch_map_rmse_m", ".2f"),
    ("FastSLAM 1.0 after the rigid fit of the map", "fs1_aligned_m", ".2f"),
    ("batch LM after the rigid fit of the map", "batch_aligned_m", ".2f"),
    ("map RMS, batch LM, after the fit", "batch_aligned_map_m", ".2f"),
    ("the fit's rotation (deg)", "alignment_rotation_deg", ".1f"),
    ("χ²/dof, batch", "chi2_per_dof", ".3f"),
    ("iSAM2 update, median (ms)", "update_median_ms", ".2f"),
    ("iSAM2 update, 95th pct (ms)", "update_p95_ms", ".2f"),
    ("batch optimize() (s)", "batch_optimize_s", ".2f"),
]


def table(rows: list[dict[str, Any]]) -> str:
    """One line per figure: the median over seeds (or recordings) and the range."""
    lines = ["| figure | median | range |", "|---|---|---|"]
    for label, key, fmt in COLUMNS:
        if any(r.get(key) is None for r in rows):
            continue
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
    p.add_argument(
        "--recording",
        type=Path,
        action="append",
        metavar="FILE",
        help="an imported recording (.mcap) to run on instead of the simulator, with its stored configuration; "
        "repeat for several; --seeds are then FastSLAM 1.0's, the smoother runs once",
    )
    p.add_argument("--out", type=Path, help="also append the per-seed (or per-recording) JSON lines to this file")
    args = p.parse_args(argv)
    rows = []
    if args.recording:
        jobs = [lambda r=r: run_recording(r, args) for r in args.recording]
    else:
        args.world = args.world or str(bailey_map())
        jobs = [lambda s=s: run_seed(s, args) for s in args.seeds]
    for job in jobs:
        row = job()
        rows.append(row)
        line = json.dumps(row, sort_keys=True)
        print(line, flush=True)
        if args.out:
            with args.out.open("a") as f:
                f.write(line + "\n")
    print(table(rows))


if __name__ == "__main__":
    main()
