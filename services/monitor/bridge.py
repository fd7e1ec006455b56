"""The one module that imports rerun: turns the run's messages into a Rerun recording.

``RerunBridge.handle(topic, msg)`` takes decoded messages of any topic (docs/architecture.md, "Processes and topics") and logs
them on two timelines taken from the messages themselves, never from the wall clock: ``scan``
(sequence: the scan index) and ``sim_time`` (duration: the simulator's time). The wall-clock
``log_time`` timeline that Rerun adds by default is switched off.

Everything the map shows is logged once per scan; per-control-step messages (truth, pose) are only
buffered and go out with the next scan, so the cost per message stays small at 40 Hz. Entity paths:

- ``map``: a static transform flipping y, so that the 2-D view has y up;
- ``map/landmarks/true`` and ``map/waypoints``: the world (static);
- ``map/path/true``, ``map/path/estimated``: the true and the estimated (weighted-mean) path, one
  segment per scan joined to the previous one; the blueprint shows every segment up to the cursor;
- ``map/path/smoother_online``: the smoother's online estimate, one segment per scan, and
  ``map/path/smoothed/<chunk>``, ``map/landmarks/smoothed/<chunk>``: its smoothed path and map,
  static, once it has published them (``swarmslam run --smoother``);
- ``map/vehicle/true``, ``map/vehicle/estimated``: vehicle arrows, one wheelbase long, per scan;
- ``map/particles``: the particle positions at each scan, coloured by weight;
- ``map/scan``: the scan as rays from the estimated pose;
- ``map/landmarks/estimated/<id>``: a landmark's estimated mean and its 2σ covariance ellipse (a
  line strip: Ellipses2D is axis-aligned only), logged whenever the landmark is seen;
- ``plots/...``: time series, one entity per series (``SERIES``, ``RESAMPLED``);
- ``events``: a text log of service states, rejected and lost messages, resampling, the run's end;
- ``run/summary``, ``run/config``: the evaluator's summary and the run's configuration.

Sinks (several at once): an ``.rrd`` file, a viewer spawned here (bound to loopback), a viewer or
server at a gRPC url. The default blueprint (map large on the left, plots on the right) is sent to
every sink.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from swarmslam.common.intervals import STEP_TOPICS, split_steps
from swarmslam.common.models import sensor_poses, turned_poses

log = logging.getLogger("swarmslam.monitor")

APP_ID = "swarmslam"
DEFAULT_VIEWER_PORT = 9876

MAP = "map"
TRUE_LANDMARKS = "map/landmarks/true"
EST_LANDMARKS = "map/landmarks/estimated"
WAYPOINTS = "map/waypoints"
TRUE_PATH = "map/path/true"
EST_PATH = "map/path/estimated"
SMOOTHER_PATH = "map/path/smoother_online"  # the smoother's online estimate, scan by scan
SMOOTHED_PATH = "map/path/smoothed"  # its smoothed path after the last scan, one entity per chunk
SMOOTHED_LANDMARKS = "map/landmarks/smoothed"  # its smoothed map, one entity per chunk
TRUE_VEHICLE = "map/vehicle/true"
EST_VEHICLE = "map/vehicle/estimated"
PARTICLES = "map/particles"
SCAN_RAYS = "map/scan"
EVENTS = "events"
SUMMARY = "run/summary"
CONFIG = "run/config"

# χ²₃ quantiles for a single run's pose NEES band (3 degrees of freedom, 95 % two-sided).
CHI2_3_LOW, CHI2_3_HIGH = 0.2158, 9.3484
ELLIPSE_SIGMA = 2.0  # covariance ellipses at 2σ, as Bailey's plots
ELLIPSE_POINTS = 33
WEIGHT_DECADES = 3.0  # particle colours span weights from 10⁻³ × the best to the best (log scale)
POSE_MEMORY = 4096  # recent pose estimates kept by step, for bounds and rays
SERIES_BATCH = 512  # with batch_series: values per series sent in one column
FLUSH_TIMEOUT_S = 30.0  # close() waits at most this long for the sinks

GREY = (150, 150, 150)
WHITE = (230, 230, 230)
ORANGE = (255, 140, 0)
GREEN = (40, 200, 120)
BLUE = (80, 160, 255)
LIGHT_ORANGE = (255, 200, 120)
CYAN = (0, 190, 255)
GREEN = (80, 200, 120)
RED = (230, 70, 70)
PURPLE = (180, 120, 255)

# Series entity -> (legend name, colour). Styling is logged once, as static data.
SERIES: dict[str, tuple[str, tuple[int, int, int]]] = {
    "plots/position_error/mean": ("weighted mean", ORANGE),
    "plots/position_error/best": ("best particle", LIGHT_ORANGE),
    "plots/position_error/bound_2sigma": ("2σ (pose covariance)", GREY),
    "plots/heading_error/mean": ("|weighted mean|", ORANGE),
    "plots/heading_error/bound_2sigma": ("2σ (pose covariance)", GREY),
    "plots/neff/neff": ("Neff", CYAN),
    "plots/neff/particles": ("M", GREY),
    "plots/pso/iterations": ("iterations", PURPLE),
    "plots/pso_fitness/before": ("best fitness before", RED),
    "plots/pso_fitness/after": ("best fitness after", GREEN),
    "plots/pso_fitness/threshold": ("stop threshold", GREY),
    "plots/r_range/estimate": ("σr filter", ORANGE),
    "plots/r_range/truth": ("σr true", WHITE),
    "plots/r_bearing/estimate": ("σθ filter", ORANGE),
    "plots/r_bearing/truth": ("σθ true", WHITE),
    "plots/nees/log10": ("log10 NEES", CYAN),
    "plots/nees/chi2_high": ("χ²₃ 97.5 %", GREY),
    "plots/nees/chi2_low": ("χ²₃ 2.5 %", GREY),
    "plots/map_rmse/rmse": ("map RMSE", GREEN),
}
RESAMPLED = "plots/neff/resampled"

EST_LANDMARKS_ML = "map/estimated_near_best"
ASSOCIATION_STATS = ("reobserved", "new", "rejected", "removed", "landmarks")  # a map's stats, unknown association

# PSO statistics in the particles message's ``stats`` -> series entity.
PSO_STATS = {
    "pso_iterations": "plots/pso/iterations",
    "fitness_before": "plots/pso_fitness/before",
    "fitness_after": "plots/pso_fitness/after",
    "fitness_threshold": "plots/pso_fitness/threshold",
}

_VIRIDIS = np.array(
    [
        (68, 1, 84),
        (71, 44, 122),
        (59, 81, 139),
        (44, 113, 142),
        (33, 144, 141),
        (39, 173, 129),
        (92, 200, 99),
        (170, 220, 50),
        (253, 231, 37),
    ],
    dtype=np.float64,
)


def weight_colours(logw: np.ndarray) -> np.ndarray:
    """RGB (M, 3) uint8 from normalised log-weights: viridis over the top ``WEIGHT_DECADES`` decades."""
    if len(logw) == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    rel = (logw - np.max(logw)) / (WEIGHT_DECADES * math.log(10.0))
    v = np.clip(1.0 + rel, 0.0, 1.0)
    grid = np.linspace(0.0, 1.0, len(_VIRIDIS))
    rgb = np.stack([np.interp(v, grid, _VIRIDIS[:, c]) for c in range(3)], axis=1)
    return np.round(rgb).astype(np.uint8)


def covariance_ellipses(
    mean: np.ndarray, cov: np.ndarray, sigma: float = ELLIPSE_SIGMA, n: int = ELLIPSE_POINTS
) -> np.ndarray:
    """Closed outlines (K, n, 2) of the ``sigma`` ellipses of K 2-D Gaussians (mean (K, 2), cov (K, 2, 2))."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    axes = vecs * np.sqrt(np.clip(vals, 0.0, None))[:, None, :]  # columns: principal semi-axes at 1σ
    t = np.linspace(0.0, 2.0 * math.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)])  # (2, n)
    return mean[:, None, :] + sigma * np.swapaxes(axes @ circle, -1, -2)


def sensor_yaw_of(config: dict[str, Any]) -> float:
    """The sensor's mounting yaw (deg, left) of a run: ``config`` is a recording's metadata or
    ``{"config": RunConfig dict}``; 0 where it names none."""
    cfg = config.get("config") if isinstance(config.get("config"), dict) else {}
    scenario = cfg.get("scenario") if isinstance(cfg.get("scenario"), dict) else {}
    try:
        return float(scenario.get("sensor_yaw_deg", 0.0))
    except (TypeError, ValueError):
        return 0.0


def mounted_sensor(pose: np.ndarray, offset: np.ndarray | None, yaw_deg: float) -> np.ndarray:
    """The sensor's pose (3,) for the vehicle pose (3,): mounted at ``offset`` (ahead, left; None for
    at the pose) and turned ``yaw_deg`` left, where its rays start and the bearings count from."""
    return turned_poses(sensor_poses(np.asarray(pose, dtype=np.float64), offset), yaw_deg)


def scan_rays(pose: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Line segments (n, 2, 2) from the pose (x, y, θ) to each range-bearing measurement z (n, 2)."""
    ang = pose[2] + z[:, 1]
    ends = pose[:2] + z[:, :1] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    starts = np.broadcast_to(pose[:2], ends.shape)
    return np.stack([starts, ends], axis=1)


def has_display() -> bool:
    """False on Linux without an X11 or Wayland display (a spawned viewer could not open a window)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def spawn_viewer(port: int = DEFAULT_VIEWER_PORT, timeout: float = 15.0) -> str:
    """Start a detached native viewer listening on 127.0.0.1:``port``; return its gRPC url.

    A viewer already listening on the port is reused. ``rr.spawn`` would bind 0.0.0.0, so the
    viewer is started here with ``--bind 127.0.0.1``.
    """
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _port_open(port):
        return url
    exe = shutil.which("rerun")
    cmd = [exe] if exe else [sys.executable, "-m", "rerun"]
    proc = subprocess.Popen(
        [*cmd, "--bind", "127.0.0.1", "--port", str(port), "--expect-data-soon"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        env=dict(os.environ, RERUN_APP_ONLY="true"),
    )
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the Rerun viewer exited at once (code {proc.returncode}); is there a display?")
        if _port_open(port):
            return url
        time.sleep(0.1)
    raise RuntimeError(f"the Rerun viewer did not listen on port {port} within {timeout:.0f} s")


def default_blueprint() -> rrb.Blueprint:
    """The layout: the 2-D map large on the left with the event log below, plots on the right.

    The time panel follows the newest data: live, the view keeps up with the run; a saved file
    opens at its end, ready to be scrubbed back.
    """
    start, end = rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.cursor_relative()
    history = rrb.VisibleTimeRanges([rrb.VisibleTimeRange(tl, start=start, end=end) for tl in ("scan", "sim_time")])
    map_view = rrb.Spatial2DView(
        name="Map (true: grey/white, estimate: orange, particles by weight)",
        origin="/",
        contents=[f"+ /{MAP}/**"],
        overrides={TRUE_PATH: history, EST_PATH: history},
    )

    def plot(name: str, origin: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin=origin)

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                map_view,
                rrb.Tabs(
                    rrb.TextLogView(
                        name="Events",
                        origin=EVENTS,
                        columns=rrb.TextLogColumns(
                            text_log_columns=[
                                rrb.encodings.TextLogColumn("EntityPath", visible=False),
                                rrb.encodings.TextLogColumn("LogLevel"),
                                rrb.encodings.TextLogColumn("Body"),
                            ]
                        ),
                    ),
                    rrb.TextDocumentView(name="Summary", origin=SUMMARY),
                    rrb.TextDocumentView(name="Configuration", origin=CONFIG),
                ),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                plot("Position error [m]", "plots/position_error"),
                plot("Heading error [deg]", "plots/heading_error"),
                plot("Effective sample size", "plots/neff"),
                rrb.Horizontal(plot("R: range σ [m]", "plots/r_range"), plot("R: bearing σ [deg]", "plots/r_bearing")),
                rrb.Horizontal(plot("Pose NEES (log10)", "plots/nees"), plot("Map RMSE [m]", "plots/map_rmse")),
                rrb.Horizontal(plot("PSO iterations", "plots/pso"), plot("PSO best fitness", "plots/pso_fitness")),
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="scan", play_state="following", state="collapsed"),
    )


class _Trail:
    """Path points since the last flush; each flush returns one segment joined to the previous one."""

    def __init__(self) -> None:
        self.pending: list[np.ndarray] = []
        self.last: np.ndarray | None = None

    def add(self, xy: np.ndarray) -> None:
        self.pending.append(np.asarray(xy[:2], dtype=np.float64))

    def take(self) -> np.ndarray | None:
        if not self.pending:
            return None
        pts = ([self.last] if self.last is not None else []) + self.pending
        self.last = self.pending[-1]
        self.pending = []
        return np.array(pts)


_LEVELS = {"failed": "ERROR", "stopped": "WARN"}


class RerunBridge:
    """Logs the run's messages to Rerun; see the module docstring for what goes where.

    Parameters
    ----------
    save:
        write an ``.rrd`` file here.
    spawn:
        start a native viewer (see :func:`spawn_viewer`) and stream to it.
    connect:
        stream to a running viewer or server at this gRPC url (``rerun+http://HOST:PORT/proxy``).
    recording_id:
        Rerun recording id; a fresh one by default.
    recording_name:
        the name the viewer shows for the recording (e.g. the run id).
    particles_every:
        log the particle cloud every N-th scan only (1: every scan).
    batch_series:
        collect the time series and send them as columns (``send_columns``) every
        ``SERIES_BATCH`` values and on ``close``: the same data, logged several times faster; for
        offline conversion, where nobody watches the plots grow.
    """

    def __init__(
        self,
        save: str | Path | None = None,
        spawn: bool = False,
        connect: str | None = None,
        *,
        recording_id: str | None = None,
        recording_name: str | None = None,
        particles_every: int = 1,
        viewer_port: int = DEFAULT_VIEWER_PORT,
        batch_series: bool = False,
    ) -> None:
        if particles_every < 1:
            raise ValueError("particles_every must be at least 1")
        sinks: list[Any] = []
        if save is not None:
            Path(save).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(save)))
        urls = []
        if spawn:
            urls.append(spawn_viewer(viewer_port))
        if connect and connect not in urls:
            urls.append(connect)
        sinks.extend(rr.GrpcSink(u) for u in urls)
        if not sinks:
            raise ValueError("the Rerun monitor needs a sink: an .rrd file, a spawned viewer or a viewer url")
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id or str(uuid.uuid4()))
        self.rec.set_log_time_enabled(False)
        self.rec.set_sinks(*sinks, default_blueprint=default_blueprint())
        if recording_name:
            self.rec.send_recording_name(recording_name)
        self.particles_every = particles_every
        self._lock = threading.Lock()
        self.scan = 0
        self.t = 0.0
        self.wheelbase = 4.0
        self.r_true: np.ndarray | None = None
        self.sensor_offset: np.ndarray | None = None  # from the world message
        self.sensor_yaw_deg = 0.0  # from the run's configuration (log_config)
        self.true_trail = _Trail()
        self.est_trail = _Trail()
        self.smoother_trail = _Trail()
        self.smoothed_last: np.ndarray | None = None  # the previous chunk's last point, to join the next
        self.true_pose: np.ndarray | None = None
        self.poses: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.scans_waiting: dict[int, dict[str, Any]] = {}  # scans by step, waiting for their pose estimate
        self.scans_estimated = 0
        self.counters: dict[str, dict[str, Any]] = {}
        self.landmarks_styled: set[int] = set()
        self.now = (0, 0.0)  # the (scan, sim_time) rows are being logged at
        self.columns: dict[str, tuple[list[int], list[float], list[float]]] | None = {} if batch_series else None
        self.closed = False
        self._style()

    # -- plumbing -------------------------------------------------------------------------------
    def _style(self) -> None:
        """Static styling, logged once: colours and sizes that do not change from row to row."""
        for path, (name, colour) in SERIES.items():
            self.rec.log(path, rr.SeriesLines(names=[name], colors=[colour], widths=[1.5]), static=True)
        self.rec.log(
            RESAMPLED,
            rr.SeriesPoints(names=["resampled"], colors=[RED], markers=["circle"], marker_sizes=[2.0]),
            static=True,
        )
        self.rec.log(MAP, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        line = rr.Radius.ui_points(1.0)
        for path, colour, radius in (
            (TRUE_PATH, WHITE, line),
            (EST_PATH, ORANGE, line),
            (SMOOTHER_PATH, GREEN, line),
            (SCAN_RAYS, (0, 190, 255, 150), rr.Radius.ui_points(0.8)),
        ):
            self.rec.log(path, rr.LineStrips2D.from_fields(colors=[colour], radii=[radius]), static=True)
        for path, colour in ((TRUE_VEHICLE, WHITE), (EST_VEHICLE, ORANGE)):
            self.rec.log(path, rr.Arrows2D.from_fields(colors=[colour], radii=[rr.Radius.ui_points(2.0)]), static=True)
        self.rec.log(PARTICLES, rr.Points2D.from_fields(radii=[rr.Radius.ui_points(2.5)]), static=True)

    def _at(self, scan: int, t: float) -> None:
        self.now = (int(scan), float(t))
        self.rec.set_time("scan", sequence=self.now[0])
        self.rec.set_time("sim_time", duration=self.now[1])

    def _scalar(self, path: str, value: float) -> None:
        if self.columns is None:
            self.rec.log(path, rr.Scalars([float(value)]))
            return
        scans, times, values = self.columns.setdefault(path, ([], [], []))
        scans.append(self.now[0])
        times.append(self.now[1])
        values.append(float(value))
        if len(values) >= SERIES_BATCH:
            self._send_columns()

    def _send_columns(self) -> None:
        if not self.columns:
            return
        for path, (scans, times, values) in self.columns.items():
            self.rec.send_columns(
                path,
                indexes=[rr.TimeColumn("scan", sequence=scans), rr.TimeColumn("sim_time", duration=times)],
                columns=rr.Scalars.columns(scalars=values),
            )
        self.columns = {}

    def event(self, text: str, level: str = "INFO", scan: int | None = None) -> None:
        """Add a line to the event log at ``scan`` (default: the latest scan seen)."""
        with self._lock:
            self._event(text, level, scan)

    def _event(self, text: str, level: str, scan: int | None = None) -> None:
        self._at(self.scan if scan is None else scan, self.t)
        self.rec.log(EVENTS, rr.TextLog(text, level=level))

    def log_config(self, config: dict[str, Any]) -> None:
        """Show the run's configuration (a recording's metadata or a RunConfig dict), as static text."""
        text = "```json\n" + json.dumps(config, indent=1, sort_keys=True, default=str) + "\n```"
        with self._lock:
            self.sensor_yaw_deg = sensor_yaw_of(config)
            self.rec.log(CONFIG, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)

    def close(self) -> None:
        """Flush everything to the sinks and detach from them.

        A viewer that went away is not an error of the run: the failed flush is logged, not raised.
        """
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._send_columns()
            try:
                self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            except RuntimeError as exc:
                log.warning("monitor: could not deliver everything to the viewer: %s", exc)
            self.rec.disconnect()

    # -- messages -------------------------------------------------------------------------------
    def handle(self, topic: str, msg: dict[str, Any]) -> None:
        """Log one decoded message; topics it does not draw (control, map_prior) are ignored."""
        if topic.startswith("status/"):
            topic = "status"
        fn = self._handlers.get(topic)
        if fn is None:
            return
        with self._lock:
            for m in split_steps(topic, msg) if topic in STEP_TOPICS else (msg,):
                if "t" in m:
                    self.t = max(self.t, float(m["t"]))
                fn(self, m)

    def _world(self, msg: dict[str, Any]) -> None:
        self.wheelbase = float(msg["wheelbase"])
        self.sensor_offset = msg.get("sensor_offset")  # the sensor's mount, off the pose (a car's laser)
        self.r_true = msg.get("r_true")
        lm = msg["landmarks"]
        labels = [str(int(i)) for i in msg["ids"]]
        self.rec.log(
            TRUE_LANDMARKS,
            rr.Points2D(lm, colors=[GREY], radii=[rr.Radius.ui_points(3.5)], labels=labels, show_labels=False),
            static=True,
        )
        wp = msg["waypoints"]
        if len(wp):
            loop = np.vstack([wp, wp[:1]])
            self.rec.log(
                WAYPOINTS, rr.LineStrips2D([loop], colors=[(90, 90, 90)], radii=[rr.Radius.ui_points(0.5)]), static=True
            )
        self.true_trail.add(msg["start_pose"])
        self.est_trail.add(msg["start_pose"])
        self.smoother_trail.add(msg["start_pose"])
        self._event(f"world {msg['name']!r}: {len(lm)} landmarks, {len(wp)} waypoints", "INFO", 0)

    def _truth(self, msg: dict[str, Any]) -> None:
        self.true_trail.add(msg["pose"])
        self.true_pose = msg["pose"]

    def _flush_true(self, scan: int, t: float) -> None:
        seg = self.true_trail.take()
        if seg is None:
            return
        self._at(scan, t)
        self.rec.log(TRUE_PATH, rr.LineStrips2D([seg]))
        if self.true_pose is not None:
            self.rec.log(TRUE_VEHICLE, self._arrow(self.true_pose))

    def _arrow(self, pose: np.ndarray) -> rr.Arrows2D:
        vec = self.wheelbase * np.array([[math.cos(pose[2]), math.sin(pose[2])]])
        return rr.Arrows2D(origins=pose[None, :2], vectors=vec)

    def _scan(self, msg: dict[str, Any]) -> None:
        k = msg["scan"]
        self.scan = max(self.scan, k)
        self._flush_true(k, msg["t"])
        est = self.poses.get(msg["step"])
        if est is not None and self.scans_estimated > k:
            self._rays(msg, est[0])
        else:
            self.scans_waiting[msg["step"]] = msg
            while len(self.scans_waiting) > 64:
                self.scans_waiting.pop(next(iter(self.scans_waiting)))

    def _rays(self, scan: dict[str, Any], pose: np.ndarray) -> None:
        self._at(scan["scan"], scan["t"])
        rays = scan_rays(mounted_sensor(pose, self.sensor_offset, self.sensor_yaw_deg), scan["z"])
        self.rec.log(SCAN_RAYS, rr.LineStrips2D(rays))

    def _pose(self, msg: dict[str, Any]) -> None:
        step = msg["step"]
        self.poses[step] = (msg["mean"], msg["cov"])
        while len(self.poses) > POSE_MEMORY:
            self.poses.popitem(last=False)
        self.est_trail.add(msg["mean"])
        if msg["scans"] > self.scans_estimated:  # the first pose after a scan is that scan's estimate
            self.scans_estimated = msg["scans"]
            k = msg["scans"] - 1
            self.scan = max(self.scan, k)
            self._flush_est(k, msg["t"], msg["mean"])
            scan = self.scans_waiting.pop(step, None)
            if scan is not None:
                self._rays(scan, msg["mean"])
        elif msg["last"]:
            self._flush_est(self.scan, msg["t"], msg["mean"])

    def _flush_est(self, scan: int, t: float, pose: np.ndarray) -> None:
        seg = self.est_trail.take()
        if seg is None:
            return
        self._at(scan, t)
        self.rec.log(EST_PATH, rr.LineStrips2D([seg]))
        self.rec.log(EST_VEHICLE, self._arrow(pose))

    def _smoother_pose(self, msg: dict[str, Any]) -> None:
        """The smoother's online estimate: its path grows scan by scan, beside the filter's."""
        self.smoother_trail.add(msg["pose"])
        seg = self.smoother_trail.take()
        if seg is not None and len(seg) > 1:
            self._at(msg["scan"], msg["t"])
            self.rec.log(SMOOTHER_PATH, rr.LineStrips2D([seg]))

    def _smoother_path(self, msg: dict[str, Any]) -> None:
        """A chunk of the smoothed path, drawn once after the last scan (static: it is the whole run's)."""
        xy = np.asarray(msg["poses"], dtype=np.float64).reshape(-1, 3)[:, :2]
        if self.smoothed_last is not None:
            xy = np.vstack([self.smoothed_last[None, :], xy])
        if len(xy):
            self.smoothed_last = xy[-1]
        if len(xy) > 1:
            strip = rr.LineStrips2D([xy], colors=[BLUE], radii=[rr.Radius.ui_points(1.0)])
            self.rec.log(f"{SMOOTHED_PATH}/{msg['chunk']}", strip, static=True)

    def _smoother_map(self, msg: dict[str, Any]) -> None:
        """A chunk of the smoothed map (static, as the smoothed path)."""
        mean = np.asarray(msg["mean"], dtype=np.float64).reshape(-1, 2)
        points = rr.Points2D(mean, colors=[BLUE], radii=[rr.Radius.ui_points(3.0)])
        self.rec.log(f"{SMOOTHED_LANDMARKS}/{msg['chunk']}", points, static=True)

    def _particles(self, msg: dict[str, Any]) -> None:
        k = msg["scan"]
        self.scan = max(self.scan, k)
        self._at(k, msg["t"])
        poses, logw = msg["poses"], msg["logw"]
        if k % self.particles_every == 0:
            self.rec.log(PARTICLES, rr.Points2D(poses[:, :2], colors=weight_colours(logw)))
        self._scalar("plots/neff/neff", msg["neff"])
        self._scalar("plots/neff/particles", len(poses))
        stats = msg["stats"]
        for key, path in PSO_STATS.items():
            v = stats.get(key)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                self._scalar(path, v)
        if msg["resampled"]:
            self._scalar(RESAMPLED, msg["neff"])
            self._event(f"pose_filter: resampled at scan {k} (Neff {msg['neff']:.2f} of {len(poses)})", "INFO", k)

    def _map(self, msg: dict[str, Any]) -> None:
        k = msg["scan"]
        self.scan = max(self.scan, k)
        self._at(k, msg["t"])
        mean, cov = msg["mean"], msg["cov"]
        if msg.get("labels") is not None:  # unknown association: the best particle's landmarks near it
            self._map_associated(msg)
            ids = np.zeros(0, dtype=np.int64)
        else:
            ids = msg["ids"]
        if len(ids):
            outlines = covariance_ellipses(mean, cov)
            for i, lid in enumerate(ids):
                path = f"{EST_LANDMARKS}/{int(lid)}"
                if int(lid) not in self.landmarks_styled:
                    self.landmarks_styled.add(int(lid))
                    self.rec.log(
                        path,
                        rr.Points2D.from_fields(colors=[ORANGE], radii=[rr.Radius.ui_points(3.0)]),
                        rr.LineStrips2D.from_fields(colors=[ORANGE], radii=[rr.Radius.ui_points(0.7)]),
                        static=True,
                    )
                self.rec.log(path, rr.Points2D(mean[i : i + 1]), rr.LineStrips2D(outlines[i : i + 1]))
        r = msg["r"]
        self._scalar("plots/r_range/estimate", math.sqrt(max(r[0, 0], 0.0)))
        self._scalar("plots/r_bearing/estimate", math.degrees(math.sqrt(max(r[1, 1], 0.0))))
        if self.r_true is not None:
            self._scalar("plots/r_range/truth", math.sqrt(self.r_true[0, 0]))
            self._scalar("plots/r_bearing/truth", math.degrees(math.sqrt(self.r_true[1, 1])))

    def _map_associated(self, msg: dict[str, Any]) -> None:
        """Unknown association: the best particle's landmarks near it, as one batch (its labels change
        with the lineage, so one entity per label would grow without bound), and the scan's
        association counts."""
        mean, cov = msg["mean"], msg["cov"]
        self.rec.log(
            EST_LANDMARKS_ML,
            rr.Points2D(mean, colors=[ORANGE], radii=[rr.Radius.ui_points(3.0)]),
            rr.LineStrips2D(covariance_ellipses(mean, cov) if len(mean) else [], colors=[ORANGE]),
        )
        for key in ASSOCIATION_STATS:
            v = msg["stats"].get(key)
            if isinstance(v, int) and not isinstance(v, bool):
                self._scalar(f"plots/association/{key}", v)

    def _metrics(self, msg: dict[str, Any]) -> None:
        k = msg["scan"]
        self.scan = max(self.scan, k)
        self._at(k, msg["t"])
        for path, name in (
            ("plots/position_error/mean", "pos_err"),
            ("plots/position_error/best", "best_pos_err"),
            ("plots/heading_error/mean", "head_err_deg"),
        ):
            if msg.get(name) is not None:  # None: no truth at this scan
                self._scalar(path, msg[name])
        est = self.poses.get(msg["step"])
        if est is not None:
            cov = est[1]
            self._scalar("plots/position_error/bound_2sigma", 2.0 * math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)))
            self._scalar("plots/heading_error/bound_2sigma", math.degrees(2.0 * math.sqrt(max(cov[2, 2], 0.0))))
        nees = msg.get("nees")
        if nees is not None and nees > 0:
            self._scalar("plots/nees/log10", math.log10(nees))
            self._scalar("plots/nees/chi2_high", math.log10(CHI2_3_HIGH))
            self._scalar("plots/nees/chi2_low", math.log10(CHI2_3_LOW))
        if msg.get("map_rmse") is not None:
            self._scalar("plots/map_rmse/rmse", msg["map_rmse"])

    def _end(self, msg: dict[str, Any]) -> None:
        self._flush_true(self.scan, msg["t"])
        self._event(
            f"sim: end of the run after {msg['step']} steps and {msg['scans']} scans ({msg['t']:.1f} s)", "INFO"
        )

    def _summary(self, msg: dict[str, Any]) -> None:
        s = msg["summary"]
        rows = "\n".join(f"| {k} | {v} |" for k, v in sorted(s.items()))
        self._at(self.scan, self.t)
        table = f"| figure | value |\n|---|---|\n{rows}\n"
        self.rec.log(SUMMARY, rr.TextDocument(table, media_type=rr.MediaType.MARKDOWN))
        figures = ", ".join(
            f"{k} {s[k]:.3f}"
            for k in ("rmse_position_m", "rmse_heading_deg", "map_rmse_m")
            if isinstance(s.get(k), float)
        )
        self._event(f"evaluator: summary: {figures}", "INFO")

    def _status(self, msg: dict[str, Any]) -> None:
        svc, state, detail = msg["service"], msg["state"], msg["detail"]
        scan = msg["scan"] if msg["scan"] >= 0 else self.scan
        counters = msg["counters"]
        before = self.counters.get(svc, {})
        for kind, level in (("rejected", "WARN"), ("lost", "ERROR")):
            now, prev = counters.get(kind), before.get(kind)
            if not isinstance(now, dict):
                continue
            prev = prev if isinstance(prev, dict) else {}
            for topic in sorted(now):
                n, p = now[topic], prev.get(topic, 0)
                if isinstance(n, int) and isinstance(p, int) and n > p:
                    self._event(f"{svc}: {n - p} message(s) {kind} on {topic} ({n} in all)", level, scan)
        self.counters[svc] = counters
        if state != "progress":
            text = f"{svc}: {state}" + (f" ({detail})" if detail else "")
            self._event(text, _LEVELS.get(state, "INFO"), scan)

    _handlers = {
        "world": _world,
        "truth": _truth,
        "pose": _pose,
        "scan": _scan,
        "particles": _particles,
        "map": _map,
        "metrics": _metrics,
        "end": _end,
        "summary": _summary,
        "status": _status,
        "smoother_pose": _smoother_pose,
        "smoother_path": _smoother_path,
        "smoother_map": _smoother_map,
    }


DRAWN_TOPICS = frozenset(RerunBridge._handlers)
