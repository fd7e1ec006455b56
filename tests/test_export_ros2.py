"""``export --to ros2``: the bag reads back with rosbags and with mcap-ros2-support and holds the recording's numbers."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from swarmslam.common.cli.main import main
from swarmslam.common.intervals import STEP_TOPICS, split_steps
from swarmslam.common.tools.export.ros2 import TOPICS, export_ros2
from swarmslam.common.tools.export.stream import stream_recording

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "recordings" / "reference" / "run.mcap"


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("ros2") / "bag"
    res = export_ros2(REFERENCE, out)
    ts = get_typestore(Stores.ROS2_JAZZY)
    msgs: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with Reader(out) as reader:
        kinds = {c.topic: c.msgtype for c in reader.connections}
        for c, t, raw in reader.messages():
            msgs[c.topic].append((t, ts.deserialize_cdr(raw, c.msgtype)))
    src: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for topic, _, m in stream_recording(REFERENCE):
        src[topic].extend(split_steps(topic, m) if topic in STEP_TOPICS else [m])  # per step
    return {"out": out, "res": res, "kinds": kinds, "msgs": msgs, "src": src}


def test_bag_is_rosbag2_with_mcap_storage_and_standard_types(bag: dict[str, Any]) -> None:
    meta = yaml.safe_load((bag["out"] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["version"] == 8
    assert bag["kinds"] == TOPICS
    assert bag["kinds"]["/pose/estimated"] == "nav_msgs/msg/Odometry"
    assert bag["kinds"]["/tf"] == "tf2_msgs/msg/TFMessage"
    assert bag["res"].skipped == 0


def test_independent_reader_decodes_every_message(bag: dict[str, Any]) -> None:
    """mcap-ros2-support decodes with the message definitions stored in the file, not rosbags' types."""
    counts: dict[str, int] = defaultdict(int)
    with open(bag["out"] / "bag.mcap", "rb") as f:
        for _, channel, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            counts[channel.topic] += 1
            if channel.topic == "/pose/estimated":
                last = decoded
    assert counts == {t: len(v) for t, v in bag["msgs"].items()}
    assert last.pose.pose.position.x == bag["src"]["pose"][-1]["mean"][0]


def test_messages_hold_the_recordings_numbers(bag: dict[str, Any]) -> None:
    msgs, src = bag["msgs"], bag["src"]
    odom = msgs["/pose/estimated"]
    assert len(odom) == len(src["pose"])
    xy = np.array([[o.pose.pose.position.x, o.pose.pose.position.y] for _, o in odom])
    assert np.array_equal(xy, np.array([p["mean"][:2] for p in src["pose"]]))
    cov = odom[-1][1].pose.covariance.reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])]
    assert np.array_equal(cov, src["pose"][-1]["cov"])
    assert [t for t, _ in odom] == [round(p["t"] * 1e9) for p in src["pose"]]
    assert odom[0][1].header.frame_id == "map" and odom[0][1].child_frame_id == "base_link"
    true = msgs["/pose/true"]
    assert np.array_equal(
        [[o.pose.pose.position.x, o.pose.pose.position.y] for _, o in true], [m["pose"][:2] for m in src["truth"]]
    )
    particles = msgs["/particles"]
    assert len(particles) == len(src["particles"])
    assert np.array_equal(
        [[p.position.x, p.position.y] for p in particles[-1][1].poses], src["particles"][-1]["poses"][:, :2]
    )
    tf = msgs["/tf"]
    assert len(tf) == len(src["pose"]) + len(src["truth"])
    markers = msgs["/map/landmarks"][-1][1].markers
    spheres = [m for m in markers if m.ns == "landmarks"]
    assert [m.id for m in spheres] == [int(i) for i in src["map"][-1]["ids"]]
    assert np.array_equal([[m.pose.position.x, m.pose.position.y] for m in spheres], src["map"][-1]["mean"])
    assert all(m.type == m.LINE_STRIP for m in markers if m.ns == "ellipses")
    world = msgs["/world/landmarks"]
    assert len(world) == 1
    assert np.array_equal([[p.x, p.y] for p in world[0][1].markers[0].points], src["world"][0]["landmarks"])
    rays = msgs["/scan/rays"]
    assert len(rays) == len(src["scan"]) and rays[0][1].type == rays[0][1].LINE_LIST


def test_paths_once_at_the_end_one_pose_per_scan(bag: dict[str, Any]) -> None:
    msgs, src = bag["msgs"], bag["src"]
    for kind in ("estimated", "true"):
        paths = msgs[f"/path/{kind}"]
        assert len(paths) == 1, "one Path at the end, not one per scan"
        assert len(paths[0][1].poses) in (len(src["scan"]), len(src["scan"]) + 1)
    est = np.array([[p.pose.position.x, p.pose.position.y] for p in msgs["/path/estimated"][0][1].poses])
    assert np.array_equal(est[-1], src["pose"][-1]["mean"][:2])


def test_cli_ros2_and_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "b"
    assert main(["export", str(REFERENCE), "--to", "ros2", str(out), "--quiet"]) == 0
    assert f"ros2 bag info {out}" in capsys.readouterr().out
    assert main(["export", str(REFERENCE), "--to", "ros2", str(out), "--quiet"]) == 1
    assert main(["export", str(REFERENCE), "--to", "ros2", str(out), "--quiet", "--force"]) == 0
    (out / "notes.txt").write_text("mine")
    assert main(["export", str(REFERENCE), "--to", "ros2", str(out), "--quiet", "--force"]) == 1
    assert "holds files no export wrote" in capsys.readouterr().err and (out / "notes.txt").exists()
