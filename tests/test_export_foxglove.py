"""``export --to foxglove``: every channel decodes with an independent reader and shows the recording's numbers."""

from __future__ import annotations

import importlib
import json
import shutil
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from swarmslam.common import codec
from swarmslam.common.cli.main import build_parser, main
from swarmslam.common.intervals import STEP_TOPICS, split_steps
from swarmslam.common.recording import RecordingWriter, SalvageWarning, read_recording
from swarmslam.common.tools.export.foxglove import export_foxglove
from swarmslam.common.tools.export.stream import stream_recording
from swarmslam.services.monitor import foxglove_bridge as fb

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "recordings" / "reference" / "run.mcap"

Decoded = dict[str, list[tuple[int, Any]]]


def read_foxglove(path: Path) -> tuple[Decoded, dict[str, str], dict[str, dict[str, str]]]:
    """Messages per topic as (log time, decoded), each topic's schema name, and the metadata records.

    Protobuf channels decode with the classes of foxglove-schemas-protobuf (by schema name); JSON
    channels are validated against the JSON Schema stored in the file.
    """
    out: Decoded = defaultdict(list)
    names: dict[str, str] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            names[channel.topic] = schema.name
            if channel.message_encoding == "protobuf":
                assert schema.encoding == "protobuf" and schema.name.startswith("foxglove.")
                short = schema.name.removeprefix("foxglove.")
                cls = getattr(importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2"), short)
                decoded = cls()
                decoded.ParseFromString(message.data)
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                decoded = json.loads(message.data)
                jsonschema.validate(decoded, json.loads(schema.data))
            out[channel.topic].append((message.log_time, decoded))
    return out, names, meta


def decoded_recording(path: Path) -> dict[str, list[dict[str, Any]]]:
    msgs: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for topic, _, m in stream_recording(path):
        msgs[topic].extend(split_steps(topic, m) if topic in STEP_TOPICS else [m])  # per step
    return msgs


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("foxglove") / "run.mcap"
    res = export_foxglove(REFERENCE, out)
    fox, names, meta = read_foxglove(out)
    return {"res": res, "fox": fox, "names": names, "meta": meta, "src": decoded_recording(REFERENCE), "out": out}


def test_channels_use_foxglove_schemas_and_decode(exported: dict[str, Any]) -> None:
    names = exported["names"]
    assert names["/world/landmarks"] == names["/map/landmarks"] == names["/scan/rays"] == "foxglove.SceneUpdate"
    assert names["/path/estimated"] == names["/path/true"] == "foxglove.SceneUpdate"
    assert names["/particles"] == "foxglove.PosesInFrame"
    assert names["/pose/estimated"] == names["/pose/true"] == "foxglove.PoseInFrame"
    assert names["/tf"] == "foxglove.FrameTransform"
    assert {names[f"/metrics/{n}"] for n in ("errors", "filter", "noise")} == {
        "swarmslam.errors",
        "swarmslam.filter",
        "swarmslam.noise",
    }
    res = exported["res"]
    assert res.skipped == 0 and res.unvalidated == 0 and res.complete
    assert json.loads(exported["meta"]["swarmslam"]["exported_from"]) == str(REFERENCE)
    assert "config" in exported["meta"]["swarmslam"]


def test_poses_particles_and_metrics_equal_the_recording(exported: dict[str, Any]) -> None:
    fox, src = exported["fox"], exported["src"]
    est = np.array([[p.pose.position.x, p.pose.position.y] for _, p in fox["/pose/estimated"]])
    assert np.array_equal(est, np.array([m["mean"][:2] for m in src["pose"]]))
    theta = [2 * np.arctan2(p.pose.orientation.z, p.pose.orientation.w) for _, p in fox["/pose/estimated"]]
    assert np.allclose(np.unwrap(theta), np.unwrap([m["mean"][2] for m in src["pose"]]), atol=1e-12)
    times = [p.timestamp.seconds * 10**9 + p.timestamp.nanos for _, p in fox["/pose/estimated"]]
    assert times == [round(m["t"] * 1e9) for m in src["pose"]] == [t for t, _ in fox["/pose/estimated"]]
    assert len(fox["/pose/true"]) == len(src["truth"]) and len(fox["/tf"]) == len(src["pose"]) + len(src["truth"])
    assert {tf.child_frame_id for _, tf in fox["/tf"]} == {"base_link", "base_link_true"}
    particles = fox["/particles"]
    assert len(particles) == len(src["particles"])
    last = np.array([[q.position.x, q.position.y] for q in particles[-1][1].poses])
    assert np.array_equal(last, src["particles"][-1]["poses"][:, :2])
    errors = [d for _, d in fox["/metrics/errors"]]
    assert [d["pos_err_m"] for d in errors] == [m["pos_err"] for m in src["metrics"]]
    assert [d["neff"] for _, d in fox["/metrics/filter"]] == [m["neff"] for m in src["particles"]]
    assert fox["/summary"][0][1]["rmse_position_m"] == src["summary"][0]["summary"]["rmse_position_m"]
    log_times = [t for msgs in fox.values() for t, _ in msgs]
    assert max(log_times) == round(max(m["t"] for m in src["pose"]) * 1e9)


def test_scene_landmarks_rays_and_paths(exported: dict[str, Any]) -> None:
    fox, src = exported["fox"], exported["src"]
    world = fox["/world/landmarks"][0][1]
    true = world.entities[0]
    assert true.id == "landmarks/true" and true.frame_id == fox_frame()
    assert np.array_equal([[s.pose.position.x, s.pose.position.y] for s in true.spheres], src["world"][0]["landmarks"])
    # the last map message's landmarks: mean at the sphere, ellipse points at Mahalanobis distance 2
    m, upd = src["map"][-1], fox["/map/landmarks"][-1][1]
    assert [e.id for e in upd.entities] == [f"landmark/{int(i)}" for i in m["ids"]]
    for e, mu, cov in zip(upd.entities, m["mean"], m["cov"], strict=True):
        assert [e.spheres[0].pose.position.x, e.spheres[0].pose.position.y] == mu.tolist()
        pts = np.array([[p.x, p.y] for p in e.lines[0].points]) - mu
        d2 = np.einsum("ni,ij,nj->n", pts, np.linalg.inv(cov), pts)
        assert np.allclose(d2, 4.0, rtol=1e-9)
    # rays start at the estimate of the scan's step and end at range-bearing from it
    scan = src["scan"][-1]
    est = next(p["mean"] for p in src["pose"] if p["step"] == scan["step"])
    rays = fox["/scan/rays"][-1][1].entities[0].lines[0]
    pts = np.array([[p.x, p.y] for p in rays.points]).reshape(-1, 2, 2)
    assert np.allclose(pts[:, 0], est[:2], atol=1e-12)
    assert np.allclose(np.hypot(*(pts[:, 1] - pts[:, 0]).T), scan["z"][:, 0], rtol=1e-12)
    # path increments: joined segments that together are the start pose and every estimate
    segs = [np.array([[p.x, p.y] for p in u.entities[0].lines[0].points]) for _, u in fox["/path/estimated"]]
    assert len({u.entities[0].id for _, u in fox["/path/estimated"]}) == len(segs)
    joined = np.vstack([segs[0]] + [s[1:] for s in segs[1:]])
    assert all(np.array_equal(a[-1], b[0]) for a, b in zip(segs, segs[1:], strict=False))
    want = np.vstack([src["world"][0]["start_pose"][:2]] + [p["mean"][:2] for p in src["pose"]])
    assert np.array_equal(joined, want)
    assert max(len(s) for s in segs) < 20, "increments, not the whole path each time"


def fox_frame() -> str:
    return fb.FRAME


def _write(path: Path, items: list[tuple[str, dict[str, Any]]], meta: dict[str, Any]) -> None:
    w = RecordingWriter(path, meta)
    for i, (topic, msg) in enumerate(items):
        w.write(topic, codec.pack({"seq": i, **msg}), int(msg.get("t", 0.0) * 1e9), i)
    w.finish()


def test_labels_map_final_and_unknown_topics(tmp_path: Path) -> None:
    """Unknown data association: landmarks keyed by labels; map_final replaces them; other topics are ignored."""
    cov = np.tile(np.eye(2) * 0.04, (2, 1, 1))
    world = {
        "name": "w",
        "landmarks": np.array([[1.0, 2.0]]),
        "ids": np.array([7]),
        "waypoints": np.zeros((0, 2)),
        "start_pose": np.zeros(3),
        "motion_model": "bicycle",
        "wheelbase": 2.0,
    }
    items = [
        ("world", world),
        ("from_a_later_version", {"t": 0.0, "anything": 1}),
        (
            "map",
            {
                "scan": 0,
                "step": 1,
                "t": 0.1,
                "labels": np.array([3, 5]),
                "particle": 0,
                "mean": np.array([[1.0, 2.0], [3.0, 4.0]]),
                "cov": cov,
                "r": np.eye(2) * 0.01,
                "stats": {},
            },
        ),
        (
            "map_final",
            {
                "scan": 0,
                "chunk": 0,
                "chunks": 1,
                "particle": 0,
                "labels": np.array([3, 9]),
                "mean": np.array([[1.5, 2.5], [5.0, 6.0]]),
                "cov": cov,
                "evidence": np.ones(2),
            },
        ),
    ]
    src = tmp_path / "labels.mcap"
    _write(src, items, {"config": {"run_id": "x"}})
    res = export_foxglove(src, tmp_path / "out.mcap")
    assert res.skipped == 0
    fox, _, _ = read_foxglove(tmp_path / "out.mcap")
    first, final = (u for _, u in fox["/map/landmarks"])
    assert [e.id for e in first.entities] == ["landmark/L3", "landmark/L5"] and not first.deletions
    assert [e.id for e in final.entities] == ["landmark/L3", "landmark/L9"]
    assert final.deletions[0].type == 1  # ALL: the final map replaces what the scans showed
    assert "from_a_later_version" not in fox


def test_truncated_recording_exports_its_complete_chunks(tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    data = REFERENCE.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.warns(SalvageWarning):
        kept = len(read_recording(cut).by_topic("particles"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = export_foxglove(cut, tmp_path / "cut-out.mcap")
    assert not res.complete and any(issubclass(w.category, SalvageWarning) for w in caught)
    fox, _, _ = read_foxglove(tmp_path / "cut-out.mcap")
    assert 0 < len(fox["/particles"]) == kept


def test_cli_export_refuses_to_overwrite_and_explains(
    tmp_path: Path, exported: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cli.mcap"
    assert main(["export", str(REFERENCE), "--to", "foxglove", str(out), "--quiet"]) == 0
    assert "open it in Foxglove" in capsys.readouterr().out
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and {c.topic for c in summary.channels.values()} == set(exported["fox"])
    assert main(["export", str(REFERENCE), "--to", "foxglove", str(out), "--quiet"]) == 1
    assert "pass --force" in capsys.readouterr().err
    assert main(["export", str(REFERENCE), "--to", "foxglove", str(out), "--quiet", "--force"]) == 0
    copy = tmp_path / "src.mcap"
    shutil.copy(REFERENCE, copy)
    assert main(["export", str(copy), "--to", "foxglove", str(copy), "--force", "--quiet"]) == 1
    assert "would overwrite the recording" in capsys.readouterr().err and copy.stat().st_size > 0
    assert main(["export", str(tmp_path / "missing.mcap"), "--to", "foxglove", str(tmp_path / "x.mcap")]) == 1
    assert "no such recording" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["export", "--help"])
    text = capsys.readouterr().out
    for opt in ("--to", "foxglove", "ros2", "tum", "--force", "--truth-heading", "--quiet", "evo_ape"):
        assert opt in text
