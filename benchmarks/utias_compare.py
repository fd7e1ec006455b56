"""Filters on real data: UTIAS MRCLAM robots through the importer and the offline engine.

Each robot of the dataset is imported once (``swarmslam import utias``, into ``--out``) and every
filter reprocesses that recording (``swarmslam reprocess``) with the recorded configuration and
its own variant and particle count; runs are sequential in this one process. Filters:

- ``dead-reckoning``: odometry only, the scenario ``utias-odometry`` (``utias`` with zero motion
  noise) and 1 particle, so the pose is the calibrated odometry integrated and never corrected
  (the mapper still maps from it). The CLI equivalent is
  ``swarmslam reprocess ROBOT.mcap --out DIR --particles 1 --scenario utias-odometry``;
- ``fastslam1:M``, ``fastslam2:M``, ``nf-pso:M`` (PSO sampler, ANFIS-adapted R) with M particles:
  ``swarmslam reprocess ROBOT.mcap --out DIR --variant V --particles M [--seed S]``;
- options after the particle count, e.g. ``nf-pso:20:innovation:wrong-r``: ``wrong-r`` starts the
  filter from a deliberately wrong R (0.5 m, 3°, the paper's wrong prior), to show the ANFIS
  adapting it on real data (``r_final_sigma``); ``innovation`` feeds the R adaptation the paper's
  innovation statistic instead of the default paired one (``FilterConfig.r_statistic``; the
  paired differences cancel the MRCLAM range errors that persist from scan to scan, and R then
  falls to its floor, 0.01-0.02 m).

Every filter but dead reckoning (deterministic) runs once per ``--seeds`` seed; the table gives
each run, then per filter the median over robots and seeds.

The recording's configuration is the ``utias`` scenario with the χ² gate at 0.999 (``import``'s
defaults). Figures are the evaluator's: RMS position and heading error over the control steps with
valid Vicon truth, map RMS error against ``Landmark_Groundtruth.dat``, the same after a rigid 2-D
fit of the map onto the truth (applied to the path as well; docs/results/utias.md), and the measurements the
gate rejected. ``--calibrate`` prints the odometry and sensor statistics the ``utias`` preset was
set from (see ``calibrate``). Example (the table in README.md)::

    nice -n 10 python3 benchmarks/utias_compare.py --robots 2,3,4,5
    nice -n 10 python3 benchmarks/utias_compare.py --calibrate
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.models import wrap
from swarmslam.common.studies.experiment import robust_sd
from swarmslam.common.tools.importers.utias import DEFAULT_ODOMETRY_DELAY, MrclamRobot, import_utias, load_robot
from swarmslam.common.tools.replay import load_recording, recorded_config, reprocess
from swarmslam.common.world import data_root

DATA = data_root(required=False) / "utias" / "MRCLAM_Dataset6"
FILTERS = "dead-reckoning,fastslam1:100,fastslam2:100,nf-pso:5,nf-pso:20"
COLUMNS = [
    ("rmse_position_m", "pos m"),
    ("rmse_heading_deg", "head deg"),
    ("map_rmse_m", "map m"),
    ("aligned_rmse_position_m", "al.pos m"),
    ("aligned_rmse_heading_deg", "al.head"),
    ("aligned_map_rmse_m", "al.map m"),
    ("gated_measurements", "gated"),
    ("r_final_sigma", "R final"),
    ("wall_s", "wall s"),
]
WRONG_R = {"filter_sigma_r": 0.5, "filter_sigma_b_deg": 3.0}


def config_for(base: RunConfig, name: str, seed: int) -> RunConfig:
    """The recorded configuration ``base`` with filter ``name`` (module docstring) and ``seed``."""
    gate = base.filter.gate_probability
    if name == "dead-reckoning":
        scenario = dataclasses.replace(load_scenario("utias-odometry"), loops=base.scenario.loops)
        fc = make_filter_config("fastslam1", particles=1, gate_probability=gate)
        return dataclasses.replace(base, seed=seed, scenario=scenario, filter=fc)
    variant, m, *options = name.split(":") + [""]
    scenario, extra = base.scenario, {}
    for opt in filter(None, options):
        if opt == "wrong-r":
            scenario = dataclasses.replace(scenario, **WRONG_R)
        elif opt == "innovation":
            extra["r_statistic"] = "innovation"
        else:
            raise ValueError(f"unknown filter option {opt!r} in {name!r}: use wrong-r or innovation")
    fc = make_filter_config(variant, particles=int(m or 100), gate_probability=gate, **extra)
    return dataclasses.replace(base, seed=seed, scenario=scenario, filter=fc)


def run_filters(recording: Path, filters: list[str], seeds: list[int], out: Path) -> list[dict[str, Any]]:
    """Reprocess ``recording`` with each filter and seed; the summaries, with ``filter`` naming the run."""
    rec = load_recording(recording)
    base = recorded_config(rec)
    rows = []
    for name in filters:
        for seed in seeds[:1] if name == "dead-reckoning" else seeds:
            cfg = config_for(base, name, seed)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # version differences: this installation wrote the recording
                summary = reprocess(rec, out / "runs", cfg, record=False)
            rows.append({**summary, "filter": name, "input": str(recording)})
            print_row(rows[-1])
    return rows


def _cell(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3f}"
    if isinstance(v, list):  # R as [sigma_r m, sigma_b deg]
        return "/".join(f"{x:.2f}" for x in v)
    return str(v)


def print_row(s: dict[str, Any]) -> None:
    cells = " ".join(f"{_cell(s.get(key)):>9s}" for key, _ in COLUMNS)
    print(f"{Path(s['input']).stem:10s} {s['filter']:18s} {s.get('seed', ''):>4} {cells}", flush=True)


def print_medians(rows: list[dict[str, Any]], filters: list[str]) -> None:
    print("\nmedian over robots")
    for name in filters:
        sel = [r for r in rows if r["filter"] == name]
        med: dict[str, Any] = {"input": "median", "filter": name, "seed": f"n={len(sel)}"}
        for key, _ in COLUMNS:
            vals = [r[key] for r in sel if isinstance(r.get(key), int | float)]
            med[key] = float(np.median(vals)) if vals else None
        print_row(med)


# ---------------------------------------------------------------------------------------------
# Calibration: how the numbers of common/scenarios/utias.json were estimated


def _windows(t: np.ndarray, start: float, stop: float, length: float) -> np.ndarray:
    return np.arange(start, stop - length, length)


def calibrate(data: MrclamRobot, delay: float = 0.2, window: float = 5.0) -> dict[str, float]:
    """Odometry scales and noise, and sensor noise, of one robot against its Vicon truth.

    Odometry, on consecutive ``window``-second windows with the commands shifted ``delay`` later:
    ``speed_scale`` and ``turn_scale`` are least-squares slopes of the Vicon forward displacement
    and heading change on the commanded ones; ``sigma_displacement`` and ``sigma_turn_deg`` are the
    standard deviations of the residuals over windows in which the robot was commanded to move,
    divided by √window (noise per √s). Sensor: range and bearing residuals against the Vicon pose
    and the landmark truth: robust σ (1.4826 × median absolute deviation), the share of ranges
    more than 0.4 m short (the gross outliers), and without those the :func:`variogram` of the
    errors at the lags :data:`VARIOGRAM_LAGS_S` (how much of the noise persists between sightings).
    """
    t = data.odometry_ticks / 1e6 + delay
    v, w = data.odometry[:, 0], data.odometry[:, 1]
    dt = np.diff(t)
    cum_d = np.concatenate([[0.0], np.cumsum(v[:-1] * dt)])
    cum_h = np.concatenate([[0.0], np.cumsum(w[:-1] * dt)])
    cum_a = np.concatenate([[0.0], np.cumsum((np.abs(v[:-1]) + np.abs(w[:-1]) > 0) * dt)])
    gt_t = data.truth_ticks / 1e6
    x, y, th = data.truth[:, 0], data.truth[:, 1], np.unwrap(data.truth[:, 2])
    grid = np.arange(max(t[0], gt_t[0]), min(t[-1], gt_t[-1]), 0.2)
    gx, gy, gth = np.interp(grid, gt_t, x), np.interp(grid, gt_t, y), np.interp(grid, gt_t, th)
    mid = gth[:-1] + 0.5 * np.diff(gth)
    fwd = np.concatenate([[0.0], np.cumsum(np.diff(gx) * np.cos(mid) + np.diff(gy) * np.sin(mid))])
    starts = _windows(grid, grid[0], grid[-1], window)
    ends = starts + window
    vd = np.interp(ends, grid, fwd) - np.interp(starts, grid, fwd)
    vh = np.interp(ends, grid, gth) - np.interp(starts, grid, gth)
    cd = np.interp(ends, t, cum_d) - np.interp(starts, t, cum_d)
    ch = np.interp(ends, t, cum_h) - np.interp(starts, t, cum_h)
    moving = np.interp(ends, t, cum_a) - np.interp(starts, t, cum_a) > 0.5 * window
    speed_scale = float(vd @ cd / (cd @ cd))
    turn_scale = float(vh @ ch / (ch @ ch))
    res_d = (vd - speed_scale * cd)[moving]
    res_h = (vh - turn_scale * ch)[moving]

    subject = np.array([data.subject_of_barcode.get(int(b), -1) for b in data.barcodes])
    lm = {int(i): p for i, p in zip(data.landmark_ids, data.landmarks, strict=True)}
    mt = data.measurement_ticks / 1e6
    ok = np.isin(subject, data.landmark_ids) & (mt > gt_t[0]) & (mt < gt_t[-1])
    px, py, pth = np.interp(mt[ok], gt_t, x), np.interp(mt[ok], gt_t, y), np.interp(mt[ok], gt_t, th)
    l_xy = np.array([lm[int(s)] for s in subject[ok]])
    er = data.z[ok, 0] - np.hypot(l_xy[:, 0] - px, l_xy[:, 1] - py)
    eb = wrap(data.z[ok, 1] - (np.arctan2(l_xy[:, 1] - py, l_xy[:, 0] - px) - pth))

    good = er > -0.4  # the gross outliers out, as the gate takes them out of the filter
    lagged = {
        f"{name}_lag{lag:g}s": value
        for lag in VARIOGRAM_LAGS_S
        for name, value in zip(
            ("variogram_r", "variogram_b_deg"),
            variogram(mt[ok][good], subject[ok][good], er[good], eb[good], lag),
            strict=True,
        )
    }
    return {
        "speed_scale": speed_scale,
        "turn_scale": turn_scale,
        "sigma_displacement": float(np.std(res_d) / np.sqrt(window)),
        "sigma_turn_deg": float(np.degrees(np.std(res_h)) / np.sqrt(window)),
        "sigma_r_robust": robust_sd(er),
        "sigma_b_deg_robust": float(np.degrees(robust_sd(eb))),
        "range_outliers": float(np.mean(er < -0.4)),
        "measurements": int(ok.sum()),
        **lagged,
    }


VARIOGRAM_LAGS_S = (0.0, 2.0, 5.0, 20.0)


def variogram(t: np.ndarray, landmark: np.ndarray, er: np.ndarray, eb: np.ndarray, lag: float) -> tuple[float, float]:
    """√(½ E[(e' - e)²]) of the range (m) and bearing (deg) errors over sightings of one landmark.

    Each sighting at time t is paired with the next sighting of the same landmark more than ``lag``
    seconds later (and less than ``lag`` + 1 s): lag 0 is the consecutive sighting the paired R
    statistic differences. For white noise every lag gives the noise σ; a value rising with the lag
    means errors that persist from sighting to sighting, which such differences cancel.
    """
    first, second = [], []
    for k in np.unique(landmark):
        idx = np.flatnonzero(landmark == k)
        tk = t[idx]
        j = np.searchsorted(tk, tk + lag, side="right")  # the first sighting more than lag later
        has = j < len(tk)
        has[has] &= tk[j[has]] - tk[has] < lag + 1.0
        first.append(idx[has])
        second.append(idx[j[has]])
    a, b = np.concatenate(first), np.concatenate(second)
    if len(a) == 0:
        return float("nan"), float("nan")
    return (
        float(np.sqrt(0.5 * np.mean((er[b] - er[a]) ** 2))),
        float(np.degrees(np.sqrt(0.5 * np.mean(wrap(eb[b] - eb[a]) ** 2)))),
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=DATA, help=f"the MRCLAM dataset folder (default {DATA})")
    p.add_argument("--robots", default="2,3,4,5", help="robots to run, comma-separated (default 2,3,4,5)")
    p.add_argument("--filters", default=FILTERS, help=f"filters, comma-separated (default {FILTERS})")
    p.add_argument("--seeds", default="1", help="seeds, comma-separated (default 1)")
    p.add_argument("--out", type=Path, default=Path("/tmp/utias_compare"), help="folder for recordings and results")
    p.add_argument("--duration", type=float, help="import only the first S seconds (default: all)")
    p.add_argument(
        "--odometry-delay",
        type=float,
        default=DEFAULT_ODOMETRY_DELAY,
        help=f"passed to the importer (default {DEFAULT_ODOMETRY_DELAY} s)",
    )
    p.add_argument("--calibrate", action="store_true", help="print the calibration statistics per robot and stop")
    args = p.parse_args(argv)
    if not args.data.is_dir():
        print(f"utias_compare: no dataset at {args.data}", file=sys.stderr)
        return 1
    robots = [int(r) for r in args.robots.split(",")]
    if args.calibrate:
        for r in robots:
            print(f"robot {r}: " + json.dumps({k: round(v, 4) for k, v in calibrate(load_robot(args.data, r)).items()}))
        return 0
    filters = [f for f in args.filters.split(",") if f]
    args.out.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"{'robot':10s} {'filter':18s} {'seed':>4s} " + " ".join(f"{label:>9s}" for _, label in COLUMNS))
    rows: list[dict[str, Any]] = []
    for r in robots:
        recording = args.out / f"robot{r}.mcap"
        import_utias(args.data, r, recording, duration=args.duration, odometry_delay=args.odometry_delay)
        rows.extend(run_filters(recording, filters, seeds, args.out))
    if len(robots) > 1 or len(seeds) > 1:
        print_medians(rows, filters)
    (args.out / "results.json").write_text(json.dumps(rows, indent=2, sort_keys=True, default=float) + "\n")
    print(f"\nresults: {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
