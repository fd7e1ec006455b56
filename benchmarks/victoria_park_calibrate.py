"""The Victoria Park vehicle and sensor model against GPS: the study the ``victoria-park`` preset was set from.

Everything here runs on the importer's stream (``common/tools/importers/victoria_park.py``: its
steps, scans, GPS fixes with the outliers removed, start pose), with no filter:

- **Dead reckoning**: the ``ackermann`` model integrated from the importer's start pose, scored at
  the laser point (where the GPS antenna is) and at the rear axle, over the first 60 s, 300 s and
  the whole run; and without the encoder offset (H = 0).
- **The model's parameters**: the whole run cut into windows (``--window`` s), each with its own
  start pose, and a speed scale, a steering scale, a steering offset and the antenna's mount (a, b)
  shared by all, fitted by least squares to the GPS fixes (none of them, the scales, the scales and
  the offset, all). Windows with less than half their time covered by fixes
  or under 20 m of travel are skipped.
- **Odometry noise**: between two fixes T seconds apart (both moving at least ``MIN_SPEED``), the
  change of the GPS course (the chord over ±2 fixes) against the dead-reckoned laser point's, and
  the GPS chord length against the dead-reckoned one. Their spread at several T, converted to the
  per-step noise of the filter's model: a steering error σ_α per 25 ms step gives the heading a
  random walk of standard deviation v σ_α √(dt T) / L over T at speed v; a speed error σ_v per step
  gives the distance one of σ_v √(dt T).
- **Bearing offset**: how far apart the trees of scans 10 apart land, per bearing offset added to
  every detection, with dead reckoning as is and with the fitted steering offset (a laser turned by δ
  on its mount shifts each tree sideways by about δ times the distance driven between the scans).
- **Sensor noise**: each scan's trees against those of the scan ``lag`` scans later, moved by the
  dead-reckoned motion between them (a few centimetres of error over 2 s), mutual nearest
  neighbours within 1.5 m; the robust spread (1.4826 MAD) of the range and bearing differences,
  divided by √2 (two detections' noise).

Example (the tables of docs/results/victoria_park.md)::

    nice -n 10 python3 benchmarks/victoria_park_calibrate.py
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from swarmslam.common.studies.experiment import robust_sd
from swarmslam.common.tools.importers.victoria_park import (
    ENCODER_OFFSET,
    SENSOR_OFFSET,
    WHEELBASE,
    VictoriaParkRun,
    build_run,
    default_file,
    load_mat,
)

MIN_SPEED = 2.0  # m/s: both ends of a noise pair move at least this fast (a well-defined GPS course)
LAGS_T = (1.0, 5.0, 10.0, 20.0, 40.0)  # s between the two fixes of a noise pair
SCAN_LAGS = (1, 5, 10)  # scans between the two scans of a sensor pair
MATCH_M = 1.5  # m: trees of two scans further apart are not the same tree
BEARING_OFFSETS = (-2.0, -1.5, -1.0, -0.75, -0.5, -0.25, 0.0, 0.5)  # deg


def dead_reckon(
    run: VictoriaParkRun,
    start: np.ndarray,
    *,
    first: int = 0,
    last: int | None = None,
    wheelbase: float = WHEELBASE,
    encoder_offset: float = ENCODER_OFFSET,
    speed_scale: float = 1.0,
    turn_scale: float = 1.0,
    steer_offset: float = 0.0,
) -> np.ndarray:
    """Rear-axle poses (n + 1, 3) after steps ``first``..``last`` - 1 (0-based), from ``start``: the
    ``ackermann`` model (``common/models.py``, ``ackermann_predict``) step by step, in closed form,
    on the controls (``speed_scale`` v, ``turn_scale`` α + ``steer_offset`` rad)."""
    v = run.u[first:last, 0] * speed_scale
    tg = np.tan(run.u[first:last, 1] * turn_scale + steer_offset)
    vcdt = v * run.dt[first:last] / (1.0 - tg * encoder_offset / wheelbase)
    phi = start[2] + np.concatenate([[0.0], np.cumsum(vcdt * tg / wheelbase)])
    x = start[0] + np.concatenate([[0.0], np.cumsum(vcdt * np.cos(phi[:-1]))])
    y = start[1] + np.concatenate([[0.0], np.cumsum(vcdt * np.sin(phi[:-1]))])
    return np.stack([x, y, phi], axis=1)


def mount(poses: np.ndarray, a: float, b: float) -> np.ndarray:
    """The point (n, 2) mounted at (a ahead, b left) of the poses (n, 3)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.stack([poses[:, 0] + a * c - b * s, poses[:, 1] + a * s + b * c], axis=1)


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1)))) if len(e) else float("nan")


def dead_reckoning_table(run: VictoriaParkRun) -> list[dict]:
    """RMS distance from GPS at the fixes, per span, at the laser and at the axle, with and without H."""
    start = np.asarray(run.world["start_pose"])
    idx = np.flatnonzero(run.valid)
    rows = []
    for label, h in (("H = 0.76 m", ENCODER_OFFSET), ("H = 0", 0.0)):
        poses = dead_reckon(run, start, encoder_offset=h)[1:]
        for span in (60.0, 300.0, float("inf")):
            k = idx[run.step_t[idx] <= span]
            laser = mount(poses[k], *SENSOR_OFFSET) - run.truth[k, :2]
            axle = poses[k, :2] - run.truth[k, :2]
            rows.append(
                {
                    "model": label,
                    "span_s": span,
                    "fixes": int(len(k)),
                    "laser_rms_m": rms(laser),
                    "axle_rms_m": rms(axle),
                }
            )
    return rows


def windows(run: VictoriaParkRun, length: float) -> list[tuple[int, int, np.ndarray]]:
    """(first step, end step, valid step indices) of the windows worth fitting (module docstring)."""
    out = []
    t_end = float(run.step_t[-1])
    t0 = 0.0
    idx = np.flatnonzero(run.valid)
    while t0 + length <= t_end:
        first = int(np.searchsorted(run.step_t, t0))
        end = int(np.searchsorted(run.step_t, t0 + length))
        k = idx[(idx >= first) & (idx < end)]
        travel = float(np.sum(np.abs(run.u[first:end, 0]) * run.dt[first:end]))
        if len(k) >= 0.5 * length / 0.2 and travel >= 20.0:
            out.append((first, end, k))
        t0 += length
    return out


FIT_PARAMETERS = ("speed_scale", "turn_scale", "steer_offset_deg", "a_m", "b_m")


def fit_model(run: VictoriaParkRun, length: float, free: tuple[str, ...]) -> dict:
    """Least squares over the windows of the ``free`` model parameters (the others at the preset's
    values: scales 1, no steering offset, the literature's mount), each window with its own start pose."""
    wins = windows(run, length)
    starts = []
    for _, _, k in wins:  # initial guesses: the window's first fix, the heading of its first metres
        p = run.truth[k[0], :2]
        q = run.truth[k[min(len(k) - 1, 10)], :2]
        h = math.atan2(q[1] - p[1], q[0] - p[0])
        starts.append([p[0] - SENSOR_OFFSET[0] * math.cos(h), p[1] - SENSOR_OFFSET[0] * math.sin(h), h])
    fixed = dict(zip(FIT_PARAMETERS, (1.0, 1.0, 0.0, *SENSOR_OFFSET), strict=True))

    def residuals(theta: np.ndarray) -> np.ndarray:
        v = {**fixed, **dict(zip(free, theta[: len(free)], strict=True))}
        scales = {"speed_scale": v["speed_scale"], "turn_scale": v["turn_scale"]}
        res = []
        for w, (first, end, k) in enumerate(wins):
            pose0 = theta[len(free) + 3 * w : len(free) + 3 * w + 3]
            offset = math.radians(v["steer_offset_deg"])
            poses = dead_reckon(run, pose0, first=first, last=end, steer_offset=offset, **scales)[1:]
            res.append((mount(poses[k - first], v["a_m"], v["b_m"]) - run.truth[k, :2]).ravel())
        return np.concatenate(res)

    sol = least_squares(residuals, np.array([fixed[f] for f in free] + [v for p in starts for v in p]), x_scale="jac")
    r = residuals(sol.x).reshape(-1, 2)
    fitted = {**fixed, **dict(zip(free, (float(x) for x in sol.x[: len(free)]), strict=True))}
    return {
        "free": "+".join(free) or "none",
        "windows": len(wins),
        "fixes": int(len(r)),
        **fitted,
        "residual_rms_m": rms(r),
    }


def course(points: np.ndarray, i: int) -> float | None:
    """The GPS course (rad) at fix ``i``: the chord from fix i - 2 to i + 2, None if under 2 m."""
    d = points[i + 2] - points[i - 2]
    return math.atan2(d[1], d[0]) if math.hypot(d[0], d[1]) >= 2.0 else None


def odometry_noise(run: VictoriaParkRun) -> list[dict]:
    """Course-change and chord-length errors of dead reckoning against GPS per separation T."""
    idx = np.flatnonzero(run.valid)
    t = run.step_t[idx]
    g = run.truth[idx, :2]
    laser = mount(dead_reckon(run, np.asarray(run.world["start_pose"]))[1:][idx], *SENSOR_OFFSET)
    speed = run.u[idx, 0]
    ok = np.zeros(len(idx), dtype=bool)
    ok[2:-2] = (t[4:] - t[:-4] < 0.85) & (speed[2:-2] >= MIN_SPEED)  # five consecutive fixes, moving
    mean_v = float(np.median(speed[speed >= MIN_SPEED]))
    rows = []
    for lag in LAGS_T:
        dh, dd, ratio, vs = [], [], [], []
        for i in np.flatnonzero(ok):
            j = int(np.searchsorted(t, t[i] + lag))
            if j >= len(t) or not ok[j] or t[j] - t[i] > lag + 0.3:
                continue
            cg_i, cg_j, cd_i, cd_j = course(g, i), course(g, j), course(laser, i), course(laser, j)
            if None in (cg_i, cg_j, cd_i, cd_j):
                continue
            dh.append(math.remainder((cg_j - cg_i) - (cd_j - cd_i), 2 * math.pi))
            lg, ld = float(np.hypot(*(g[j] - g[i]))), float(np.hypot(*(laser[j] - laser[i])))
            dd.append(lg - ld)
            ratio.append(lg / ld if ld > 1.0 else np.nan)
            vs.append(0.5 * (speed[i] + speed[j]))
        dh_a, dd_a = np.asarray(dh), np.asarray(dd)
        robust_h, robust_d = robust_sd(dh_a), robust_sd(dd_a)
        dt = 0.025
        rows.append(
            {
                "T_s": lag,
                "pairs": int(len(dh_a)),
                "speed_m_s": float(np.median(vs)),
                "course_change_err_deg": math.degrees(robust_h),
                "course_change_bias_deg": math.degrees(float(np.median(dh_a))),
                "sigma_steer_deg_per_step": math.degrees(robust_h * WHEELBASE / (mean_v * math.sqrt(dt * lag))),
                "chord_err_m": robust_d,
                "chord_ratio": float(np.nanmedian(ratio)),
                "sigma_v_per_step": robust_d / math.sqrt(dt * lag),
            }
        )
    return rows


def matched_trees(
    run: VictoriaParkRun, lag: int, steer_offset: float = 0.0, bearing_offset: float = 0.0, every: int = 1
) -> tuple[np.ndarray, ...]:
    """Trees of scan k and scan k + ``lag`` (every ``every``-th k) that are mutual nearest neighbours
    within ``MATCH_M`` once placed by dead reckoning: (range difference, bearing difference, range,
    distance apart), each (n,); ``bearing_offset`` (rad) is added to every bearing."""
    poses = dead_reckon(run, np.asarray(run.world["start_pose"]), steer_offset=steer_offset)
    sensor = np.concatenate([mount(poses, *SENSOR_OFFSET), poses[:, 2:3]], axis=1)  # sensor[s] after step s
    dr, db, rr, dd = [], [], [], []
    for k in range(0, len(run.scan_z) - lag, every):
        za, zb = run.scan_z[k], run.scan_z[k + lag]
        if not len(za) or not len(zb):
            continue
        pa, pb = sensor[run.scan_step[k]], sensor[run.scan_step[k + lag]]
        ba, bb = pa[2] + za[:, 1] + bearing_offset, pb[2] + zb[:, 1] + bearing_offset
        wa = pa[:2] + za[:, :1] * np.stack([np.cos(ba), np.sin(ba)], axis=1)
        wb = pb[:2] + zb[:, :1] * np.stack([np.cos(bb), np.sin(bb)], axis=1)
        d = wa - pb[:2]
        c, s = math.cos(pb[2]), math.sin(pb[2])
        ra = np.hypot(d[:, 0], d[:, 1])
        bearing_a = np.arctan2(-s * d[:, 0] + c * d[:, 1], c * d[:, 0] + s * d[:, 1]) - bearing_offset
        dist = np.hypot(wa[:, None, 0] - wb[None, :, 0], wa[:, None, 1] - wb[None, :, 1])
        ja, jb = np.argmin(dist, axis=1), np.argmin(dist, axis=0)
        for i, j in enumerate(ja):
            if jb[j] == i and dist[i, j] < MATCH_M:
                dr.append(zb[j, 0] - ra[i])
                db.append(math.remainder(zb[j, 1] - bearing_a[i], 2 * math.pi))
                rr.append(zb[j, 0])
                dd.append(dist[i, j])
    return np.asarray(dr), np.asarray(db), np.asarray(rr), np.asarray(dd)


def bearing_offsets(run: VictoriaParkRun, steer_offsets: tuple[float, ...]) -> list[dict]:
    """How well trees seen 10 scans apart coincide, per steering offset and bearing offset (deg)."""
    rows = []
    for so in steer_offsets:
        for bo in BEARING_OFFSETS:
            *_, dd = matched_trees(run, 10, math.radians(so), math.radians(bo), every=2)
            rows.append(
                {
                    "steer_offset_deg": so,
                    "bearing_offset_deg": bo,
                    "pairs": int(len(dd)),
                    "median_apart_m": float(np.median(dd)),
                    "rms_apart_m": float(np.sqrt(np.mean(dd**2))),
                }
            )
    return rows


def sensor_noise(run: VictoriaParkRun) -> list[dict]:
    """Range and bearing differences of the same trees seen ``lag`` scans apart (module docstring)."""
    rows = []
    for lag in SCAN_LAGS:
        dr_a, db_a, rr_a, _ = matched_trees(run, lag)
        near, far = rr_a < 20.0, rr_a >= 20.0

        def spread(x: np.ndarray) -> float:
            return 1.4826 * float(np.median(np.abs(x - np.median(x)))) / math.sqrt(2.0)

        rows.append(
            {
                "lag_scans": lag,
                "pairs": int(len(dr_a)),
                "sigma_r_m": spread(dr_a),
                "sigma_r_under_20m": spread(dr_a[near]),
                "sigma_r_over_20m": spread(dr_a[far]),
                "sigma_b_deg": math.degrees(spread(db_a)),
                "sigma_b_deg_under_20m": math.degrees(spread(db_a[near])),
                "sigma_b_deg_over_20m": math.degrees(spread(db_a[far])),
                "share_over_1m_range": float(np.mean(np.abs(dr_a) > 1.0)),
            }
        )
    return rows


def table(rows: list[dict]) -> str:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    fmt = [(lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)) for _ in keys]
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(f(r.get(k, "")) for f, k in zip(fmt, keys, strict=True)) + " |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--file", type=Path, default=None, help="VictoriaPark.mat (default: the data folder's)")
    p.add_argument("--window", type=float, default=20.0, help="window of the model fit, s (default 20)")
    p.add_argument("--json", action="store_true", help="print JSON instead of Markdown tables")
    args = p.parse_args(argv)
    path = args.file or default_file()
    if not path.is_file():
        print(f"{path}: not found (set SWARMSLAM_DATA to the data folder)", file=sys.stderr)
        return 2
    run = build_run(load_mat(path), source=str(path))
    fits = [
        fit_model(run, args.window, free)
        for free in (
            (),
            ("speed_scale", "turn_scale"),
            ("speed_scale", "turn_scale", "steer_offset_deg"),
            FIT_PARAMETERS,
        )
    ]
    out = {
        "dead_reckoning": dead_reckoning_table(run),
        "model_fit": fits,
        "odometry_noise": odometry_noise(run),
        "sensor_noise": sensor_noise(run),
        "bearing_offset": bearing_offsets(run, (0.0, round(fits[2]["steer_offset_deg"], 2))),
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for name, rows in out.items():
            print(f"## {name}\n\n{table(rows)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
