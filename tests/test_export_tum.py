"""``export --to tum``: the files parse, their positions are the evaluator's, and the path fit is a rigid fit."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from swarmslam.common.cli.main import main
from swarmslam.common.intervals import join_steps, split_steps
from swarmslam.common.tools.export.stream import stream_recording
from swarmslam.common.tools.export.tum import EST_NAME, TRUE_NAME, export_tum, path_fit_rmse, read_tum
from swarmslam.common.tools.replay import load_recording, recorded_config, reprocess
from swarmslam.common.world import data_root

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "recordings" / "reference" / "run.mcap"
UTIAS = data_root(required=False) / "utias" / "MRCLAM_Dataset6"


def scored_steps(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sim times, estimates and truths of every step whose truth is valid: what the evaluator scores."""
    truth: dict[int, np.ndarray | None] = {}
    pose: dict[int, tuple[float, np.ndarray]] = {}
    for topic, _, batch in stream_recording(path, ("truth", "pose")):
        for m in split_steps(topic, batch):
            if topic == "truth":
                truth[m["step"]] = None if m.get("valid") is False else m["pose"]
            else:
                pose[m["step"]] = (m["t"], m["mean"])
    steps = sorted(s for s in pose if truth.get(s) is not None)
    return (
        np.array([pose[s][0] for s in steps]),
        np.array([pose[s][1] for s in steps]),
        np.array([truth[s] for s in steps]),
    )


def heading(rows: np.ndarray) -> np.ndarray:
    return 2.0 * np.arctan2(rows[:, 6], rows[:, 7])


def test_positions_equal_the_evaluators(tmp_path: Path) -> None:
    res = export_tum(REFERENCE, tmp_path / "tum")
    est, true = read_tum(tmp_path / "tum" / EST_NAME), read_tum(tmp_path / "tum" / TRUE_NAME)
    t, mean, truth = scored_steps(REFERENCE)
    assert np.array_equal(est[:, 0], t) and np.array_equal(true[:, 0], t)
    assert np.array_equal(est[:, 1:3], mean[:, :2]) and np.array_equal(true[:, 1:3], truth[:, :2])
    assert np.all(est[:, 3:6] == 0.0) and np.allclose(np.abs(est[:, 6:]).sum(axis=1) > 0, True)
    assert np.allclose(np.cos(heading(est) - mean[:, 2]), 1.0, atol=1e-12)
    assert np.allclose(np.cos(heading(true) - truth[:, 2]), 1.0, atol=1e-12)
    summary = json.loads((REFERENCE.parent / "summary.json").read_text())
    assert res.figures["rmse_position_m"] == pytest.approx(summary["rmse_position_m"], rel=1e-12)
    assert res.figures["poses"] == len(est) == summary["steps"]
    assert res.figures["path_fit_rmse_m"] < res.figures["rmse_position_m"]


def test_path_fit_recovers_a_rigid_motion() -> None:
    rng = np.random.default_rng(5)
    true = np.cumsum(rng.normal(size=(200, 2)), axis=0)
    th = math.radians(12.0)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    est = true @ rot.T + [3.0, -4.0]
    fit = path_fit_rmse(est, true)
    assert fit["path_fit_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert fit["path_fit_rotation_deg"] == pytest.approx(-12.0, abs=1e-9)
    noisy = est + rng.normal(scale=0.1, size=est.shape)
    assert 0.05 < path_fit_rmse(noisy, true)["path_fit_rmse_m"] < 0.15
    with pytest.raises(ValueError):
        path_fit_rmse(est[:3], true[:4])


def test_truth_without_heading_and_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t"
    assert main(["export", str(REFERENCE), "--to", "tum", str(out), "--truth-heading", "no", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "compare translation only" in text and "evo_ape tum" in text and "RMS after a rigid fit" in text
    true = read_tum(out / TRUE_NAME)
    assert np.all(true[:, 4:7] == 0.0) and np.all(true[:, 7] == 1.0)
    assert not np.all(read_tum(out / EST_NAME)[:, 7] == 1.0)
    (out / "other.txt").write_text("x")
    assert main(["export", str(REFERENCE), "--to", "tum", str(out), "--force", "--quiet"]) == 1
    assert "holds files no export wrote" in capsys.readouterr().err


@pytest.mark.skipif(not UTIAS.is_dir(), reason=f"UTIAS MRCLAM Dataset 6 not found at {UTIAS} (set SWARMSLAM_DATA)")
def test_imported_mrclam_skips_steps_without_truth(tmp_path: Path) -> None:
    from swarmslam.common.tools.importers.utias import import_utias

    imported = tmp_path / "robot2.mcap"
    stats = import_utias(UTIAS, 2, imported, duration=10.0)
    cfg = recorded_config(load_recording(imported))
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, particles=5))
    summary = reprocess(imported, tmp_path / "re", cfg)
    rec = tmp_path / "re" / "run.mcap"
    res = export_tum(rec, tmp_path / "tum")
    est = read_tum(tmp_path / "tum" / EST_NAME)
    t, mean, _ = scored_steps(rec)
    assert len(est) == stats.control_steps - summary["steps_without_truth"] == summary["steps"]
    assert np.array_equal(est[:, 1:3], mean[:, :2])
    assert res.figures["rmse_position_m"] == pytest.approx(summary["rmse_position_m"], rel=1e-9)


def test_truth_of_a_point_off_the_pose_without_heading(tmp_path: Path) -> None:
    """A GPS reference: the world says the truth is of the antenna (truth_point) and has no heading."""
    from swarmslam.common import codec
    from swarmslam.common.recording import RecordingWriter

    world = {
        "name": "gps",
        "landmarks": np.zeros((0, 2)),
        "ids": np.zeros(0, dtype=np.int64),
        "waypoints": np.zeros((0, 2)),
        "start_pose": np.zeros(3),
        "motion_model": "unicycle",
        "wheelbase": 2.0,
        "truth_point": np.array([1.0, 0.5]),
        "truth_heading": False,
    }
    w = RecordingWriter(tmp_path / "gps.mcap", {})
    w.write("world", codec.pack({"seq": 0, **world}), 0, 0)
    truth, poses = [], []
    for k in range(1, 4):
        t, mean = 0.1 * k, np.array([float(k), 0.0, math.pi / 2])
        truth.append({"step": k, "t": t, "pose": np.array([k, 1.0, 0.0]), "valid": k != 2})
        poses.append(
            {"step": k, "t": t, "mean": mean, "cov": np.eye(3), "best": mean, "neff": 1.0, "scans": 0, "last": k == 3}
        )
    w.write("truth", codec.pack({"seq": 0, **join_steps("truth", truth)}), 0, 0)  # one interval of 3 steps
    w.write("pose", codec.pack({"seq": 0, **join_steps("pose", poses)}), 0, 0)
    w.finish()
    res = export_tum(tmp_path / "gps.mcap", tmp_path / "tum")
    est, true = read_tum(tmp_path / "tum" / EST_NAME), read_tum(tmp_path / "tum" / TRUE_NAME)
    assert est[:, 0].tolist() == [0.1, 0.30000000000000004]  # step 2 has no valid truth
    assert np.allclose(est[:, 1:3], [[1.0 - 0.5, 1.0], [3.0 - 0.5, 1.0]], atol=1e-12)  # the antenna, heading +y
    assert np.all(true[:, 7] == 1.0) and res.figures["truth_heading"] == 0.0
