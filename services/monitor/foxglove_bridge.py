"""The one module that imports foxglove: a run as Foxglove's well-known schemas, to a file or live.

``FoxgloveBridge(context)`` logs the items of :class:`SceneFollower` on channels of a
``foxglove.Context``: an MCAP writer opened on that context makes the export
(``swarmslam export --to foxglove``), a WebSocket server on it the live view
(``swarmslam monitor --foxglove``, :class:`FoxgloveLive`). Every message's log time is its own
sim time in ns, the time it shows (a live recording's simulator runs ahead of the filters), never
the wall clock. Channels, all
in the frame ``map`` (docs/usage.md, "Foxglove, ROS 2 and evo"):

- ``/world/landmarks`` (SceneUpdate): the true landmarks and the waypoints, once;
- ``/map/landmarks`` (SceneUpdate): one entity per estimated landmark, its mean and 2σ ellipse,
  updated whenever a map message holds it; ``map_final`` replaces them all;
- ``/scan/rays`` (SceneUpdate): the current scan's rays from the estimated pose;
- ``/path/estimated``, ``/path/true`` (SceneUpdate): the paths, one entity per scan's increment;
- ``/particles`` (PosesInFrame); ``/pose/estimated``, ``/pose/true`` (PoseInFrame);
- ``/tf`` (FrameTransform): ``map`` to ``base_link`` (estimate) and to ``base_link_true``;
- ``/metrics/errors``, ``/metrics/filter``, ``/metrics/noise`` (JSON with a JSON Schema, for the Plot
  panel), ``/summary`` (JSON), ``/events`` (Log).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import (
    FrameTransformChannel,
    LogChannel,
    PoseInFrameChannel,
    PosesInFrameChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    Color,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)
from foxglove.websocket import ServerListener

from swarmslam.services.monitor.scene import (
    SERIES,
    Item,
    LandmarksItem,
    ParticlesItem,
    PathItem,
    PoseItem,
    RaysItem,
    SceneFollower,
    SeriesItem,
    SummaryItem,
    TextItem,
    WorldItem,
)

log = logging.getLogger("swarmslam.monitor")

FRAME = "map"
DEFAULT_PORT = 8765  # Foxglove's default for a WebSocket data source
LINE_PX = 2.0  # line thickness in screen pixels (scale-invariant)
LANDMARK_SIZE = 0.25  # sphere diameters as a fraction of the wheelbase (Bailey's 4 m: 1 m spheres)

GREY = Color(r=0.6, g=0.6, b=0.6, a=1.0)
DARK_GREY = Color(r=0.35, g=0.35, b=0.35, a=1.0)
WHITE = Color(r=0.9, g=0.9, b=0.9, a=1.0)
ORANGE = Color(r=1.0, g=0.55, b=0.0, a=1.0)
CYAN = Color(r=0.0, g=0.75, b=1.0, a=0.6)

_LEVELS = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}

TOPICS = {
    "world": "/world/landmarks",
    "landmarks": "/map/landmarks",
    "rays": "/scan/rays",
    "path_estimated": "/path/estimated",
    "path_true": "/path/true",
    "particles": "/particles",
    "pose_estimated": "/pose/estimated",
    "pose_true": "/pose/true",
    "tf": "/tf",
    "summary": "/summary",
    "events": "/events",
    **{f"series_{name}": f"/metrics/{name}" for name in SERIES},
}
CHILD_FRAME = {"estimated": "base_link", "true": "base_link_true"}


def series_schema(name: str) -> dict[str, Any]:
    """The JSON Schema of the plot channel ``name``: its scan, sim time and figures (null where undefined)."""
    props: dict[str, Any] = {"scan": {"type": "integer"}, "t": {"type": "number", "description": "sim time, s"}}
    props.update({k: {"type": [kind, "null"]} for k, kind in SERIES[name].items()})
    return {
        "title": f"swarmslam.{name}",
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


SUMMARY_SCHEMA = {"title": "swarmslam.summary", "type": "object", "description": "the evaluator's run summary"}


def stamp(t: float) -> Timestamp:
    """A Foxglove timestamp from sim time in seconds."""
    ns = max(int(round(t * 1e9)), 0)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def yaw_quaternion(theta: float) -> Quaternion:
    """The rotation by ``theta`` about z."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * theta), w=math.cos(0.5 * theta))


def pose2d(p: np.ndarray) -> Pose:
    """A planar pose (x, y, θ) as a Foxglove Pose at z = 0."""
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=0.0), orientation=yaw_quaternion(float(p[2])))


def _points(xy: np.ndarray) -> list[Point3]:
    return [Point3(x=float(x), y=float(y), z=0.0) for x, y in xy.reshape(-1, 2).tolist()]


def _line(xy: np.ndarray, color: Color, kind: LinePrimitiveLineType = LinePrimitiveLineType.LineStrip) -> LinePrimitive:
    return LinePrimitive(type=kind, thickness=LINE_PX, scale_invariant=True, points=_points(xy), color=color)


def _sphere(x: float, y: float, size: float, color: Color) -> SpherePrimitive:
    return SpherePrimitive(
        pose=Pose(position=Vector3(x=x, y=y, z=0.0), orientation=Quaternion(w=1.0)),
        size=Vector3(x=size, y=size, z=size),
        color=color,
    )


class FoxgloveBridge:
    """Logs a run's decoded messages to the channels of one ``foxglove.Context`` (module docstring).

    Thread-safe: ``handle`` and ``event`` may be called from any thread. ``logged`` counts the
    Foxglove messages written.
    """

    def __init__(self, context: foxglove.Context) -> None:
        self.context = context
        self.follower = SceneFollower()
        self.log_ns = 0
        self.logged = 0
        self.size = LANDMARK_SIZE * 4.0
        self._lock = threading.Lock()
        c = context
        self.scene = {
            key: SceneUpdateChannel(TOPICS[key], context=c)
            for key in ("world", "landmarks", "rays", "path_estimated", "path_true")
        }
        self.particles = PosesInFrameChannel(TOPICS["particles"], context=c)
        self.pose = {kind: PoseInFrameChannel(TOPICS[f"pose_{kind}"], context=c) for kind in ("estimated", "true")}
        self.tf = FrameTransformChannel(TOPICS["tf"], context=c)
        self.series = {
            name: foxglove.Channel(TOPICS[f"series_{name}"], schema=series_schema(name), context=c) for name in SERIES
        }
        self.summary = foxglove.Channel(TOPICS["summary"], schema=SUMMARY_SCHEMA, context=c)
        self.events = LogChannel(TOPICS["events"], context=c)

    def handle(self, topic: str, msg: dict[str, Any]) -> None:
        """Log one decoded message of any topic (those the view does not draw are ignored)."""
        with self._lock:
            for item in self.follower.feed(topic, msg):
                self._log(item)

    def event(self, text: str, level: str = "INFO") -> None:
        """A line in the ``/events`` log (level INFO, WARN or ERROR, as the Rerun bridge takes them)."""
        lv = {"WARN": "warning", "ERROR": "error"}.get(level.upper(), "info")
        with self._lock:
            self._text(TextItem(self.follower.t, lv, text))

    def log_config(self, config: dict[str, Any]) -> None:
        """Nothing to draw (a recording's configuration goes in the exported file's metadata); the
        scene takes the sensor's mounting yaw from it."""
        with self._lock:
            self.follower.configure(config)

    def close(self) -> None:
        """Nothing to flush here: the sink (an MCAP writer or a server) is closed by its owner."""

    # -- items ----------------------------------------------------------------------------------
    def _ns(self, t: float) -> int:
        """An item's log time: its own sim time (a recording's file order may run ahead of it)."""
        ns = max(int(round(t * 1e9)), 0)
        self.log_ns = max(self.log_ns, ns)
        return ns

    def _log(self, item: Item) -> None:
        fn = self._items[type(item)]
        fn(self, item)

    def _update(
        self, key: str, t: float, entities: list[SceneEntity], deletions: list[SceneEntityDeletion] = ()
    ) -> None:
        self.scene[key].log(SceneUpdate(deletions=list(deletions), entities=entities), log_time=self._ns(t))
        self.logged += 1

    def _world(self, w: WorldItem) -> None:
        self.size = LANDMARK_SIZE * w.wheelbase
        ts = stamp(w.t)
        spheres = [_sphere(float(x), float(y), self.size, GREY) for x, y in w.landmarks.tolist()]
        entities = [SceneEntity(timestamp=ts, frame_id=FRAME, id="landmarks/true", spheres=spheres)]
        if len(w.waypoints):
            loop = _line(w.waypoints, DARK_GREY, LinePrimitiveLineType.LineLoop)
            entities.append(SceneEntity(timestamp=ts, frame_id=FRAME, id="waypoints", lines=[loop]))
        self._update("world", w.t, entities)
        self._text(
            TextItem(w.t, "info", f"world {w.name!r}: {len(w.landmarks)} landmarks, {len(w.waypoints)} waypoints")
        )

    def _pose(self, p: PoseItem) -> None:
        ts, ns = stamp(p.t), self._ns(p.t)
        self.pose[p.kind].log(PoseInFrame(timestamp=ts, frame_id=FRAME, pose=pose2d(p.pose)), log_time=ns)
        tf = FrameTransform(
            timestamp=ts,
            parent_frame_id=FRAME,
            child_frame_id=CHILD_FRAME[p.kind],
            translation=Vector3(x=float(p.pose[0]), y=float(p.pose[1]), z=0.0),
            rotation=yaw_quaternion(float(p.pose[2])),
        )
        self.tf.log(tf, log_time=ns)
        self.logged += 2

    def _path(self, p: PathItem) -> None:
        color = ORANGE if p.kind == "estimated" else WHITE
        entity = SceneEntity(
            timestamp=stamp(p.t), frame_id=FRAME, id=f"{p.kind}/{p.index}", lines=[_line(p.poses[:, :2], color)]
        )
        self._update(f"path_{p.kind}", p.t, [entity])

    def _rays(self, r: RaysItem) -> None:
        line = _line(r.rays.reshape(-1, 2), CYAN, LinePrimitiveLineType.LineList)
        self._update("rays", r.t, [SceneEntity(timestamp=stamp(r.t), frame_id=FRAME, id="scan", lines=[line])])

    def _particles(self, p: ParticlesItem) -> None:
        msg = PosesInFrame(timestamp=stamp(p.t), frame_id=FRAME, poses=[pose2d(q) for q in p.poses])
        self.particles.log(msg, log_time=self._ns(p.t))
        self.logged += 1

    def _landmarks(self, m: LandmarksItem) -> None:
        ts = stamp(m.t)
        entities = [
            SceneEntity(
                timestamp=ts,
                frame_id=FRAME,
                id=f"landmark/{key}",
                spheres=[_sphere(float(mu[0]), float(mu[1]), 0.8 * self.size, ORANGE)],
                lines=[_line(outline, ORANGE)],
            )
            for key, mu, outline in zip(m.keys, m.mean, m.outlines, strict=True)
        ]
        deletions = [SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)] if m.first_chunk else []
        self._update("landmarks", m.t, entities, deletions)

    def _series(self, s: SeriesItem) -> None:
        self.series[s.name].log({"scan": s.scan, "t": s.t, **s.values}, log_time=self._ns(s.t))
        self.logged += 1

    def _text(self, e: TextItem) -> None:
        self.events.log(
            Log(timestamp=stamp(e.t), level=_LEVELS[e.level], message=e.text, name="swarmslam"), log_time=self._ns(e.t)
        )
        self.logged += 1

    def _summary(self, s: SummaryItem) -> None:
        self.summary.log(_plain(s.summary), log_time=self._ns(s.t))
        self.logged += 1

    _items = {
        WorldItem: _world,
        PoseItem: _pose,
        PathItem: _path,
        RaysItem: _rays,
        ParticlesItem: _particles,
        LandmarksItem: _landmarks,
        SeriesItem: _series,
        TextItem: _text,
        SummaryItem: _summary,
    }


def _plain(x: Any) -> Any:
    """A summary as JSON values: numpy scalars and arrays become numbers and lists, NaN becomes null."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


class FoxgloveLive(FoxgloveBridge):
    """A live Foxglove WebSocket server on loopback fed by the monitor; best-effort like the Rerun view.

    Binds ``127.0.0.1:port`` only (port 0: any free one, see ``port``). A client that connects late
    misses what was logged before it subscribed, except the world and the map estimate, which are
    sent again when a client subscribes to them. The server drops the oldest messages for a slow
    client (the SDK's backlog) rather than wait, so it never slows the monitor down.
    """

    def __init__(self, port: int = DEFAULT_PORT, name: str = "swarmslam") -> None:
        context = foxglove.Context()
        super().__init__(context)
        self._world_item: WorldItem | None = None
        self._map: dict[str, tuple[float, int, np.ndarray, np.ndarray, np.ndarray]] = {}
        self._resend: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.server = foxglove.start_server(
            name=name, host="127.0.0.1", port=port, context=context, server_listener=_Listener(self)
        )

    @property
    def port(self) -> int:
        return self.server.port

    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def handle(self, topic: str, msg: dict[str, Any]) -> None:
        with self._lock:
            self._resend_pending()
            for item in self.follower.feed(topic, msg):
                if isinstance(item, WorldItem):
                    self._world_item = item
                elif isinstance(item, LandmarksItem):
                    if item.first_chunk:
                        self._map.clear()
                    for i, key in enumerate(item.keys):
                        self._map[key] = (item.t, item.scan, item.mean[i], item.cov[i], item.outlines[i])
                self._log(item)

    def subscribed(self, topic: str) -> None:
        """A client subscribed to ``topic``: the world or the map is sent again with the next message."""
        if topic in (TOPICS["world"], TOPICS["landmarks"]):
            self._resend.put(topic)  # no lock: the server's thread must never wait for the monitor's

    def _resend_pending(self) -> None:
        pending = set()
        while not self._resend.empty():
            pending.add(self._resend.get())
        if TOPICS["world"] in pending and self._world_item is not None:
            self._world(self._world_item)
        if TOPICS["landmarks"] in pending and self._map:
            keys = list(self._map)
            vals = list(self._map.values())
            item = LandmarksItem(
                t=self.follower.t,
                scan=self.follower.scan,
                keys=keys,
                mean=np.array([v[2] for v in vals]),
                cov=np.array([v[3] for v in vals]),
                outlines=np.array([v[4] for v in vals]),
            )
            self._landmarks(item)

    def close(self) -> None:
        """Stop the server (idempotent)."""
        self.server.stop()


class _Listener(ServerListener):
    """The server's callbacks: only subscriptions matter (to send the world and map again)."""

    def __init__(self, live: FoxgloveLive) -> None:
        self.live = live

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.live.subscribed(channel.topic)


class TeeBridge:
    """Several bridges behind the monitor node's one: each message goes to all of them.

    A bridge that fails on a message does not keep it from the others; the first failure is raised
    afterwards, so that the monitor counts and logs it.
    """

    def __init__(self, *bridges: Any) -> None:
        self.bridges = [b for b in bridges if b is not None]

    def _each(self, name: str, *args: Any) -> None:
        first: Exception | None = None
        for b in self.bridges:
            try:
                getattr(b, name)(*args)
            except Exception as exc:  # one sink's bug must not starve the others
                first = first or exc
        if first is not None:
            raise first

    def handle(self, topic: str, msg: dict[str, Any]) -> None:
        self._each("handle", topic, msg)

    def event(self, text: str, level: str = "INFO") -> None:
        self._each("event", text, level)

    def log_config(self, config: dict[str, Any]) -> None:
        self._each("log_config", config)

    def close(self) -> None:
        self._each("close")
