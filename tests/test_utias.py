"""The UTIAS MRCLAM importer: a synthetic dataset with every corner case, then slices of the real one;
and the evaluator's rigid alignment.

The real-data tests need utias/MRCLAM_Dataset6 in the data folder and are skipped where it is absent.
The slices are 90 s long: robot 2 first sees another robot at about 80 s.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from swarmslam.common.intervals import steps_in
from swarmslam.common.messages import decode
from swarmslam.common.models import wrap
from swarmslam.common.recording import read_recording
from swarmslam.common.tools.importers.utias import build_run, import_utias, load_robot
from swarmslam.common.tools.replay import recorded_config, reprocess
from swarmslam.services.evaluator.step import aligned_errors, rigid_align_2d
from tests.conftest import DATA, load_benchmark

DATASET6 = DATA / "utias" / "MRCLAM_Dataset6"
HEADER = "# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n# a test file\n"


@pytest.fixture
def dataset6() -> Path:
    if not DATASET6.is_dir():
        pytest.skip(f"the MRCLAM dataset 6 is not at {DATASET6} (set SWARMSLAM_DATA to the data folder)")
    return DATASET6


def _write(folder: Path, name: str, rows: list[str]) -> None:
    (folder / name).write_text(HEADER + "\n".join(rows) + "\n")


@pytest.fixture
def synthetic(tmp_path: Path) -> Path:
    """Robot 1 of a tiny dataset: 5 odometry records (one duplicate time), 10 measurements, a Vicon gap."""
    d = tmp_path / "MRCLAM_Synthetic"
    d.mkdir()
    _write(d, "Barcodes.dat", ["1 5", "2 14", "6 63", "7 81"])
    _write(d, "Landmark_Groundtruth.dat", ["6 2.0 0.0 0.0001 0.0001", "7 0.0 2.0 0.0001 0.0001"])
    _write(
        d,
        "Robot1_Odometry.dat",
        ["1000.000 0.1 0.0", "1000.100 0.1 0.0", "1000.100 0.2 0.1", "1000.300 0.0 0.2", "1000.400 0.0 0.0"],
    )
    _write(
        d,
        "Robot1_Measurement.dat",
        [
            "999.950 63 1.0 0.1",  # before the first odometry: no control to follow
            "1000.050 63 2.0 0.0",  # inside the first interval: split there
            "1000.050 14 1.5 0.2",  # a robot (subject 2)
            "1000.100 81 2.0 1.5",  # at an odometry time: no split
            "1000.150 63 1.9 0.01",  # two scans inside (0.1, 0.3]
            "1000.150 99 1.0 0.0",  # a barcode in no table
            "1000.150 63 1.8 0.02",  # the same landmark again in one scan
            "1000.250 81 1.9 1.4",
            "1000.260 5 1.0 0.0",  # a robot only: no scan
            "1000.500 63 1.0 0.0",  # after the last odometry
        ],
    )
    _write(
        d,
        "Robot1_Groundtruth.dat",
        ["999.900 0.0 0.0 3.0", "1000.000 0.0 0.0 3.1", "1000.100 0.01 0.0 -3.1", "1000.200 0.02 0.0 -3.1",
         "1000.600 0.03 0.0 -3.1"],
    )  # fmt: skip
    return d


def test_synthetic_stream_splits_intervals_at_scans_and_counts_what_it_drops(synthetic):
    data = load_robot(synthetic, 1)
    run = build_run(data, odometry_delay=0.0)
    st = run.stats
    assert (st.odometry_records, st.duplicate_odometry) == (5, 1)
    assert (st.control_steps, st.split_steps, st.scans) == (6, 3, 4)
    assert (st.measurements, st.measurements_outside, st.dropped_robot, st.dropped_unknown, st.dropped_repeat) == (
        10,
        2,
        2,
        1,
        1,
    )
    assert st.measurements_used == 4
    np.testing.assert_allclose(run.step_t, [0.05, 0.1, 0.15, 0.25, 0.3, 0.4])
    np.testing.assert_allclose(run.dt, [0.05, 0.05, 0.05, 0.1, 0.05, 0.1])
    # each step holds the command of the odometry interval it lies in; duplicates keep the last record
    np.testing.assert_array_equal(run.u, [[0.1, 0.0], [0.1, 0.0], [0.2, 0.1], [0.2, 0.1], [0.2, 0.1], [0.0, 0.2]])
    np.testing.assert_array_equal(run.scan_step, [1, 2, 3, 4])
    assert [ids.tolist() for ids in run.scan_ids] == [[6], [7], [6], [7]]
    np.testing.assert_array_equal(run.scan_z[2], [[1.9, 0.01]])  # the first sighting of a repeated landmark
    # truth: heading interpolated along the short arc across ±pi; steps in the 0.4 s Vicon gap are invalid
    assert run.valid.tolist() == [True, True, True, False, False, False]
    assert abs(abs(run.truth[0, 2]) - np.pi) < 1e-9
    np.testing.assert_allclose(run.truth[2, :2], [0.015, 0.0])
    np.testing.assert_allclose(run.world["start_pose"], [0.0, 0.0, 3.1])
    assert run.world["ids"].tolist() == [6, 7] and run.world["motion_model"] == "unicycle"
    # an odometry delay moves the commands later: the scan at the new first odometry time has no step before it
    shifted = build_run(data, odometry_delay=0.05).stats
    assert (shifted.control_steps, shifted.split_steps, shifted.measurements_outside) == (5, 2, 4)


def test_synthetic_recording_reprocesses_and_skips_steps_without_truth(synthetic, tmp_path):
    out = tmp_path / "synthetic.mcap"
    import_utias(synthetic, 1, out, odometry_delay=0.0)
    rec = read_recording(out)
    assert rec.topics() == {"world": 1, "truth": 5, "control": 5, "scan": 4, "end": 1}  # 6 steps, 4 scans
    assert sum(steps_in(decode("control", m.data)) for m in rec.by_topic("control")) == 6
    cfg = recorded_config(rec)
    assert cfg.scenario.name == "utias" and cfg.scenario.motion_model == "unicycle"
    assert cfg.world == "utias:MRCLAM_Synthetic:robot1" and cfg.filter.gate_probability == 0.999
    summary = reprocess(rec, tmp_path / "re", cfg)
    assert summary["inputs_complete"]
    assert (summary["steps"], summary["steps_without_truth"], summary["scans"]) == (3, 3, 4)
    assert summary["gated_measurements"] == 0
    assert "aligned_rmse_position_m" in summary
    metrics = read_recording(tmp_path / "re" / "run.mcap", topics=["metrics"]).messages
    got = [decode("metrics", m.data) for m in metrics]
    assert [m["scan"] for m in got] == [0, 1, 2, 3]  # every scan has metrics (the source paces on them) ...
    assert got[3]["pos_err"] is None and got[3]["nees"] is None  # ... scan 3's step has no truth: no pose error
    assert all(m["pos_err"] is not None for m in got[:3])


def _raw(path: Path) -> np.ndarray:
    rows = [line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    return np.array(rows, dtype=np.float64)


def test_slice_of_robot2_matches_the_raw_files(dataset6):
    run = build_run(load_robot(dataset6, 2), duration=90.0, odometry_delay=0.0)
    st = run.stats
    odo = _raw(dataset6 / "Robot2_Odometry.dat")
    meas = _raw(dataset6 / "Robot2_Measurement.dat")
    subject = {int(b): int(s) for s, b in _raw(dataset6 / "Barcodes.dat")}
    t0 = odo[0, 0]
    odo = odo[odo[:, 0] - t0 <= 90.0 + 1e-6]
    times = np.unique(odo[:, 0])
    assert st.odometry_records == len(odo) and st.duplicate_odometry == len(odo) - len(times)
    inside = meas[(meas[:, 0] > t0 + 1e-6) & (meas[:, 0] <= times[-1] + 1e-6)]
    subjects = np.array([subject.get(int(b), -1) for b in inside[:, 1]])
    assert st.dropped_robot == int(np.sum((subjects >= 1) & (subjects <= 5))) > 0
    assert st.dropped_unknown == int(np.sum(subjects == -1))
    landmark = inside[subjects >= 6]
    assert st.measurements_used == len(landmark) and st.scans == len(np.unique(landmark[:, 0]))
    assert st.control_steps == len(times) - 1 + st.split_steps
    assert abs(float(run.step_t[-1]) - (times[-1] - t0)) < 1e-6 and abs(run.dt.sum() - (times[-1] - t0)) < 1e-6
    # the first scan: every landmark row of the first timestamp with a landmark, in file order
    first = landmark[landmark[:, 0] == landmark[0, 0]]
    assert run.scan_ids[0].tolist() == [subject[int(b)] for b in first[:, 1]]
    np.testing.assert_array_equal(run.scan_z[0], first[:, 2:4])
    k = int(run.scan_step[0]) - 1
    assert abs(run.step_t[k] - (first[0, 0] - t0)) < 1e-6  # the file times are Unix seconds: float64 to 0.2 µs
    assert set(np.concatenate(run.scan_ids).tolist()) <= set(range(6, 21))


def test_unknown_barcodes_of_robot4_are_dropped(dataset6):
    run = build_run(load_robot(dataset6, 4), duration=160.0)
    assert run.stats.dropped_unknown == 3  # barcode 50 at 150-152 s is in no table of dataset 6
    assert 50 not in np.concatenate(run.scan_ids).tolist()


def test_slice_of_robot2_reprocesses_to_the_end(dataset6, tmp_path):
    out = tmp_path / "robot2.mcap"
    stats = import_utias(dataset6, 2, out, duration=90.0)
    rec = read_recording(out)
    cfg = recorded_config(rec)
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, particles=10))
    summary = reprocess(rec, tmp_path / "re", cfg, record=False)
    assert summary["inputs_complete"] and summary["particles"] == 10
    assert summary["steps"] + summary["steps_without_truth"] == stats.control_steps
    assert summary["scans"] == stats.scans
    assert summary["rmse_position_m"] < 2.0 and summary["map_rmse_m"] is not None


def test_rigid_alignment_recovers_a_rotated_and_shifted_estimate():
    rng = np.random.default_rng(4)
    truth_map = {i: rng.uniform(-5, 5, 2) for i in range(6, 12)}
    theta, shift = np.radians(25.0), np.array([1.5, -0.7])
    c, s = np.cos(theta), np.sin(theta)
    back = np.array([[c, s], [-s, c]])  # the estimate's frame is the truth's rotated by -theta, then shifted back
    est_map = {i: back @ (p - shift) for i, p in truth_map.items()}
    true_path = np.column_stack([rng.uniform(-4, 4, (50, 2)), rng.uniform(-np.pi, np.pi, 50)])
    est_path = np.column_stack([(true_path[:, :2] - shift) @ back.T, wrap(true_path[:, 2] - theta)])
    angle, t = rigid_align_2d(np.array(list(est_map.values())), np.array(list(truth_map.values())))
    assert abs(angle - theta) < 1e-12 and np.allclose(t, shift)
    out = aligned_errors(est_map, truth_map, est_path, true_path)
    assert out is not None and abs(out["alignment_rotation_deg"] - 25.0) < 1e-9
    for key in ("aligned_rmse_position_m", "aligned_rmse_heading_deg", "aligned_map_rmse_m"):
        assert out[key] < 1e-9
    assert aligned_errors({6: est_map[6]}, truth_map, est_path, true_path) is None  # one landmark: no rotation


def test_variogram_tells_white_noise_from_noise_that_persists() -> None:
    uc = load_benchmark("utias_compare")
    rng = np.random.default_rng(3)
    t = np.tile(np.arange(0.0, 600.0, 0.5), 2)  # two landmarks, each seen every 0.5 s for 10 minutes
    lm = np.repeat([6, 7], len(t) // 2)
    white = rng.normal(0.0, 0.1, t.size)
    # AR(1) with a 10 s time constant and the same 0.1 stationary σ: what the MRCLAM ranges look like
    a = np.exp(-0.5 / 10.0)
    ar = np.empty(t.size)
    for k in range(t.size):
        ar[k] = (
            rng.normal(0.0, 0.1)
            if k % (t.size // 2) == 0
            else a * ar[k - 1] + rng.normal(0.0, 0.1 * np.sqrt(1 - a * a))
        )
    for lag in (0.0, 5.0, 20.0):
        r, b = uc.variogram(t, lm, white, np.radians(white * 10), lag)
        assert r == pytest.approx(0.1, rel=0.1) and b == pytest.approx(1.0, rel=0.1)  # white: σ at every lag
    r0 = uc.variogram(t, lm, ar, ar, 0.0)[0]
    r20 = uc.variogram(t, lm, ar, ar, 20.0)[0]
    assert r0 == pytest.approx(0.1 * np.sqrt(1 - a), rel=0.15)  # √(1 - ρ(0.5 s)) σ ≈ 0.16 σ
    assert r20 == pytest.approx(0.1 * np.sqrt(1 - np.exp(-20.5 / 10.0)), rel=0.15)
