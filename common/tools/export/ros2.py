"""``export --to ros2``: a recording as a rosbag2 folder with MCAP storage, written with ``rosbags``.

No ROS installation is needed: the messages come from rosbags' standard typestore for ROS 2
Jazzy (bag format version 8), serialised as CDR. Topics, all in the frame ``map``, the same
scene as the Foxglove export (``services.monitor.scene``):

- ``/pose/estimated`` (nav_msgs/Odometry, child frame ``base_link``): the weighted mean and its
  covariance (x, y and yaw in the 6x6 matrix, z, roll and pitch 0) at every control step;
- ``/pose/true`` (nav_msgs/Odometry, child ``base_link_true``, zero covariance) where the truth is valid;
- ``/path/estimated``, ``/path/true`` (nav_msgs/Path): once, at the end, one pose per scan (a full
  path per scan would make the bag quadratic in the run's length);
- ``/particles`` (geometry_msgs/PoseArray) per scan;
- ``/map/landmarks`` (visualization_msgs/MarkerArray) per map message: a sphere (namespace
  ``landmarks``, id = landmark id; ``landmarks_labels`` under unknown data association) and its 2σ
  ellipse (``ellipses``) per landmark; ``map_final``'s first chunk starts with a DELETEALL;
- ``/world/landmarks`` (MarkerArray, once): the true landmarks and the waypoints;
- ``/scan/rays`` (visualization_msgs/Marker, LINE_LIST) per scan;
- ``/tf`` (tf2_msgs/TFMessage): ``map`` to ``base_link`` and to ``base_link_true``.

Header stamps and bag times are each message's own sim time. Streams, except the two paths (one pose per scan).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from swarmslam.common.tools.export.feed import ExportResult, feed, prepare_output
from swarmslam.services.monitor.scene import (
    LandmarksItem,
    ParticlesItem,
    PathItem,
    PoseItem,
    RaysItem,
    SceneFollower,
    WorldItem,
)

STORE = Stores.ROS2_JAZZY
BAG_VERSION = 8  # rosbag2 metadata version of Jazzy
FRAME = "map"
CHILD_FRAME = {"estimated": "base_link", "true": "base_link_true"}
LANDMARK_SIZE = 0.25  # sphere diameters as a fraction of the wheelbase (as the Foxglove export)
LINE_WIDTH = 0.05  # of the wheelbase
INT32_MAX = 2**31 - 1

TOPICS = {
    "/pose/estimated": "nav_msgs/msg/Odometry",
    "/pose/true": "nav_msgs/msg/Odometry",
    "/path/estimated": "nav_msgs/msg/Path",
    "/path/true": "nav_msgs/msg/Path",
    "/particles": "geometry_msgs/msg/PoseArray",
    "/map/landmarks": "visualization_msgs/msg/MarkerArray",
    "/world/landmarks": "visualization_msgs/msg/MarkerArray",
    "/scan/rays": "visualization_msgs/msg/Marker",
    "/tf": "tf2_msgs/msg/TFMessage",
}
ORANGE = (1.0, 0.55, 0.0, 1.0)
GREY = (0.6, 0.6, 0.6, 1.0)
DARK_GREY = (0.35, 0.35, 0.35, 1.0)
CYAN = (0.0, 0.75, 1.0, 0.6)


class Ros2Writer:
    """Writes the scene's items as ROS 2 messages to an open rosbags ``Writer`` (module docstring)."""

    def __init__(self, writer: Writer) -> None:
        self.ts = get_typestore(STORE)
        self.T = self.ts.types
        self.w = writer
        self.conn = {topic: writer.add_connection(topic, kind, typestore=self.ts) for topic, kind in TOPICS.items()}
        self.follower = SceneFollower()
        self.paths: dict[str, list[tuple[float, np.ndarray]]] = {"estimated": [], "true": []}
        self.wheelbase = 4.0
        self.log_ns = 0
        self.written = 0

    # -- message helpers ------------------------------------------------------------------------
    def _write(self, topic: str, msg: Any, t: float) -> None:
        ns = max(int(round(t * 1e9)), 0)  # the message's own time, as its header stamp
        self.log_ns = max(self.log_ns, ns)
        self.w.write(self.conn[topic], ns, self.ts.serialize_cdr(msg, TOPICS[topic]))
        self.written += 1

    def _header(self, t: float) -> Any:
        ns = max(int(round(t * 1e9)), 0)
        stamp = self.T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=FRAME)

    def _point(self, x: float, y: float) -> Any:
        return self.T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)

    def _quat(self, theta: float) -> Any:
        return self.T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(0.5 * theta), w=math.cos(0.5 * theta))

    def _pose(self, p: np.ndarray) -> Any:
        return self.T["geometry_msgs/msg/Pose"](position=self._point(p[0], p[1]), orientation=self._quat(float(p[2])))

    def _marker(self, t: float, ns: str, mid: int, kind: int, **fields: Any) -> Any:
        T = self.T
        rgba = fields.pop("color", GREY)
        values: dict[str, Any] = {
            "header": self._header(t),
            "ns": ns,
            "id": mid,
            "type": kind,
            "action": 0,
            "pose": self._pose(np.zeros(3)),
            "scale": T["geometry_msgs/msg/Vector3"](x=1.0, y=1.0, z=1.0),
            "color": T["std_msgs/msg/ColorRGBA"](r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
            "lifetime": T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
            "frame_locked": False,
            "points": [],
            "colors": [],
            "texture_resource": "",
            "texture": T["sensor_msgs/msg/CompressedImage"](
                header=self._header(t), format="", data=np.zeros(0, dtype=np.uint8)
            ),
            "uv_coordinates": [],
            "text": "",
            "mesh_resource": "",
            "mesh_file": T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8)),
            "mesh_use_embedded_materials": False,
        }
        values.update(fields)
        return T["visualization_msgs/msg/Marker"](**values)

    def _scale(self, d: float) -> Any:
        return self.T["geometry_msgs/msg/Vector3"](x=d, y=d, z=d)

    # -- items ----------------------------------------------------------------------------------
    def handle(self, topic: str, msg: dict[str, Any]) -> None:
        for item in self.follower.feed(topic, msg):
            fn = self._items.get(type(item))
            if fn is not None:
                fn(self, item)

    def _world(self, w: WorldItem) -> None:
        M = self.T["visualization_msgs/msg/Marker"]
        self.wheelbase = w.wheelbase
        d = LANDMARK_SIZE * w.wheelbase
        pts = [self._point(x, y) for x, y in w.landmarks.tolist()]
        markers = [self._marker(w.t, "true_landmarks", 0, M.SPHERE_LIST, points=pts, scale=self._scale(d))]
        if len(w.waypoints):
            loop = [self._point(x, y) for x, y in np.vstack([w.waypoints, w.waypoints[:1]]).tolist()]
            width = LINE_WIDTH * w.wheelbase
            markers.append(
                self._marker(w.t, "waypoints", 0, M.LINE_STRIP, points=loop, scale=self._scale(width), color=DARK_GREY)
            )
        self._write("/world/landmarks", self.T["visualization_msgs/msg/MarkerArray"](markers=markers), w.t)

    def _pose_item(self, p: PoseItem) -> None:
        T = self.T
        cov = np.zeros(36)
        if p.cov is not None:
            idx = (0, 1, 5)  # x, y, yaw in ROS's (x, y, z, roll, pitch, yaw)
            for i in range(3):
                for j in range(3):
                    cov[6 * idx[i] + idx[j]] = float(p.cov[i, j])
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        odom = T["nav_msgs/msg/Odometry"](
            header=self._header(p.t),
            child_frame_id=CHILD_FRAME[p.kind],
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(p.pose), covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
            ),
        )
        self._write(f"/pose/{p.kind}", odom, p.t)
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=self._header(p.t),
            child_frame_id=CHILD_FRAME[p.kind],
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(p.pose[0]), y=float(p.pose[1]), z=0.0),
                rotation=self._quat(float(p.pose[2])),
            ),
        )
        self._write("/tf", T["tf2_msgs/msg/TFMessage"](transforms=[tf]), p.t)

    def _path(self, p: PathItem) -> None:
        self.paths[p.kind].append((p.t, p.poses[-1].copy()))

    def _particles(self, p: ParticlesItem) -> None:
        msg = self.T["geometry_msgs/msg/PoseArray"](header=self._header(p.t), poses=[self._pose(q) for q in p.poses])
        self._write("/particles", msg, p.t)

    def _rays(self, r: RaysItem) -> None:
        M = self.T["visualization_msgs/msg/Marker"]
        pts = [self._point(x, y) for x, y in r.rays.reshape(-1, 2).tolist()]
        scale = self._scale(LINE_WIDTH * self.wheelbase)
        self._write("/scan/rays", self._marker(r.t, "scan", 0, M.LINE_LIST, points=pts, scale=scale, color=CYAN), r.t)

    def _landmarks(self, m: LandmarksItem) -> None:
        M = self.T["visualization_msgs/msg/Marker"]
        markers = []
        if m.first_chunk:
            markers.append(self._marker(m.t, "", 0, M.SPHERE, action=M.DELETEALL))
        d, width = 0.8 * LANDMARK_SIZE * self.wheelbase, LINE_WIDTH * self.wheelbase
        for key, mu, outline in zip(m.keys, m.mean, m.outlines, strict=True):
            labelled = key.startswith("L")
            mid = int(key[1:] if labelled else key)
            if not 0 <= mid <= INT32_MAX:
                raise ValueError(f"landmark {key} does not fit a marker id (int32)")
            ns = "landmarks_labels" if labelled else "landmarks"
            pose = self._pose(np.array([mu[0], mu[1], 0.0]))
            markers.append(self._marker(m.t, ns, mid, M.SPHERE, pose=pose, scale=self._scale(d), color=ORANGE))
            ring = [self._point(x, y) for x, y in outline.tolist()]
            markers.append(
                self._marker(m.t, "ellipses", mid, M.LINE_STRIP, points=ring, scale=self._scale(width), color=ORANGE)
            )
        self._write("/map/landmarks", self.T["visualization_msgs/msg/MarkerArray"](markers=markers), m.t)

    def finish(self) -> None:
        """Write the two paths, one pose per scan, at the run's last time."""
        T = self.T
        t_end = self.log_ns * 1e-9
        for kind, points in self.paths.items():
            poses = [T["geometry_msgs/msg/PoseStamped"](header=self._header(t), pose=self._pose(p)) for t, p in points]
            self._write(f"/path/{kind}", T["nav_msgs/msg/Path"](header=self._header(t_end), poses=poses), t_end)

    _items = {
        WorldItem: _world,
        PoseItem: _pose_item,
        PathItem: _path,
        ParticlesItem: _particles,
        RaysItem: _rays,
        LandmarksItem: _landmarks,
    }


def export_ros2(
    source: str | Path, out_dir: str | Path, *, force: bool = False, progress: bool = False
) -> ExportResult:
    """Write the rosbag2 folder ``out_dir`` (``metadata.yaml`` and ``<name>.mcap``) from ``source``."""
    source, out = Path(source), Path(out_dir)
    prepare_output(source, out, force, own_files=("metadata.yaml", f"{out.name}.mcap"))
    writer = Writer(out, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        ros = Ros2Writer(writer)
        topics = ("world", "truth", "scan", "pose", "particles", "map", "map_final", "end")
        res = feed(source, out, ros.handle, topics, progress)
        ros.finish()
    res.files = [out / "metadata.yaml", out / f"{out.name}.mcap"]
    res.figures["ros2_messages"] = float(ros.written)
    return res
