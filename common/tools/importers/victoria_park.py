"""The Victoria Park dataset (J. Guivant and E. Nebot, ACFR) as a recording the pipeline runs.

A utility car drives about 26 minutes through a park; a 180° laser in front sees trees, which the
dataset's detector turns into (range, bearing, diameter) triples. There are no landmark ids (data
association is unknown) and the only reference is GPS, with dropouts under the trees. The
MATLAB v5 file holds, all times in seconds on one clock:

- ``ut`` (3, N), ``timeUt`` (1, N): the rear left wheel's encoder speed (m/s), the steering angle
  (rad) and a row of zeros, every 25 ms;
- ``zt`` (1, K) cells, ``timeZt`` (1, K): per scan a (3, n) array of range (m), bearing (rad, 0 to π
  across the laser's field, π/2 straight ahead) and trunk diameter (m); an empty scan is (0, 0);
- ``gps`` (2, G), ``timeGps`` (1, G): GPS x, y (m) in a local frame.

The recording gets the topics of a simulated run (world, truth, control, scan, end:
``common/messages.py``), so ``swarmslam reprocess``, ``replay`` and ``monitor`` run on it unchanged.

How the stream is built
-----------------------
Times are integer microseconds inside (the file holds milliseconds), so equal times compare
exactly; message times ``t`` are seconds since the first control record.

- **Controls.** u = (encoder speed v, steering angle α), the ``ackermann`` model's inputs (the pose
  is the rear axle's centre; the model converts the left wheel's speed to the centre's). As in the
  UTIAS importer, record i holds over (Tᵢ, Tᵢ₊₁]; the last record only ends the last interval.
- **Scans.** Each scan of the file at τ in (first control time, last control time] follows the
  control step that ends at τ: the 25 ms interval holding τ is split there into two steps with the
  same command and their own dt (``split_steps`` counts the extra steps), so the filter predicts to
  each scan's time exactly; a scan at a control time follows that step. All of a scan's detections
  are kept, (range, bearing − π/2 wrapped to [-π, π]) in the vehicle frame, ids -1 (unknown
  association). The trunk diameter is not carried: the scan message has no field for it and the
  filters do not use it. Empty scans are kept as scans with no detection (``empty_scans``; the
  laser saw no tree, which is evidence against trees mapped in its field); scans outside the
  controls' span have no control to follow and are dropped (``scans_outside``,
  ``detections_outside``).
- **Truth.** GPS is the reference, measured at the GPS antenna, which sits at the laser: the world
  message says so (``truth_point`` = the laser's mount, ``truth_heading`` False). The schema wants
  a truth message per control step: it is valid only at the step whose time is nearest to a GPS
  fix, when that is within half a control interval (12.5 ms; at 4.5 m/s that is 6 cm, far below
  the GPS noise), with pose (x, y, 0). Every other step carries ``valid`` False and a placeholder,
  the last valid fix (the start fix before the first). The evaluator so scores the laser point at
  the GPS times only.
- **GPS outliers.** A rule on the fixes and the encoder alone, fixed in this code before any
  filter result was seen, and revised once, on the same data alone, after a test showed the first
  version's blind spot (docs/results/victoria_park.md). The fixes fall into segments: consecutive fixes at
  most ``gap`` seconds apart (GPS runs at 5 Hz; a longer gap is a dropout). Inside a segment, a
  Hampel filter on x and on y: over the window of ``half_window`` fixes on each side, cut at the
  segment's ends, the fix included, a fix whose x or y is farther from the window's median than
  max(``floor`` m, ``sigmas`` × 1.4826 × the window's median absolute deviation) is removed. (A
  window across a dropout, the first version, mixes two parts of the path, and a jump towards the
  far part then sits at the median: it goes unseen.) A fix in a segment too short for a window of
  3 (``gps_isolated``) is instead held to the car's motion: it is removed when its distance from the
  nearest kept, non-isolated fix before or after it exceeds the laser's path length between their
  times (the ``ackermann`` model on the encoder, at the laser's mount) by more than ``floor``. It
  runs on all the file's fixes, so a shorter import (``duration``) removes the same ones. With the
  defaults (3 fixes, 3σ, 3 m, 1 s) it removes 17 of the real file's 4,466 fixes
  (``gps_outliers``, their times in ``gps_outlier_times``): four isolated fixes inside dropouts,
  the gross one at 1244.3 s (136 m off) and three 4-9 m beyond the laser's reach from a neighbour
  (318.5, 1320.5 and 1330.3 s); and 13 jumps of 3-8 m from the previous fix where the car moved
  about 0.6 m, 12 of them at the last fix before a gap and one at the first after a dropout.
  Standing still the fixes scatter 0.06 m; moving, a window's median follows the path to a few
  centimetres.
- **Start.** The filter starts at the first control time (the car stands still there). The laser
  is put at the start fix: the first valid fix at or after the first control whose encoder speed
  exceeds ``MOVING_SPEED`` (the first valid fix when the car never moves in the imported span; it
  has moved a few centimetres by then). The heading is the direction of the GPS track over the
  first ``heading_distance`` metres of motion: the principal axis of the valid fixes from the start
  fix to the first one at least that far from it, pointing from the first to the last. The rear
  axle is then the laser point minus R(φ)·(a, b), the laser's mount (``SENSOR_OFFSET``).
- **World.** No known landmarks or waypoints; the vehicle model of the literature (Guivant and
  Nebot 2001): wheelbase ``WHEELBASE``, the encoder wheel ``ENCODER_OFFSET`` left of the rear
  axle's centre, the laser ``SENSOR_OFFSET`` (ahead, left) of it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.models import wrap
from swarmslam.common.tools.importers.utias import TICKS_PER_S, ImportedRun, stamped, to_ticks
from swarmslam.common.world import data_root

DATA_FILE = Path("victoria_park") / "VictoriaPark.mat"
WORLD_NAME = "victoria_park"
SCENARIO = "victoria-park"
WHEELBASE = 2.83  # m, L: rear axle to front axle
ENCODER_OFFSET = 0.76  # m, H: the encoder wheel left of the rear axle's centre
SENSOR_OFFSET = (3.78, 0.50)  # m, (a ahead, b left) of the rear axle's centre: the laser, and the GPS antenna
DEFAULT_HEADING_DISTANCE = 10.0  # m of GPS track for the start heading
MOVING_SPEED = 0.05  # m/s: the encoder speed above which the car is moving (at rest it reads 0)
EVIDENCE_RANGE = 30.0  # m: the detector reports 61-80 % of the mapped trees in view within it, 2-32 % beyond
TRUNK_RADIUS = 0.2  # m: the detections' median diameter is 0.42 m (quartiles 0.27-0.61)
R_FLOOR_BEARING = 0.01  # rad: the default floor, about the half-width of a median trunk at the median range (24 m)
MAD_TO_SIGMA = 1.4826  # σ of a normal distribution per median absolute deviation


def default_file() -> Path:
    """The dataset in the data folder (``victoria_park/VictoriaPark.mat``; it may not exist)."""
    return data_root(required=False) / DATA_FILE


@dataclass(frozen=True)
class VictoriaParkData:
    """The file's arrays; times in integer microseconds of the file's clock, each sorted."""

    control_ticks: np.ndarray  # (N,)
    controls: np.ndarray  # (N, 2): encoder speed (m/s), steering angle (rad)
    scan_ticks: np.ndarray  # (K,)
    scans: list[np.ndarray]  # K arrays (n, 3): range (m), bearing (rad, 0..π, π/2 ahead), diameter (m)
    gps_ticks: np.ndarray  # (G,)
    gps: np.ndarray  # (G, 2): x, y (m)


def _row(m: dict[str, Any], name: str, path: Path) -> np.ndarray:
    if name not in m:
        raise ValueError(f"{path}: no variable {name!r} (is this the Victoria Park .mat file?)")
    return np.asarray(m[name], dtype=np.float64).reshape(-1)


def _detections(cell: Any, path: Path, k: int) -> np.ndarray:
    a = np.asarray(cell, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[0] != 3:
        raise ValueError(f"{path}: scan {k} of zt has shape {a.shape}, expected (3, n)")
    return np.ascontiguousarray(a.T)


def load_mat(path: str | Path) -> VictoriaParkData:
    """Read ``ut``/``timeUt``, ``zt``/``timeZt`` and ``gps``/``timeGps`` (module docstring)."""
    import scipy.io

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (the Victoria Park dataset is victoria_park/VictoriaPark.mat)")
    m = scipy.io.loadmat(path)
    ut = np.asarray(m.get("ut", np.zeros((0, 0))), dtype=np.float64)
    tu = _row(m, "timeUt", path)
    if ut.ndim != 2 or ut.shape[0] < 2 or ut.shape[1] != len(tu):
        raise ValueError(f"{path}: ut must be (3, N) with N = len(timeUt) = {len(tu)}, not {ut.shape}")
    if "zt" not in m:
        raise ValueError(f"{path}: no variable 'zt' (is this the Victoria Park .mat file?)")
    cells = np.asarray(m["zt"], dtype=object).reshape(-1)
    tz = _row(m, "timeZt", path)
    if len(cells) != len(tz):
        raise ValueError(f"{path}: zt has {len(cells)} scans but timeZt {len(tz)} times")
    gps = np.asarray(m.get("gps", np.zeros((0, 0))), dtype=np.float64)
    tg = _row(m, "timeGps", path)
    if gps.ndim != 2 or gps.shape[0] != 2 or gps.shape[1] != len(tg):
        raise ValueError(f"{path}: gps must be (2, G) with G = len(timeGps) = {len(tg)}, not {gps.shape}")
    scans = [_detections(c, path, k) for k, c in enumerate(cells)]
    for name, a in (("ut", ut[:2]), ("gps", gps), ("timeUt", tu), ("timeZt", tz), ("timeGps", tg)):
        if not np.isfinite(a).all():
            raise ValueError(f"{path}: {name} holds NaN or infinite values")
    if any(not np.isfinite(s).all() for s in scans):
        raise ValueError(f"{path}: zt holds NaN or infinite values")
    ct, cu = to_ticks(tu), np.ascontiguousarray(ut[:2].T)
    st, gt = to_ticks(tz), to_ticks(tg)
    order_c, order_s, order_g = (np.argsort(t, kind="stable") for t in (ct, st, gt))
    return VictoriaParkData(
        control_ticks=ct[order_c],
        controls=cu[order_c],
        scan_ticks=st[order_s],
        scans=[scans[k] for k in order_s],
        gps_ticks=gt[order_g],
        gps=np.ascontiguousarray(gps.T[order_g]),
    )


@dataclass(frozen=True)
class OutlierRule:
    """The GPS outlier rule's parameters (module docstring, "GPS outliers")."""

    half_window: int = 3  # fixes on each side of a fix in the Hampel window
    sigmas: float = 3.0  # robust standard deviations from the window's median
    floor: float = 3.0  # m: no fix closer than this to the median (or to the car's path) is removed
    gap: float = 1.0  # s: fixes further apart than this lie in different segments

    def __post_init__(self) -> None:
        if self.half_window < 1 or self.sigmas <= 0 or self.floor < 0 or self.gap <= 0:
            raise ValueError("the GPS outlier rule needs half_window >= 1, sigmas > 0, floor >= 0 and gap > 0")


def hampel_outliers(
    points: np.ndarray, half_window: int, sigmas: float, floor: float, segment: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The Hampel filter on points (G, 2): which it removes (G,), and which it cannot test (G,).

    Per axis, over the window of ``half_window`` points on each side with the point itself, cut at
    the ends and where ``segment`` (G,) labels change: an outlier is farther from the window's
    median than max(``floor``, ``sigmas`` × 1.4826 × the median absolute deviation from it). A
    point is removed when either axis calls it an outlier; a window of fewer than 3 points tests
    nothing.
    """
    if half_window < 1 or sigmas <= 0 or floor < 0:
        raise ValueError("the Hampel filter needs half_window >= 1, sigmas > 0 and floor >= 0")
    g = len(points)
    seg = np.zeros(g, dtype=np.int64) if segment is None else np.asarray(segment)
    out = np.zeros(g, dtype=bool)
    untested = np.zeros(g, dtype=bool)
    for i in range(g):
        idx = np.arange(max(0, i - half_window), min(g, i + half_window + 1))
        w = points[idx[seg[idx] == seg[i]]]
        if len(w) < 3:
            untested[i] = True
            continue
        med = np.median(w, axis=0)
        mad = np.median(np.abs(w - med), axis=0)
        out[i] = bool(np.any(np.abs(points[i] - med) > np.maximum(floor, sigmas * MAD_TO_SIGMA * mad)))
    return out, untested


def laser_travel(
    control_ticks: np.ndarray, controls: np.ndarray, offset: tuple[float, float] = SENSOR_OFFSET
) -> np.ndarray:
    """The laser's path length (m) from the first control record to each record (N,), by the
    ``ackermann`` model: the rear axle's centre moves at vc = v / (1 - tan(α) H / L) and turns at
    ω = vc tan(α) / L, so a point (a ahead, b left) moves at |(vc - ω b, ω a)|."""
    v, tg = np.abs(controls[:-1, 0]), np.tan(controls[:-1, 1])
    vc = v / (1.0 - tg * ENCODER_OFFSET / WHEELBASE)
    w = vc * tg / WHEELBASE
    speed = np.hypot(vc - w * offset[1], w * offset[0])
    return np.concatenate([[0.0], np.cumsum(speed * np.diff(control_ticks) / TICKS_PER_S)])


def gps_outliers(data: VictoriaParkData, rule: OutlierRule) -> tuple[np.ndarray, np.ndarray]:
    """Which of the file's fixes the rule removes (G,), and which were isolated (G,) (module docstring)."""
    t, p = data.gps_ticks, data.gps
    segment = np.concatenate([[0], np.cumsum(np.diff(t) > rule.gap * TICKS_PER_S)]).astype(np.int64)
    out, isolated = hampel_outliers(p, rule.half_window, rule.sigmas, rule.floor, segment)
    travel = np.interp(t, data.control_ticks, laser_travel(data.control_ticks, data.controls))
    anchor = np.flatnonzero(~out & ~isolated)
    for i in np.flatnonzero(isolated):
        k = int(np.searchsorted(anchor, i))
        for j in (anchor[k - 1] if k > 0 else None, anchor[k] if k < len(anchor) else None):
            if j is not None and math.hypot(*(p[i] - p[j])) > abs(travel[i] - travel[j]) + rule.floor:
                out[i] = True
    return out, isolated


def axle_from_laser(point: np.ndarray, heading: float, offset: tuple[float, float] = SENSOR_OFFSET) -> np.ndarray:
    """The rear axle's pose (3,) whose laser, mounted at ``offset`` (ahead, left), is at ``point``."""
    a, b = offset
    c, s = math.cos(heading), math.sin(heading)
    return np.array([point[0] - (a * c - b * s), point[1] - (a * s + b * c), heading])


def track_heading(points: np.ndarray) -> float:
    """The direction (rad) of the principal axis of ``points`` (n, 2), pointing from the first to the last."""
    d = points - points.mean(axis=0)
    cov = d.T @ d
    w, v = np.linalg.eigh(cov)
    axis = v[:, int(np.argmax(w))]
    if float(axis @ (points[-1] - points[0])) < 0:
        axis = -axis
    return math.atan2(float(axis[1]), float(axis[0]))


@dataclass
class VictoriaParkStats:
    """What the import kept and dropped, and the values of its rules (module docstring).

    ``scans_in_file`` = ``scans_outside`` + ``scans`` (``empty_scans`` of them without a detection);
    ``detections`` = ``detections_outside`` + ``detections_used``; ``gps_fixes`` counts the file's
    fixes, ``gps_isolated`` those the Hampel window cannot test, ``gps_outliers`` those the rule
    removes (anywhere in the file), and
    ``steps_with_truth`` the steps a kept fix validates. Times ``*_t`` are in the file's clock (s).
    """

    source: str
    t0: float  # the first control time in the file's clock: t = 0 of the recording
    duration_s: float
    control_records: int
    control_steps: int
    split_steps: int
    scans_in_file: int
    scans_outside: int
    scans: int
    empty_scans: int
    detections: int
    detections_outside: int
    detections_used: int
    gps_fixes: int
    gps_isolated: int
    gps_outliers: int
    gps_outlier_times: list[float]
    steps_with_truth: int
    steps_without_truth: int
    truth_heading: bool
    outlier_half_window: int
    outlier_sigmas: float
    outlier_floor_m: float
    outlier_gap_s: float
    moving_speed: float
    motion_start_t: float | None  # the first control with the encoder above moving_speed
    start_fix_t: float
    start_fix: list[float]  # x, y of the laser at the start
    heading_fix_t: float  # the last fix of the start heading's track
    heading_distance_m: float
    heading_fixes: int
    start_heading_deg: float
    start_pose: list[float]  # the rear axle: x, y, heading (rad)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class VictoriaParkRun(ImportedRun):
    """The input stream (``ImportedRun``'s arrays and messages) with this importer's stats."""

    stats: VictoriaParkStats  # type: ignore[assignment]


def start_rule(
    data: VictoriaParkData,
    keep: np.ndarray,
    controls: tuple[np.ndarray, np.ndarray],
    heading_distance: float = DEFAULT_HEADING_DISTANCE,
) -> dict[str, Any]:
    """The start fix, the track of the start heading and the rear axle's start pose (module docstring).

    ``keep`` (G,) marks the fixes the outlier rule keeps; ``controls`` are the imported records'
    ticks and values. Returns the values the stats record.
    """
    gt, gp = data.gps_ticks[keep], data.gps[keep]
    if len(gt) == 0:
        raise ValueError("no GPS fix is left to start from")
    ct, cu = controls
    moving = np.flatnonzero(cu[:, 0] > MOVING_SPEED)
    motion_tick = int(ct[moving[0]]) if len(moving) else None
    first = int(np.searchsorted(gt, motion_tick, side="left")) if motion_tick is not None else 0
    if first >= len(gt):
        first = 0
    p0 = gp[first]
    far = np.flatnonzero(np.hypot(gp[first:, 0] - p0[0], gp[first:, 1] - p0[1]) >= heading_distance)
    if not len(far):
        raise ValueError(f"the GPS track never gets {heading_distance} m from the start fix: no start heading")
    last = first + int(far[0])
    heading = track_heading(gp[first : last + 1])
    pose = axle_from_laser(p0, heading)
    return {
        "motion_start_t": None if motion_tick is None else motion_tick / TICKS_PER_S,
        "start_fix_t": float(gt[first] / TICKS_PER_S),
        "start_fix": [float(p0[0]), float(p0[1])],
        "heading_fix_t": float(gt[last] / TICKS_PER_S),
        "heading_fixes": int(last - first + 1),
        "start_heading_deg": math.degrees(heading),
        "start_pose": pose,
    }


def build_run(
    data: VictoriaParkData,
    *,
    source: str = "",
    duration: float | None = None,
    outlier_rule: OutlierRule = OutlierRule(),
    heading_distance: float = DEFAULT_HEADING_DISTANCE,
) -> VictoriaParkRun:
    """The input stream of ``data`` (module docstring); ``duration`` keeps the first seconds only."""
    ct, cu = data.control_ticks, data.controls
    if duration is not None:
        if duration <= 0:
            raise ValueError(f"duration must be positive, not {duration}")
        keep_c = ct - ct[0] <= int(round(duration * TICKS_PER_S)) if len(ct) else np.zeros(0, dtype=bool)
        ct, cu = ct[keep_c], cu[keep_c]
    if len(ct) < 2 or np.any(np.diff(ct) <= 0):
        raise ValueError("need at least 2 control records at distinct, increasing times")
    start, end = int(ct[0]), int(ct[-1])

    # scans inside (start, end], empty ones included
    inside = (data.scan_ticks > start) & (data.scan_ticks <= end)
    scan_times = data.scan_ticks[inside]
    if len(np.unique(scan_times)) != len(scan_times):
        raise ValueError("two scans share a time")
    kept = [s for s, ok in zip(data.scans, inside, strict=True) if ok]
    scan_z = []
    for s in kept:
        z = np.empty((len(s), 2))
        z[:, 0] = s[:, 0]
        z[:, 1] = wrap(s[:, 1] - math.pi / 2.0)
        scan_z.append(z)
    scan_ids = [np.full(len(z), -1, dtype=np.int64) for z in scan_z]

    # control steps: every control time after the first, and every scan time
    bounds = np.union1d(ct[1:], scan_times)
    interval = np.searchsorted(ct, bounds, side="left") - 1  # ct[i] < bound <= ct[i + 1]
    prev = np.concatenate([[start], bounds[:-1]])
    step_t = (bounds - start) / TICKS_PER_S
    dt = (bounds - prev) / TICKS_PER_S
    u = np.ascontiguousarray(cu[interval])
    scan_step = np.searchsorted(bounds, scan_times) + 1

    # GPS: outliers out (over the whole file), then each kept fix validates its nearest step
    outlier, isolated = gps_outliers(data, outlier_rule)
    keep_g = ~outlier
    rule = start_rule(data, keep_g, (ct, cu), heading_distance)
    half = int(np.median(np.diff(ct))) // 2
    gt, gp = data.gps_ticks[keep_g], data.gps[keep_g]
    j = np.clip(np.searchsorted(bounds, gt), 1, len(bounds) - 1)
    nearer_before = np.abs(gt - bounds[j - 1]) <= np.abs(bounds[j] - gt)
    j = np.where(nearer_before, j - 1, j)
    near = np.abs(bounds[j] - gt) <= half
    valid = np.zeros(len(bounds), dtype=bool)
    fix_of_step = np.full(len(bounds), -1, dtype=np.int64)
    for f in np.flatnonzero(near):  # fixes are 0.2 s apart: at most one per step; the nearest wins
        s = int(j[f])
        if fix_of_step[s] < 0 or abs(int(bounds[s] - gt[f])) < abs(int(bounds[s] - gt[fix_of_step[s]])):
            fix_of_step[s] = f
    valid[fix_of_step >= 0] = True
    truth = np.zeros((len(bounds), 3))
    last = np.asarray(rule["start_fix"])
    for s in range(len(bounds)):
        if fix_of_step[s] >= 0:
            last = gp[fix_of_step[s]]
        truth[s, :2] = last

    stats = VictoriaParkStats(
        source=source,
        t0=start / TICKS_PER_S,
        duration_s=(end - start) / TICKS_PER_S,
        control_records=int(len(ct)),
        control_steps=int(len(bounds)),
        split_steps=int(len(bounds) - (len(ct) - 1)),
        scans_in_file=int(len(data.scans)),
        scans_outside=int(np.sum(~inside)),
        scans=int(len(scan_z)),
        empty_scans=int(sum(len(z) == 0 for z in scan_z)),
        detections=int(sum(len(s) for s in data.scans)),
        detections_outside=int(sum(len(s) for s, ok in zip(data.scans, inside, strict=True) if not ok)),
        detections_used=int(sum(len(z) for z in scan_z)),
        gps_fixes=int(len(data.gps_ticks)),
        gps_isolated=int(np.sum(isolated)),
        gps_outliers=int(np.sum(outlier)),
        gps_outlier_times=[float(t / TICKS_PER_S) for t in data.gps_ticks[outlier]],
        steps_with_truth=int(np.sum(valid)),
        steps_without_truth=int(np.sum(~valid)),
        truth_heading=False,
        outlier_half_window=int(outlier_rule.half_window),
        outlier_sigmas=float(outlier_rule.sigmas),
        outlier_floor_m=float(outlier_rule.floor),
        outlier_gap_s=float(outlier_rule.gap),
        moving_speed=MOVING_SPEED,
        motion_start_t=rule["motion_start_t"],
        start_fix_t=rule["start_fix_t"],
        start_fix=rule["start_fix"],
        heading_fix_t=rule["heading_fix_t"],
        heading_distance_m=float(heading_distance),
        heading_fixes=rule["heading_fixes"],
        start_heading_deg=rule["start_heading_deg"],
        start_pose=[float(v) for v in rule["start_pose"]],
    )
    world = {
        "name": WORLD_NAME,
        "landmarks": np.zeros((0, 2)),
        "ids": np.zeros(0, dtype=np.int64),
        "waypoints": np.zeros((0, 2)),
        "start_pose": np.asarray(rule["start_pose"], dtype=np.float64),
        "motion_model": "ackermann",
        "wheelbase": WHEELBASE,
        "encoder_offset": ENCODER_OFFSET,
        "sensor_offset": np.array(SENSOR_OFFSET),
        "truth_point": np.array(SENSOR_OFFSET),
        "truth_heading": False,
    }
    return VictoriaParkRun(world, step_t, dt, u, truth, valid, scan_step, scan_ids, scan_z, stats)


def import_config(run: VictoriaParkRun, scenario: str = SCENARIO, gate_probability: float | None = None) -> RunConfig:
    """The recording's configuration: FastSLAM 1.0 with unknown association (ml) on the ``scenario``
    preset, misses counted within EVIDENCE_RANGE only; should a reprocess pick PSO or an adapted R,
    the corrected weighting and the innovation statistic, and an adapted R kept at or above a
    trunk's radius in range: a point model of a trunk resolves its centre no better, and R at the
    numerical floor (1 mm) turned the estimate's frame (docs/results/victoria_park.md)."""
    return RunConfig(
        run_id="victoria-park",
        seed=1,
        world=run.world["name"],
        scenario=dataclasses.replace(load_scenario(scenario), loops=1),
        filter=make_filter_config(
            "fastslam1",
            association="ml",
            gate_probability=gate_probability,
            evidence_range_m=EVIDENCE_RANGE,
            association_hold_drift=False,  # whole run, FastSLAM 1.0, seed 1: 2.2 m as it is, 12.8 m held
            weighting="corrected",  # for --variant pso and nf-pso: the paper's rule diverges here
            r_statistic="innovation",  # for anfis and nf-pso: the paired one learns the detector's repeatability
            r_floor_sigma=(TRUNK_RADIUS, R_FLOOR_BEARING),  # an adapted R stays above what a trunk's centre resolves
        ),
    )


def import_victoria_park(
    path: str | Path,
    out: str | Path,
    *,
    duration: float | None = None,
    outlier_rule: OutlierRule = OutlierRule(),
    heading_distance: float = DEFAULT_HEADING_DISTANCE,
    scenario: str = SCENARIO,
    gate_probability: float | None = None,
) -> VictoriaParkStats:
    """Convert the Victoria Park file ``path`` into the recording ``out``; returns the stats.

    The recording's metadata holds the configuration (``import_config``) and, under ``import``, the
    :class:`VictoriaParkStats` (with ``truth_heading`` False, which ``export --to tum`` reads).
    """
    from swarmslam.common.tools.replay import write_offline_recording

    run = build_run(
        load_mat(path),
        source=str(Path(path)),
        duration=duration,
        outlier_rule=outlier_rule,
        heading_distance=heading_distance,
    )
    if run.stats.scans == 0:
        raise ValueError(f"{path}: no scan within the imported time span")
    cfg = import_config(run, scenario, gate_probability)
    meta = {
        "created_by": "swarmslam import victoria-park",
        "import": {"format": "victoria-park", **run.stats.to_dict()},
    }
    write_offline_recording(out, cfg, stamped(run), metadata=meta)
    return run.stats
