"""Filters on Victoria Park: the imported recording reprocessed per setting and seed, scored against GPS.

The file is imported once (``swarmslam import victoria-park``, the first ``--duration`` seconds, into
``--scratch``); each run reprocesses it with the recorded configuration (FastSLAM 1.0, ml
association, scenario ``victoria-park``) changed by ``--variant``, ``--particles``, the seed and a
setting: scenario fields, ``NAME:field=value,field=value`` (e.g. ``r03:sigma_r=0.3``; ``preset``
alone is the preset unchanged). A field of the filter configuration is prefixed ``filter.`` (e.g.
``filter.gate_probability=0.999``). Two calibrations the scenario has no field for are applied to
the imported data instead, in a copy of the recording: ``data.steer_offset_deg`` (added to every
steering angle) and ``data.bearing_offset_deg`` (added to every bearing).

Each run's figures: the evaluator's RMS position error at the GPS antenna over the steps with a
valid fix (``plain``), the same after the rigid 2-D fit of the whole estimated antenna path onto
the GPS fixes (``fitted``: what remains once the frame's rotation and shift, fixed only by the start
pose, are taken out), the final map's landmark count and the share of its landmarks within 1 m of
another (the evaluator's ``duplicate_fraction``), the landmarks created and removed over the run
(summed over the scans' best particles), and the wall time (2 shared cores: timings are
indicative only). Per setting the median over seeds. Example (docs/results/victoria_park.md)::

    nice -n 10 python3 benchmarks/victoria_park_runs.py --duration 300 --seeds 1,2,3 --particles 20 \
        --setting preset --setting r03:sigma_r=0.3,sigma_b_deg=0.6
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common.intervals import split_steps
from swarmslam.common.messages import decode
from swarmslam.common.models import sensor_poses, wrap
from swarmslam.common.recording import read_recording
from swarmslam.common.tools.importers.utias import stamped
from swarmslam.common.tools.importers.victoria_park import (
    SENSOR_OFFSET,
    build_run,
    default_file,
    import_config,
    import_victoria_park,
    load_mat,
)
from swarmslam.common.tools.replay import (
    RECORDING_NAME,
    load_recording,
    recorded_config,
    reprocess,
    write_offline_recording,
)
from swarmslam.services.evaluator.step import rigid_align_2d

DATA_FIELDS = ("steer_offset_deg", "bearing_offset_deg")


def parse_setting(text: str) -> tuple[str, dict[str, Any], dict[str, Any], dict[str, float]]:
    """``NAME:field=value,...`` -> (name, scenario overrides, filter overrides, data offsets)."""
    name, _, rest = text.partition(":")
    scenario: dict[str, Any] = {}
    filt: dict[str, Any] = {}
    data: dict[str, float] = {}
    for item in filter(None, re.split(r",(?![^\[]*\])", rest)):  # commas inside [...] belong to a list value
        key, _, value = item.partition("=")
        v: Any = None if value in ("none", "None") else json.loads(value)
        if key.startswith("filter."):
            filt[key[len("filter.") :]] = v
        elif key.startswith("data."):
            if key[len("data.") :] not in DATA_FIELDS:
                raise ValueError(f"{key}: the data offsets are {', '.join(DATA_FIELDS)}")
            data[key[len("data.") :]] = float(v)
        else:
            scenario[key] = v
    return name, scenario, filt, data


def write_source(path: Path, out: Path, duration: float | None, offsets: dict[str, float]) -> Path:
    """The imported recording, with the data offsets applied (the importer's own stream when none).
    Written beside ``out`` and renamed onto it, so that another invocation on the same scratch
    folder, reading ``out`` meanwhile, never sees a part-written file."""
    part = out.with_name(f"{out.name}.{os.getpid()}.part")
    if not offsets:
        import_victoria_park(path, part, duration=duration)
    else:
        run = build_run(load_mat(path), source=str(path), duration=duration)
        run.u[:, 1] += math.radians(offsets.get("steer_offset_deg", 0.0))
        for z in run.scan_z:
            z[:, 1] = wrap(z[:, 1] + math.radians(offsets.get("bearing_offset_deg", 0.0)))
        meta = {"created_by": "benchmarks/victoria_park_runs.py", "import": {**run.stats.to_dict(), "offsets": offsets}}
        write_offline_recording(part, import_config(run), stamped(run), metadata=meta)
    os.replace(part, out)
    return out


def path_errors(run_dir: Path) -> dict[str, Any]:
    """Antenna path against the GPS fixes: plain and rigidly fitted RMS, and per fix over time the
    estimated antenna position and its plain and fitted errors."""
    rec = read_recording(run_dir / RECORDING_NAME, topics=("pose", "truth"))
    poses: dict[int, np.ndarray] = {}
    truth: dict[int, tuple[float, np.ndarray]] = {}
    for m in rec.messages:
        for msg in split_steps(m.topic, decode(m.topic, m.data)):
            if m.topic == "pose":
                poses[msg["step"]] = msg["mean"]
            elif msg.get("valid") is not False:
                truth[msg["step"]] = (msg["t"], msg["pose"][:2])
    steps = sorted(s for s in truth if s in poses)
    est = sensor_poses(np.array([poses[s] for s in steps]), np.array(SENSOR_OFFSET))[:, :2]
    gps = np.array([truth[s][1] for s in steps])
    t = np.array([truth[s][0] for s in steps])
    plain = np.hypot(*(est - gps).T)
    theta, shift = rigid_align_2d(est, gps)
    c, s = math.cos(theta), math.sin(theta)
    fitted = np.hypot(*((est @ np.array([[c, -s], [s, c]]).T + shift) - gps).T)
    return {
        "plain_m": float(np.sqrt(np.mean(plain**2))),
        "fitted_m": float(np.sqrt(np.mean(fitted**2))),
        "fit_rotation_deg": math.degrees(theta),
        "t": t.tolist(),
        "gps": gps.tolist(),
        "est": est.tolist(),
        "error_m": plain.tolist(),
        "fitted_error_m": fitted.tolist(),
    }


def final_map(run_dir: Path) -> np.ndarray:
    """The final map's landmarks (n, 2) (``map_final``: the highest-weight particle's whole map)."""
    rec = read_recording(run_dir / RECORDING_NAME, topics=("map_final",))
    chunks = [decode(m.topic, m.data) for m in rec.messages]
    return np.concatenate([c["mean"] for c in chunks]) if chunks else np.zeros((0, 2))


def map_churn(run_dir: Path) -> dict[str, Any]:
    """The best particle's landmark count per scan, and the landmarks it created and removed in all
    (summed over the scans' best particles: the ``map`` messages' stats)."""
    rec = read_recording(run_dir / RECORDING_NAME, topics=("map",))
    t, count, new, removed = [], [], 0, 0
    for m in rec.messages:
        msg = decode(m.topic, m.data)
        t.append(float(msg["t"]))
        count.append(int(msg["stats"]["landmarks"]))
        new += int(msg["stats"]["new"])
        removed += int(msg["stats"]["removed"])
    return {"t": t, "landmarks": count, "new": new, "removed": removed}


def draw_churn(rows: list[dict[str, Any]], path: Path) -> None:
    """The best particle's landmark count over time, one line per run."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for row in rows:
        ch = row["churn"]
        label = f"{row['setting']}, {row['variant']}, seed {row['seed']}: {ch['new']} created, {ch['removed']} removed"
        ax.plot(ch["t"], ch["landmarks"], lw=0.8, label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("landmarks in the best particle's map")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def draw(run_dir: Path, row: dict[str, Any], path: Path) -> None:
    """The estimated antenna path and the final map over the GPS fixes, and the error over time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rec = read_recording(run_dir / RECORDING_NAME, topics=("pose",))
    est = sensor_poses(np.concatenate([decode(m.topic, m.data)["mean"] for m in rec.messages]), np.array(SENSOR_OFFSET))
    trace = row["trace"]
    gps = np.array(trace["gps"])
    fig = Figure(figsize=(11, 5.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax, bx = fig.subplots(1, 2, width_ratios=(1.25, 1))
    ax.plot(gps[:, 0], gps[:, 1], ".", ms=1.5, color="tab:gray", label="GPS fixes (outliers removed)")
    ax.plot(est[:, 0], est[:, 1], "-", lw=0.7, color="tab:blue", label="estimated antenna (laser) path")
    lm = final_map(run_dir)
    ax.plot(lm[:, 0], lm[:, 1], "+", ms=4, color="tab:green", label=f"final map: {len(lm)} trees")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{row['setting']}, {row['variant']}, {row['particles']} particles, seed {row['seed']}")
    bx.plot(trace["t"], trace["error_m"], ".", ms=1.5, label=f"plain, RMS {row['plain_m']:.2f} m")
    bx.plot(trace["t"], trace["fitted_error_m"], ".", ms=1.5, label=f"after the rigid fit, RMS {row['fitted_m']:.2f} m")
    bx.set_xlabel("time (s)")
    bx.set_ylabel("distance to the GPS fix (m)")
    bx.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def one(source: Path, scratch: Path, name: str, scen: dict, filt: dict, variant: str, particles: int, seed: int):
    """One reprocess and its figures."""
    from swarmslam.common.config import make_filter_config

    rec = load_recording(source)
    base = recorded_config(rec)
    sc = dataclasses.replace(base.scenario, **scen)
    fc_fields = {k: v for k, v in dataclasses.asdict(base.filter).items() if k not in ("variant", "sampler", "adapt_r")}
    fc_fields.update(particles=particles, **filt)
    fc_fields["r_floor_sigma"] = tuple(fc_fields["r_floor_sigma"])
    fc = make_filter_config(variant, **fc_fields)
    cfg = dataclasses.replace(base, seed=seed, scenario=sc, filter=fc, keyframe_every=0)
    out = scratch / f"{name}-{variant}-m{particles}-s{seed}"
    t0 = time.perf_counter()
    summary = reprocess(rec, out, cfg)
    wall = time.perf_counter() - t0
    pe = path_errors(out)
    churn = map_churn(out)
    return {
        "setting": name,
        "variant": variant,
        "particles": particles,
        "seed": seed,
        "evaluator_rmse_m": summary.get("rmse_position_m"),
        **{k: pe[k] for k in ("plain_m", "fitted_m", "fit_rotation_deg")},
        "landmarks": summary.get("final_map_labels"),
        "duplicate_fraction": summary.get("duplicate_fraction"),
        "wall_s": wall,
        "trace": {k: pe[k] for k in ("t", "gps", "error_m", "fitted_error_m")},
        "churn": churn,
        "dir": str(out),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--file", type=Path, default=None, help="VictoriaPark.mat (default: the data folder's)")
    p.add_argument("--duration", type=float, default=None, help="import the first S seconds only (default: all)")
    p.add_argument("--variant", default="fastslam1", help="comma-separated variants (default fastslam1)")
    p.add_argument("--particles", type=int, default=20)
    p.add_argument("--seeds", default="1,2,3", help="comma-separated seeds (default 1,2,3)")
    p.add_argument("--setting", action="append", default=None, help="NAME:field=value,... (repeatable)")
    p.add_argument("--scratch", type=Path, default=Path("/tmp/vp-runs"), help="where recordings go")
    p.add_argument("--out", type=Path, default=None, help="write every run's figures (and error traces) as JSON")
    p.add_argument("--figure", type=Path, default=None, help="draw the first run's path, map and errors (PNG)")
    p.add_argument("--churn-figure", type=Path, default=None, help="draw every run's landmark count over time (PNG)")
    args = p.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*recorded with other versions")  # others commit meanwhile
    path = args.file or default_file()
    if not path.is_file():
        print(f"{path}: not found (set SWARMSLAM_DATA to the data folder)", file=sys.stderr)
        return 2
    args.scratch.mkdir(parents=True, exist_ok=True)
    sources: dict[str, Path] = {}
    rows = []
    for text in args.setting or ["preset"]:
        name, scen, filt, offsets = parse_setting(text)
        key = json.dumps(offsets, sort_keys=True)
        if key not in sources:
            out = args.scratch / f"victoria-park-{args.duration or 'all'}-{len(sources)}.mcap"
            sources[key] = write_source(path, out, args.duration, offsets)
        source = sources[key]
        for variant in args.variant.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                r = one(source, args.scratch, name, scen, filt, variant, args.particles, seed)
                rows.append(r)
                print(
                    f"{name:>12s} {variant:>10s} m{args.particles:<4d} seed {seed:<3d} plain {r['plain_m']:7.2f} m  "
                    f"fitted {r['fitted_m']:6.2f} m  rotation {r['fit_rotation_deg']:6.2f}°  landmarks "
                    f"{r['landmarks']}  duplicates {r['duplicate_fraction']:.3f}  created {r['churn']['new']}  removed "
                    f"{r['churn']['removed']}  wall {r['wall_s']:.0f} s",
                    flush=True,
                )
    print("\nmedians over seeds")
    for name in dict.fromkeys(r["setting"] for r in rows):
        for variant in dict.fromkeys(r["variant"] for r in rows):
            sel = [r for r in rows if r["setting"] == name and r["variant"] == variant]
            if sel:
                med = {k: statistics.median(r[k] for r in sel) for k in ("plain_m", "fitted_m", "landmarks", "wall_s")}
                print(
                    f"{name:>12s} {variant:>10s}  plain {med['plain_m']:.2f} m  fitted {med['fitted_m']:.2f} m  "
                    f"landmarks {med['landmarks']:.0f}  wall {med['wall_s']:.0f} s  ({len(sel)} seeds)"
                )
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))
    if args.figure and rows:
        draw(Path(rows[0]["dir"]), rows[0], args.figure)
    if args.churn_figure and rows:
        draw_churn(rows, args.churn_figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
