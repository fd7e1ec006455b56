"""Where a Victoria Park run's error comes from: its error, its frame's turn and its R over time.

Reads the runs that ``victoria_park_runs.py --out RUNS.json`` wrote (their recordings stay in its
``--scratch``) and, per run, takes three traces against time:

- the plain distance to the GPS fix and the distance after the rigid fit of the whole path;
- the estimate's local heading offset: the rotation of the rigid fit of the antenna path onto the
  GPS fixes within a window (``--window`` seconds, centred; at least 20 fixes), i.e. how far the
  estimated frame is turned from GPS there. A frame that turned once and kept its map shows a step
  that stays; a path that wanders shows a curve;
- the measurement noise the filter used, σr and σθ from the ``map`` messages' R (adapted by the
  ANFIS in nf-pso, fixed otherwise).

It prints per run the plain and fitted RMS, the heading offset's median over the first and the last
fifth of the run, and the share of the plain squared error that the fitted path removes (the frame's
rotation and shift); and draws the traces, one line per run, in a figure (``--figure``)::

    python3 benchmarks/victoria_park_runs.py --seeds 1,2,3,4,5 --particles 20 --variant nf-pso --out nf.json
    python3 benchmarks/victoria_park_error_sources.py "nf-pso, 20 particles=nf.json" --figure nf.png
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common.messages import decode
from swarmslam.common.recording import read_recording
from swarmslam.common.tools.replay import RECORDING_NAME
from swarmslam.services.evaluator.step import rigid_align_2d

sys.path.insert(0, str(Path(__file__).resolve().parent))
from victoria_park_runs import path_errors  # noqa: E402 - a sibling script, not a package


def heading_offset(
    t: np.ndarray, est: np.ndarray, gps: np.ndarray, window: float, every: float = 5.0
) -> tuple[np.ndarray, np.ndarray]:
    """The rotation (deg) of the rigid fit of ``est`` onto ``gps`` (both (n, 2) at times ``t``)
    within ``window`` s centred on each of a grid of times ``every`` s apart."""
    grid = np.arange(t[0] + window / 2, t[-1] - window / 2, every)
    out_t, out_deg = [], []
    for c in grid:
        sel = np.abs(t - c) <= window / 2
        if sel.sum() < 20 or np.ptp(gps[sel, 0]) + np.ptp(gps[sel, 1]) < 5.0:  # too few fixes, or standing
            continue
        theta, _ = rigid_align_2d(est[sel], gps[sel])
        out_t.append(c)
        out_deg.append(math.degrees(theta))
    return np.array(out_t), np.array(out_deg)


def r_trace(run_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """σr (m) and σθ (deg) of the R each scan's map message carries, against time."""
    rec = read_recording(run_dir / RECORDING_NAME, topics=("map",))
    t, sr, sb = [], [], []
    for m in rec.messages:
        msg = decode(m.topic, m.data)
        t.append(float(msg["t"]))
        sr.append(math.sqrt(msg["r"][0, 0]))
        sb.append(math.degrees(math.sqrt(msg["r"][1, 1])))
    return np.array(t), np.array(sr), np.array(sb)


def analyse(row: dict[str, Any], window: float) -> dict[str, Any]:
    """The traces and summary figures of one run of ``victoria_park_runs.py``."""
    run_dir = Path(row["dir"])
    pe = path_errors(run_dir)
    t, gps, est = np.array(pe["t"]), np.array(pe["gps"]), np.array(pe["est"])
    plain, fitted = np.array(pe["error_m"]), np.array(pe["fitted_error_m"])
    ht, hdeg = heading_offset(t, est, gps, window)
    rt, sr, sb = r_trace(run_dir)
    fifth = (t[-1] - t[0]) / 5
    first = hdeg[ht <= t[0] + fifth]
    last = hdeg[ht >= t[-1] - fifth]
    return {
        "label": f"{row['variant']}, {row['particles']} particles, seed {row['seed']}",
        "plain_m": pe["plain_m"],
        "fitted_m": pe["fitted_m"],
        "rotation_deg": pe["fit_rotation_deg"],
        "offset_first_deg": float(np.median(first)) if len(first) else math.nan,
        "offset_last_deg": float(np.median(last)) if len(last) else math.nan,
        "frame_share": float(1.0 - np.mean(fitted**2) / np.mean(plain**2)),
        "sigma_r_m": (float(sr.min()), float(np.median(sr)), float(sr.max())),
        "sigma_b_deg": (float(sb.min()), float(np.median(sb)), float(sb.max())),
        "traces": {"t": t, "plain": plain, "fitted": fitted, "ht": ht, "hdeg": hdeg, "rt": rt, "sr": sr, "sb": sb},
    }


def draw(groups: list[list[dict[str, Any]]], names: list[str], path: Path, window: float) -> None:
    """Error, heading offset and (when it adapts) σr over time: a colour per group of runs (one
    JSON file, named by ``names`` or else by its first run), a thin line per run."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    adaptive = any(np.ptp(res["traces"]["sr"]) > 0 for g in groups for res in g)
    fig = Figure(figsize=(11, 9 if adaptive else 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(3 if adaptive else 2, 1, sharex=True)
    ax, bx = axes[0], axes[1]
    for k, group in enumerate(groups):
        colour = f"C{k}"
        first = names[k] or group[0]["label"].rsplit(", seed", 1)[0]
        plain = statistics.median(res["plain_m"] for res in group)
        fitted = statistics.median(res["fitted_m"] for res in group)
        label = f"{first}, {len(group)} seeds: median {plain:.2f} m plain, {fitted:.2f} m after the fit"
        for n, res in enumerate(group):
            tr = res["traces"]
            ax.plot(tr["t"], tr["plain"], lw=0.6, color=colour, alpha=0.7, label=label if n == 0 else None)
            bx.plot(tr["ht"], tr["hdeg"], lw=0.6, color=colour, alpha=0.7)
            if adaptive:
                axes[2].plot(tr["rt"], tr["sr"], lw=0.5, color=colour, alpha=0.7)
    ax.set_ylabel("distance to GPS, plain (m)")
    ax.legend(fontsize=8, loc="upper left")
    bx.axhline(0.0, color="k", lw=0.5)
    bx.set_ylabel(f"estimated frame turned\nfrom GPS (deg, {window:.0f} s windows)")
    if adaptive:
        axes[2].set_yscale("log")
        axes[2].set_ylabel("σr of R (m)")
    axes[-1].set_xlabel("time (s)")
    fig.savefig(path, dpi=85)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "runs", nargs="+", help="JSON files written by victoria_park_runs.py --out, each a group; NAME=FILE names it"
    )
    p.add_argument("--window", type=float, default=60.0, help="seconds of path per heading-offset fit (default 60)")
    p.add_argument("--figure", type=Path, default=None, help="draw the traces of every run (PNG)")
    args = p.parse_args(argv)
    names, groups_in = [], []
    for spec in args.runs:
        name, _, file = spec.rpartition("=")
        names.append(name)
        groups_in.append(json.loads(Path(file).read_text()))
    rows = [row for g in groups_in for row in g]
    missing = [row["dir"] for row in rows if not (Path(row["dir"]) / RECORDING_NAME).is_file()]
    if missing:
        print(f"runs without their recording (re-run victoria_park_runs.py): {missing}", file=sys.stderr)
        return 2
    groups: list[list[dict[str, Any]]] = []
    for group in groups_in:
        groups.append([])
        for row in group:
            res = analyse(row, args.window)
            groups[-1].append(res)
            print(
                f"{res['label']:>34s}  plain {res['plain_m']:5.2f} m  fitted {res['fitted_m']:5.2f} m  "
                f"rotation {res['rotation_deg']:+5.2f}°  frame turned {res['offset_first_deg']:+5.2f}° (first fifth) "
                f"{res['offset_last_deg']:+5.2f}° (last fifth)  frame's share of the squared error "
                f"{100 * res['frame_share']:4.1f} %  σr {res['sigma_r_m'][0]:.2f}-{res['sigma_r_m'][2]:.2f} m "
                f"(median {res['sigma_r_m'][1]:.2f})",
                flush=True,
            )
    if args.figure:
        draw(groups, names, args.figure, args.window)
    return 0


if __name__ == "__main__":
    sys.exit(main())
