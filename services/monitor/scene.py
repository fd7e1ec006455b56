"""What a 3-D view of a run shows, whatever the viewer: the run's messages turned into drawing items.

``SceneFollower.feed(topic, msg)`` takes decoded messages of any topic in publication order (live,
or a recording's file order) and returns the items to draw, so that the Foxglove bridge (live and
export) and the ROS 2 export show the same scene (docs/usage.md, "Foxglove, ROS 2 and evo"):

- :class:`WorldItem`: the true landmarks and the waypoints, once;
- :class:`PoseItem`: the estimate (the weighted mean, with its covariance) at every control step,
  and the truth at every step where it is valid;
- :class:`PathItem`: the path since the previous scan, joined to it (paths go out as increments,
  so a view's data stay linear in the run's length);
- :class:`RaysItem`: a scan's rays from the sensor, at the estimated pose of its step (and the
  world's ``sensor_offset`` and the configuration's yaw, where the sensor is mounted off the pose);
- :class:`ParticlesItem`, :class:`LandmarksItem` (the map estimate: every landmark a ``map``
  message holds, keyed by id, or by label under unknown data association, and ``map_final``'s
  whole map), :class:`SeriesItem` (the plotted figures), :class:`TextItem` (events) and
  :class:`SummaryItem`.

Memory is bounded: recent estimates are kept by step (``POSE_MEMORY``), scans wait for their
estimate in a bounded buffer, and path increments are emptied at every scan. Topics it does not
draw are ignored, so a recording with topics of a later version still exports.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarmslam.common.intervals import STEP_TOPICS, split_steps
from swarmslam.services.monitor.bridge import covariance_ellipses, mounted_sensor, scan_rays, sensor_yaw_of

POSE_MEMORY = 4096  # recent pose estimates kept by step, for the scans' rays and the 2σ bounds
SCANS_WAITING = 64  # scans kept while their pose estimate has not arrived
PSO_STATS = ("pso_iterations", "fitness_before", "fitness_after", "fitness_threshold")


@dataclass
class WorldItem:
    t: float
    name: str
    landmarks: np.ndarray  # (N, 2)
    keys: list[str]  # landmark ids as text
    waypoints: np.ndarray  # (W, 2)
    start_pose: np.ndarray  # (3,)
    wheelbase: float


@dataclass
class PoseItem:
    t: float
    step: int
    kind: str  # "estimated" or "true"
    pose: np.ndarray  # (3,)
    cov: np.ndarray | None  # (3, 3) for the estimate


@dataclass
class PathItem:
    t: float
    scan: int
    kind: str  # "estimated" or "true"
    poses: np.ndarray  # (k, 3), the first one the previous increment's last
    index: int = 0  # the increment's number along its path, from 0


@dataclass
class RaysItem:
    t: float
    scan: int
    pose: np.ndarray  # (3,) the sensor's pose at the scan's step, from the estimate
    rays: np.ndarray  # (n, 2, 2) segments from the sensor to each measurement


@dataclass
class ParticlesItem:
    t: float
    scan: int
    poses: np.ndarray  # (M, 3)
    logw: np.ndarray  # (M,)


@dataclass
class LandmarksItem:
    t: float
    scan: int
    keys: list[str]  # "7" for id 7, "L7" for label 7 (unknown data association)
    mean: np.ndarray  # (K, 2)
    cov: np.ndarray  # (K, 2, 2)
    outlines: np.ndarray  # (K, n, 2) the 2σ ellipses
    final: bool = False  # from map_final: the best particle's whole map after the last scan
    first_chunk: bool = False  # map_final's first chunk: the view replaces its landmarks


@dataclass
class SeriesItem:
    t: float
    scan: int
    name: str  # "errors", "filter" or "noise": one plot channel each (SERIES)
    values: dict[str, float | int | bool | None] = field(default_factory=dict)


@dataclass
class TextItem:
    t: float
    level: str  # "info", "warning" or "error"
    text: str


@dataclass
class SummaryItem:
    t: float
    summary: dict[str, Any]


Item = WorldItem | PoseItem | PathItem | RaysItem | ParticlesItem | LandmarksItem | SeriesItem | TextItem | SummaryItem

# The plotted channels and their fields (units in the names); None where a value is undefined.
SERIES: dict[str, dict[str, str]] = {
    "errors": {
        "pos_err_m": "number",
        "head_err_deg": "number",
        "best_pos_err_m": "number",
        "pos_bound_2sigma_m": "number",
        "head_bound_2sigma_deg": "number",
        "nees": "number",
        "map_rmse_m": "number",
        "landmarks": "integer",
    },
    "filter": {
        "neff": "number",
        "particles": "integer",
        "resampled": "boolean",
        "pso_iterations": "number",
        "fitness_before": "number",
        "fitness_after": "number",
        "fitness_threshold": "number",
    },
    "noise": {
        "sigma_range_m": "number",
        "sigma_bearing_deg": "number",
        "true_sigma_range_m": "number",
        "true_sigma_bearing_deg": "number",
    },
}


def landmark_keys(msg: dict[str, Any]) -> list[str]:
    """A map message's landmark keys: its ``ids`` as text, else its ``labels`` prefixed with L."""
    ids = msg.get("ids")
    if ids is not None:
        return [str(int(i)) for i in ids]
    labels = msg.get("labels")
    if labels is None:
        raise ValueError("a map message with neither ids nor labels")
    return [f"L{int(i)}" for i in labels]


def _number(v: Any) -> float | None:
    """A finite float, or None for anything else (absent, None, NaN, not a number)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


class _Trail:
    """Points since the last increment; each increment starts with the previous one's last point."""

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.last: np.ndarray | None = None
        self.taken = 0

    def add(self, pose: np.ndarray) -> None:
        self.points.append(np.asarray(pose, dtype=np.float64)[:3])

    def take(self, t: float, scan: int, kind: str) -> PathItem | None:
        """The increment since the last one, or None when there is nothing new."""
        pts = ([self.last] if self.last is not None else []) + self.points
        if len(pts) < 2:
            return None
        self.last, self.points = pts[-1], []
        self.taken += 1
        return PathItem(t, scan, kind, np.array(pts), self.taken - 1)


class SceneFollower:
    """Turns decoded messages into drawing items (module docstring); one per run."""

    def __init__(self) -> None:
        self.scan = 0
        self.t = 0.0
        self.r_true: np.ndarray | None = None
        self.sensor_offset: np.ndarray | None = None
        self.sensor_yaw_deg = 0.0  # the mount's yaw, from the run's configuration (``configure``)
        self.true_trail = _Trail()
        self.est_trail = _Trail()
        self.poses: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.scans_waiting: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self.scans_estimated = 0

    def configure(self, config: dict[str, Any]) -> None:
        """Take what the view needs from the run's configuration (a recording's metadata or
        ``{"config": ...}``): the sensor's mounting yaw."""
        self.sensor_yaw_deg = sensor_yaw_of(config)

    def feed(self, topic: str, msg: dict[str, Any]) -> list[Item]:
        """The items one message adds; [] for a topic the view does not draw."""
        if topic.startswith("status/"):
            topic = "status"
        fn = self._handlers.get(topic)
        if fn is None:
            return []
        if topic in STEP_TOPICS:  # one scan interval: its steps one by one
            return [item for m in split_steps(topic, msg) for item in self._one(fn, m)]
        return self._one(fn, msg)

    def _one(self, fn: Any, msg: dict[str, Any]) -> list[Item]:
        t = _number(msg.get("t"))
        if t is not None:
            self.t = max(self.t, t)
        return fn(self, msg)

    def _world(self, msg: dict[str, Any]) -> list[Item]:
        self.r_true = msg.get("r_true")
        self.sensor_offset = msg.get("sensor_offset")  # the sensor's mount, off the pose (a car's laser)
        self.true_trail.add(msg["start_pose"])
        self.est_trail.add(msg["start_pose"])
        return [
            WorldItem(
                t=0.0,
                name=str(msg["name"]),
                landmarks=np.asarray(msg["landmarks"], dtype=np.float64).reshape(-1, 2),
                keys=[str(int(i)) for i in msg["ids"]],
                waypoints=np.asarray(msg["waypoints"], dtype=np.float64).reshape(-1, 2),
                start_pose=np.asarray(msg["start_pose"], dtype=np.float64),
                wheelbase=float(msg["wheelbase"]),
            )
        ]

    def _truth(self, msg: dict[str, Any]) -> list[Item]:
        if msg.get("valid") is False:  # a gap in a real dataset's reference: a placeholder, not drawn
            return []
        self.true_trail.add(msg["pose"])
        return [PoseItem(float(msg["t"]), int(msg["step"]), "true", msg["pose"], None)]

    def _scan(self, msg: dict[str, Any]) -> list[Item]:
        k = int(msg["scan"])
        self.scan = max(self.scan, k)
        out: list[Item] = []
        seg = self.true_trail.take(float(msg["t"]), k, "true")
        if seg is not None:
            out.append(seg)
        est = self.poses.get(msg["step"])
        if est is not None and self.scans_estimated > k:  # live: the estimate overtook its scan
            out.append(self._rays(msg, est[0]))
        else:
            self.scans_waiting[msg["step"]] = msg
            while len(self.scans_waiting) > SCANS_WAITING:
                self.scans_waiting.popitem(last=False)
        return out

    def _rays(self, scan: dict[str, Any], pose: np.ndarray) -> RaysItem:
        z = np.asarray(scan["z"], dtype=np.float64).reshape(-1, 2)
        sensor = mounted_sensor(pose, self.sensor_offset, self.sensor_yaw_deg)
        return RaysItem(float(scan["t"]), int(scan["scan"]), sensor, scan_rays(sensor, z))

    def _pose(self, msg: dict[str, Any]) -> list[Item]:
        step = int(msg["step"])
        self.poses[step] = (msg["mean"], msg["cov"])
        while len(self.poses) > POSE_MEMORY:
            self.poses.popitem(last=False)
        self.est_trail.add(msg["mean"])
        out: list[Item] = [PoseItem(float(msg["t"]), step, "estimated", msg["mean"], msg["cov"])]
        flush = False
        if msg["scans"] > self.scans_estimated:  # the first pose after a scan is that scan's estimate
            self.scans_estimated = int(msg["scans"])
            self.scan = max(self.scan, self.scans_estimated - 1)
            flush = True
            scan = self.scans_waiting.pop(step, None)
            if scan is not None:
                out.append(self._rays(scan, msg["mean"]))
        if flush or msg.get("last"):
            seg = self.est_trail.take(float(msg["t"]), max(self.scans_estimated - 1, 0), "estimated")
            if seg is not None:
                out.append(seg)
        return out

    def _particles(self, msg: dict[str, Any]) -> list[Item]:
        k = int(msg["scan"])
        self.scan = max(self.scan, k)
        poses = np.asarray(msg["poses"], dtype=np.float64).reshape(-1, 3)
        stats = msg.get("stats") or {}
        values: dict[str, float | int | bool | None] = {
            "neff": _number(msg.get("neff")),
            "particles": len(poses),
            "resampled": bool(msg.get("resampled")),
        }
        values.update({key: _number(stats.get(key)) for key in PSO_STATS})
        t = float(msg["t"])
        return [ParticlesItem(t, k, poses, np.asarray(msg["logw"])), SeriesItem(t, k, "filter", values)]

    def _map(self, msg: dict[str, Any]) -> list[Item]:
        k = int(msg["scan"])
        self.scan = max(self.scan, k)
        t = float(msg["t"])
        out: list[Item] = [self._landmarks(t, k, msg)]
        r = msg.get("r")
        if r is not None:
            values: dict[str, float | int | bool | None] = {
                "sigma_range_m": math.sqrt(max(float(r[0, 0]), 0.0)),
                "sigma_bearing_deg": math.degrees(math.sqrt(max(float(r[1, 1]), 0.0))),
                "true_sigma_range_m": None,
                "true_sigma_bearing_deg": None,
            }
            if self.r_true is not None:
                values["true_sigma_range_m"] = math.sqrt(float(self.r_true[0, 0]))
                values["true_sigma_bearing_deg"] = math.degrees(math.sqrt(float(self.r_true[1, 1])))
            out.append(SeriesItem(t, k, "noise", values))
        return out

    def _landmarks(self, t: float, k: int, msg: dict[str, Any], final: bool = False) -> LandmarksItem:
        keys = landmark_keys(msg)
        mean = np.asarray(msg["mean"], dtype=np.float64).reshape(-1, 2)
        cov = np.asarray(msg["cov"], dtype=np.float64).reshape(-1, 2, 2)
        if not len(keys) == len(mean) == len(cov):
            raise ValueError(f"a map message with {len(keys)} keys, {len(mean)} means and {len(cov)} covariances")
        outlines = covariance_ellipses(mean, cov) if len(mean) else np.zeros((0, 0, 2))
        first = final and int(msg.get("chunk", 0)) == 0
        return LandmarksItem(t, k, keys, mean, cov, outlines, final=final, first_chunk=first)

    def _map_final(self, msg: dict[str, Any]) -> list[Item]:
        return [self._landmarks(self.t, int(msg["scan"]), msg, final=True)]

    def _metrics(self, msg: dict[str, Any]) -> list[Item]:
        k = int(msg["scan"])
        self.scan = max(self.scan, k)
        values: dict[str, float | int | bool | None] = {
            "pos_err_m": _number(msg.get("pos_err")),
            "head_err_deg": _number(msg.get("head_err_deg")),
            "best_pos_err_m": _number(msg.get("best_pos_err")),
            "pos_bound_2sigma_m": None,
            "head_bound_2sigma_deg": None,
            "nees": _number(msg.get("nees")),
            "map_rmse_m": _number(msg.get("map_rmse")),
            "landmarks": msg.get("landmarks") if isinstance(msg.get("landmarks"), int) else None,
        }
        est = self.poses.get(msg["step"])
        if est is not None:
            cov = est[1]
            values["pos_bound_2sigma_m"] = 2.0 * math.sqrt(max(float(cov[0, 0] + cov[1, 1]), 0.0))
            values["head_bound_2sigma_deg"] = math.degrees(2.0 * math.sqrt(max(float(cov[2, 2]), 0.0)))
        return [SeriesItem(float(msg["t"]), k, "errors", values)]

    def _end(self, msg: dict[str, Any]) -> list[Item]:
        t = float(msg["t"])
        out: list[Item] = []
        seg = self.true_trail.take(t, self.scan, "true")
        if seg is not None:
            out.append(seg)
        out.append(TextItem(t, "info", f"sim: end of the run after {msg['step']} steps and {msg['scans']} scans"))
        return out

    def _summary(self, msg: dict[str, Any]) -> list[Item]:
        return [SummaryItem(self.t, dict(msg["summary"]))]

    def _status(self, msg: dict[str, Any]) -> list[Item]:
        state = str(msg.get("state", ""))
        if state == "progress":
            return []
        level = {"failed": "error", "resumed": "warning"}.get(state, "info")
        detail = msg.get("detail") or ""
        return [TextItem(self.t, level, f"{msg.get('service')}: {state}" + (f" ({detail})" if detail else ""))]

    _handlers = {
        "world": _world,
        "truth": _truth,
        "scan": _scan,
        "pose": _pose,
        "particles": _particles,
        "map": _map,
        "map_final": _map_final,
        "metrics": _metrics,
        "end": _end,
        "summary": _summary,
        "status": _status,
    }


DRAWN_TOPICS = frozenset(SceneFollower._handlers) - {"status"}
