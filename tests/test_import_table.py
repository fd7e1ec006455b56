"""``import table``: a small dataset in the table format imports, reprocesses and exports."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmslam.common.cli.main import main
from swarmslam.common.intervals import STEP_TOPICS, split_steps
from swarmslam.common.tools.export.foxglove import export_foxglove
from swarmslam.common.tools.export.ros2 import export_ros2
from swarmslam.common.tools.export.tum import EST_NAME, TRUE_NAME, export_tum, read_tum
from swarmslam.common.tools.importers.table import import_table
from swarmslam.common.tools.replay import load_recording, recorded_config, reprocess

LANDMARKS = np.array([[4, 0], [6, 5], [0, 7], [-5, 5], [-6, -2], [0, -5], [5, -5], [2, 2]], dtype=float)
T0 = 1000.0  # the files' clock starts anywhere
DT = 0.05
ROBOT = """\
name: circle
motion_model: unicycle
wheelbase: 0.4
max_range: 8
fov_deg: 180
sigma_r: 0.05
sigma_b_deg: 0.6
sigma_v: 0.1
sigma_steer_deg: 3
particles: 5
"""


def write_dataset(
    folder: Path, ids: bool = True, heading: bool = True, seconds: float = 20.0, seed: int = 4
) -> dict[str, Any]:
    """A robot driving a circle among 8 landmarks, detections every 0.2 s between odometry rows."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    v, w = 1.0, 0.2
    pose = np.array([0.0, -2.0, 0.0])
    odo, truth, det = [], [], []
    for i in range(int(seconds / DT) + 1):
        t = T0 + i * DT
        x, y, th = (float(c) for c in pose)
        odo.append(f"{t!r},{float(v + rng.normal(0, 0.05))!r},{float(w + rng.normal(0, 0.02))!r}")
        truth.append(f"{t!r},{x!r},{y!r}" + (f",{th!r}" if heading else ""))
        if i % 4 == 2:  # halfway to the next odometry row: the step is split there
            half = pose + 0.5 * DT * np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])
            for j, p in enumerate(LANDMARKS):
                d = p - half[:2]
                r, b = math.hypot(*d), math.remainder(math.atan2(d[1], d[0]) - half[2], 2 * math.pi)
                if r < 8 and abs(b) < math.pi / 2:
                    row = f"{t + DT / 2!r},{float(r + rng.normal(0, 0.05))!r},{float(b + rng.normal(0, 0.01))!r}"
                    det.append(row + (f",{j + 1}" if ids else ""))
        pose = pose + DT * np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])
    (folder / "robot.yaml").write_text(ROBOT + ("" if heading else "start_pose: [0, -2, 0]\n"))
    (folder / "odometry.csv").write_text("# commanded speed and turn rate\nt,v,turn_rate\n" + "\n".join(odo) + "\n")
    (folder / "detections.csv").write_text("t,range,bearing" + (",id" if ids else "") + "\n" + "\n".join(det) + "\n")
    (folder / "truth.csv").write_text("t,x,y" + (",heading" if heading else "") + "\n" + "\n".join(truth) + "\n")
    (folder / "landmarks.csv").write_text(
        "id,x,y\n" + "".join(f"{j + 1},{x},{y}\n" for j, (x, y) in enumerate(LANDMARKS))
    )
    return {"rows": len(odo), "detections": len(det)}


def by_topic(path: Path) -> dict[str, list[dict[str, Any]]]:
    from swarmslam.common.tools.export.stream import stream_recording

    out: dict[str, list[dict[str, Any]]] = {}
    for topic, _, m in stream_recording(path):
        out.setdefault(topic, []).extend(split_steps(topic, m) if topic in STEP_TOPICS else [m])  # per step
    return out


def test_import_reprocess_and_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    made = write_dataset(tmp_path / "data")
    rec = tmp_path / "circle.mcap"
    assert main(["import", "table", str(tmp_path / "data"), "--out", str(rec)]) == 0
    assert "swarmslam import table circle" in capsys.readouterr().out
    msgs = by_topic(rec)
    world, scans, controls, truth = msgs["world"][0], msgs["scan"], msgs["control"], msgs["truth"]
    assert world["name"] == "table:circle" and world["motion_model"] == "unicycle" and world["wheelbase"] == 0.4
    assert np.array_equal(world["landmarks"], LANDMARKS) and np.array_equal(world["start_pose"], [0.0, -2.0, 0.0])
    assert sum(len(s["ids"]) for s in scans) == made["detections"]
    assert len(controls) == made["rows"] - 1 + len(scans)  # every scan splits an odometry interval
    assert [round(c["dt"] / DT, 9) for c in controls[:5]] == [1.0, 1.0, 0.5, 0.5, 1.0]  # split at the scan
    assert controls[2]["scan_follows"] and scans[0]["step"] == 3 and scans[0]["t"] == pytest.approx(2.5 * DT)
    assert all(t["valid"] for t in truth)
    cfg = recorded_config(load_recording(rec))
    assert cfg.filter.particles == 5 and cfg.scenario.sigma_r == 0.05 and cfg.scenario.max_range == 8
    assert load_recording(rec).metadata["import"]["truth_heading"] is True

    summary = reprocess(rec, tmp_path / "re")
    assert summary["inputs_complete"] and summary["scans"] == len(scans)
    assert summary["rmse_position_m"] < 0.3 and summary["map_rmse_m"] < 0.3
    out = tmp_path / "re" / "run.mcap"
    for res in (
        export_foxglove(out, tmp_path / "fox.mcap"),
        export_ros2(out, tmp_path / "bag"),
        export_tum(out, tmp_path / "tum"),
    ):
        assert res.skipped == 0 and res.read > 0 and res.complete
    est = read_tum(tmp_path / "tum" / EST_NAME)
    assert len(est) == summary["steps"] and not np.all(read_tum(tmp_path / "tum" / TRUE_NAME)[:, 7] == 1.0)
    assert main(["monitor", "--from", str(out), "--save", str(tmp_path / "m.rrd"), "--quiet"]) == 0


def test_without_ids_or_heading(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_dataset(tmp_path / "data", ids=False, heading=False, seconds=4.0)
    rec = tmp_path / "anon.mcap"
    stats = import_table(tmp_path / "data", rec)
    assert not stats.with_ids and not stats.truth_heading
    msgs = by_topic(rec)
    assert all(np.all(s["ids"] == -1) for s in msgs["scan"])
    cfg = recorded_config(load_recording(rec))
    assert cfg.filter.association == "ml"
    summary = reprocess(rec, tmp_path / "re")
    assert summary["inputs_complete"]
    res = export_tum(tmp_path / "re" / "run.mcap", tmp_path / "tum")
    assert res.figures["truth_heading"] == 0.0  # read through the reprocessed copy's source
    true = read_tum(tmp_path / "tum" / TRUE_NAME)
    assert np.all(true[:, 7] == 1.0)
    assert export_foxglove(tmp_path / "re" / "run.mcap", tmp_path / "fox.mcap").skipped == 0
    # without start_pose, a truth without heading cannot start the filter
    (tmp_path / "data" / "robot.yaml").write_text(ROBOT)
    assert main(["import", "table", str(tmp_path / "data"), "--out", str(tmp_path / "x.mcap")]) == 1
    assert "start_pose" in capsys.readouterr().err and not (tmp_path / "x.mcap").exists()


def test_bicycle_model_reads_steer(tmp_path: Path) -> None:
    write_dataset(tmp_path / "data", seconds=4.0)
    d = tmp_path / "data"
    (d / "odometry.csv").write_text((d / "odometry.csv").read_text().replace("t,v,turn_rate", "t,v,steer"))
    (d / "robot.yaml").write_text(ROBOT.replace("unicycle", "bicycle"))
    import_table(d, tmp_path / "b.mcap")
    msgs = by_topic(tmp_path / "b.mcap")
    assert msgs["world"][0]["motion_model"] == "bicycle"
    assert recorded_config(load_recording(tmp_path / "b.mcap")).scenario.motion_model == "bicycle"


@pytest.mark.parametrize(
    ("file", "edit", "message"),
    [
        ("robot.yaml", None, "no robot.yaml"),
        ("robot.yaml", "colour: red\n", "unknown keys ['colour']"),
        ("robot.yaml", ROBOT.replace("sigma_r: 0.05\n", ""), "missing sigma_r"),
        ("robot.yaml", ROBOT.replace("unicycle", "tank"), "motion_model must be unicycle or bicycle"),
        ("robot.yaml", ROBOT.replace("wheelbase: 0.4\n", "").replace("unicycle", "bicycle"), "needs a wheelbase"),
        ("robot.yaml", ROBOT.replace("sigma_v: 0.1\n", ""), "odometry noise"),
        ("odometry.csv", "t,speed,turn_rate\n1,2,3\n", "the header must name the columns t,v,turn_rate"),
        ("odometry.csv", "t,v,turn_rate\n1,2,x\n2,2,2\n", "data row 1 holds a value that is not a number"),
        ("odometry.csv", "t,v,turn_rate\n1,2\n", "data row 1 has 2 values"),
        ("detections.csv", "t,range,bearing,id\n1000.1,2,0,-3\n", "ids must be integers >= 0"),
        ("detections.csv", "t,range,bearing,id\n", "no detection within the odometry's time span"),
        ("truth.csv", "t,x,y\n1000,0,0\n", "needs at least 2 rows"),
    ],
)
def test_bad_input_is_refused_with_a_clear_error(tmp_path: Path, file: str, edit: str | None, message: str) -> None:
    write_dataset(tmp_path / "data", seconds=2.0)
    path = tmp_path / "data" / file
    if edit is None:
        path.unlink()
    elif file == "robot.yaml" and not edit.startswith("name:"):
        path.write_text(edit if "motion_model" in edit else ROBOT + edit)
    else:
        path.write_text(edit)
    with pytest.raises((ValueError, FileNotFoundError)) as exc:
        import_table(tmp_path / "data", tmp_path / "out.mcap")
    assert message in str(exc.value)
    assert not (tmp_path / "out.mcap").exists()


def test_cli_help_documents_the_format(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["import", "table", "--help"])
    text = capsys.readouterr().out
    for word in (
        "robot.yaml",
        "odometry.csv",
        "detections.csv",
        "truth.csv",
        "landmarks.csv",
        "docs/formats.md",
        "--out",
    ):
        assert word in text
