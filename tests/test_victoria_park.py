"""The Victoria Park importer: a synthetic .mat file that checks every conversion, then the real file's first minute.

The real-data test needs victoria_park/VictoriaPark.mat in the data folder and is skipped where it
is absent.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from swarmslam.common.cli.main import main
from swarmslam.common.cli.options import VARIANT_FIELDS
from swarmslam.common.config import make_filter_config
from swarmslam.common.intervals import steps_in
from swarmslam.common.messages import decode
from swarmslam.common.recording import read_recording
from swarmslam.common.tools.importers.utias import to_ticks
from swarmslam.common.tools.importers.victoria_park import (
    ENCODER_OFFSET,
    SENSOR_OFFSET,
    WHEELBASE,
    OutlierRule,
    VictoriaParkData,
    axle_from_laser,
    build_run,
    default_file,
    gps_outliers,
    hampel_outliers,
    import_victoria_park,
    laser_travel,
    load_mat,
)
from swarmslam.common.tools.replay import recorded_config, reprocess

T0 = 100.0  # s: the synthetic file's first control time
HEADING = math.radians(30.0)
SPEED = 2.0  # m/s after the first 0.2 s at rest
LASER0 = np.array([10.0, -5.0])  # where the laser stands at the start


def laser_at(t: np.ndarray) -> np.ndarray:
    """The synthetic car's laser point (n, 2) at file times ``t``: at rest until T0 + 0.2, then straight on."""
    s = SPEED * np.clip(np.asarray(t) - (T0 + 0.2), 0.0, None)
    return LASER0 + s[:, None] * np.array([math.cos(HEADING), math.sin(HEADING)])


@pytest.fixture
def synthetic(tmp_path: Path) -> Path:
    """10 s of a car driving straight: 401 control records, six scans, GPS every 0.2 s with one gross outlier."""
    tu = T0 + 0.025 * np.arange(401)
    ut = np.zeros((3, len(tu)))
    ut[0] = np.where(tu >= T0 + 0.2, SPEED, 0.0)  # the record at T0 + 0.2 starts the motion
    zt = np.empty((1, 6), dtype=object)
    zt[0, 0] = np.array([[5.0], [math.pi / 2], [0.3]])  # before the first control: outside
    zt[0, 1] = np.array([[10.0, 20.0, 30.0], [math.pi / 2, math.pi, 0.1], [0.2, 0.3, 0.4]])  # inside an interval
    zt[0, 2] = np.zeros((0, 0))  # empty: kept as a scan without detections
    zt[0, 3] = np.array([[12.0], [2.0], [0.5]])  # at a control time: no split
    zt[0, 4] = np.array([[8.0, 9.0], [1.0, 1.5], [0.1, 0.1]])  # inside an interval
    zt[0, 5] = np.array([[7.0], [1.0], [0.2]])  # after the last control: outside
    tz = np.array([T0 - 0.1, T0 + 0.110, T0 + 0.530, T0 + 1.000, T0 + 5.013, T0 + 10.5])
    tg = T0 - 0.5 + 0.2 * np.arange(56) + 0.007  # 99.507 ... 110.507 s; the last is past the controls
    gps = laser_at(tg)
    gps[30] += [40.0, -25.0]  # a gross outlier at 105.507 s
    gps[45] += [1.0, 0.5]  # a small error, under the rule's floor: kept
    scipy.io.savemat(
        tmp_path / "synthetic.mat",
        {"ut": ut, "timeUt": tu[None, :], "zt": zt, "timeZt": tz[None, :], "gps": gps.T, "timeGps": tg[None, :]},
    )
    return tmp_path / "synthetic.mat"


def test_synthetic_file_converts_controls_scans_truth_and_start(synthetic):
    data = load_mat(synthetic)
    run = build_run(data, source=str(synthetic))
    st = run.stats
    # controls: 400 intervals of 25 ms; the scans at 0.110, 0.530 and 5.013 s split theirs, the one at 1.000 s does not
    assert (st.control_records, st.control_steps, st.split_steps) == (401, 403, 3)
    assert (st.scans_in_file, st.scans_outside, st.scans, st.empty_scans) == (6, 2, 4, 1)
    assert (st.detections, st.detections_outside, st.detections_used) == (8, 2, 6)
    np.testing.assert_allclose(run.step_t[:7], [0.025, 0.05, 0.075, 0.1, 0.11, 0.125, 0.15])
    np.testing.assert_allclose(run.dt[:7], [0.025, 0.025, 0.025, 0.025, 0.01, 0.015, 0.025])
    np.testing.assert_allclose(run.dt.sum(), 10.0)
    assert np.all(run.dt > 0)
    np.testing.assert_allclose(run.step_t[run.scan_step - 1], [0.11, 0.53, 1.0, 5.013])
    # a record holds until the next: the step ending at 0.2 s still has the car at rest, the next moves
    k = int(np.flatnonzero(np.isclose(run.step_t, 0.2))[0])
    np.testing.assert_array_equal(run.u[k], [0.0, 0.0])
    np.testing.assert_array_equal(run.u[k + 1], [SPEED, 0.0])
    # bearings: pi/2 is straight ahead, pi to the left, 0.1 rad far right; every id unknown
    np.testing.assert_allclose(run.scan_z[0], [[10.0, 0.0], [20.0, math.pi / 2], [30.0, 0.1 - math.pi / 2]])
    assert run.scan_z[1].shape == (0, 2) and run.scan_ids[1].shape == (0,)
    assert all(ids.dtype == np.int64 and np.all(ids == -1) for ids in run.scan_ids)
    np.testing.assert_allclose(run.scan_z[2], [[12.0, 2.0 - math.pi / 2]])

    # GPS: the outlier is removed; each other fix inside the controls validates the step 7 ms away
    assert (st.gps_fixes, st.gps_outliers) == (56, 1)
    assert st.gps_outlier_times == pytest.approx([T0 + 5.507])
    # the three fixes before the first step (99.507-99.907 s) and the three after the last validate nothing
    assert st.steps_with_truth == 56 - 1 - 6 and st.steps_with_truth + st.steps_without_truth == st.control_steps
    valid_t = run.step_t[run.valid]
    # the fix at 0.107 s goes to the nearest step: the scan's split step at 0.110 s (3 ms), not 0.100 s (7 ms)
    np.testing.assert_allclose(valid_t[:3], [0.11, 0.3, 0.5])
    assert 5.5 not in np.round(valid_t, 3)  # the outlier's step
    s = int(np.flatnonzero(np.isclose(run.step_t, 2.5))[0])
    assert run.valid[s]
    np.testing.assert_allclose(run.truth[s], [*laser_at(np.array([T0 + 2.507]))[0], 0.0])
    # other steps carry the last valid fix as a placeholder
    np.testing.assert_array_equal(run.truth[s + 1], run.truth[s])
    assert not run.valid[s + 1]

    # start: the first fix after the motion starts (100.2 s): 100.307 s; heading along the first 10 m
    assert st.motion_start_t == pytest.approx(T0 + 0.2)
    assert st.start_fix_t == pytest.approx(T0 + 0.307)
    assert st.start_heading_deg == pytest.approx(30.0, abs=1e-9)
    laser0 = laser_at(np.array([T0 + 0.307]))[0]
    np.testing.assert_allclose(st.start_fix, laser0)
    a, b = SENSOR_OFFSET
    c, s_ = math.cos(HEADING), math.sin(HEADING)
    np.testing.assert_allclose(
        run.world["start_pose"], [laser0[0] - a * c + b * s_, laser0[1] - a * s_ - b * c, HEADING]
    )
    assert run.world["motion_model"] == "ackermann" and run.world["truth_heading"] is False
    np.testing.assert_array_equal(run.world["truth_point"], SENSOR_OFFSET)
    np.testing.assert_array_equal(run.world["sensor_offset"], SENSOR_OFFSET)

    # a shorter import removes the same outliers and starts from the same pose
    short = build_run(data, duration=3.0)
    assert short.stats.gps_outliers == 1 and short.stats.control_steps == 122
    np.testing.assert_array_equal(short.world["start_pose"], run.world["start_pose"])


def test_axle_from_laser_undoes_the_mount():
    pose = axle_from_laser(np.array([1.0, 2.0]), math.radians(90.0))
    # heading north: the laser 3.78 m ahead (north) and 0.5 m left (west) of the axle
    np.testing.assert_allclose(pose, [1.0 + 0.5, 2.0 - 3.78, math.pi / 2], atol=1e-12)


def test_outlier_rule_hampel_within_segments_and_isolated_fixes_against_the_path():
    ct = to_ticks(np.arange(0.0, 12.0, 0.025))
    controls = np.stack([np.full(len(ct), 3.0), np.zeros(len(ct))], axis=1)  # 3 m/s straight along x
    t = np.round(np.arange(0.0, 12.0, 0.2), 3)
    t = t[(t <= 4.0) | (t >= 8.0) | np.isin(t, [5.6, 6.8])]  # a dropout with two fixes alone inside it
    gps = np.stack([3.0 * t, np.zeros(len(t))], axis=1)
    k = {v: int(np.flatnonzero(t == v)[0]) for v in (2.0, 3.0, 4.0, 6.8)}
    gps[k[2.0], 1] += 4.0  # 4 m off sideways: over the 3 m floor
    gps[k[3.0], 0] += 2.5  # 2.5 m: under the floor
    gps[k[4.0], 0] += 4.0  # the last fix before the dropout jumps 4 m towards the far side
    gps[k[6.8], 1] += 10.0  # alone in the dropout, 10 m off the path: 7 m beyond reach of the fix at 8.0 s
    data = VictoriaParkData(ct, controls, np.zeros(0, dtype=np.int64), [], to_ticks(t), gps)
    out, isolated = gps_outliers(data, OutlierRule())
    assert t[isolated].tolist() == [5.6, 6.8]
    assert t[out].tolist() == [2.0, 4.0, 6.8]
    # the Hampel window alone, across the dropout (no segments): the jump towards the far side sits at
    # the window's median and goes unseen, which is why the rule cuts its windows at dropouts
    across, _ = hampel_outliers(gps, 3, 3.0, 3.0)
    assert not across[k[4.0]] and across[k[2.0]]
    assert not gps_outliers(data, OutlierRule(floor=8.0))[0].any()  # an 8 m floor keeps them all
    gps[k[6.8], 1] -= 7.0  # 3 m off the path: within reach of both neighbours, so it stays
    assert t[gps_outliers(data, OutlierRule())[0]].tolist() == [2.0, 4.0]
    with pytest.raises(ValueError):
        OutlierRule(half_window=0)


def test_laser_travel_follows_the_mount_in_a_turn():
    ct = to_ticks(np.arange(0.0, 2.0, 0.025))
    alpha = math.radians(20.0)
    controls = np.stack([np.full(len(ct), 2.0), np.full(len(ct), alpha)], axis=1)
    travel = laser_travel(ct, controls)
    a, b = SENSOR_OFFSET
    vc = 2.0 / (1.0 - math.tan(alpha) * ENCODER_OFFSET / WHEELBASE)
    w = vc * math.tan(alpha) / WHEELBASE
    assert travel[-1] == pytest.approx(math.hypot(vc - w * b, w * a) * 0.025 * (len(ct) - 1))


def test_synthetic_recording_validates_and_reprocesses(synthetic, tmp_path, capsys):
    out = tmp_path / "vp.mcap"
    assert main(["import", "victoria-park", str(synthetic), "--out", str(out), "--outlier-floor", "3"]) == 0
    assert "removed as outliers" in capsys.readouterr().out
    rec = read_recording(out)
    assert rec.topics() == {"world": 1, "truth": 5, "control": 5, "scan": 4, "end": 1}  # 403 steps, 4 scans
    assert sum(steps_in(decode("truth", m.data)) for m in rec.by_topic("truth")) == 403
    assert rec.metadata["import"]["gps_outliers"] == 1 and rec.metadata["import"]["truth_heading"] is False
    world = decode("world", rec.by_topic("world")[0].data)
    assert world["name"] == "victoria_park" and world["encoder_offset"] == 0.76
    cfg = recorded_config(rec)
    assert cfg.scenario.name == "victoria-park" and cfg.scenario.motion_model == "ackermann"
    assert cfg.filter.association == "ml" and cfg.filter.variant == "fastslam1"
    summary = reprocess(
        rec, tmp_path / "re", dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, particles=5))
    )
    assert summary["inputs_complete"] and summary["steps"] == 49 and summary["truth_heading"] is False
    # straight driving, no noise in the data: the filter stays within centimetres of the GPS line
    assert summary["rmse_position_m"] < 0.5
    with_smoother = reprocess(rec, tmp_path / "sm", cfg, smoother=True, record=False)
    sm = with_smoother["smoother"]
    assert sm["online_rmse_position_m"] is not None and sm["online_rmse_heading_deg"] is None  # GPS: no heading


def test_missing_file_and_variables_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_mat(tmp_path / "absent.mat")
    scipy.io.savemat(tmp_path / "other.mat", {"lm": np.zeros((2, 3))})
    with pytest.raises(ValueError, match="timeUt"):
        load_mat(tmp_path / "other.mat")


@pytest.fixture
def victoria_park() -> Path:
    path = default_file()
    if not path.is_file():
        pytest.skip(f"the Victoria Park dataset is not at {path} (set SWARMSLAM_DATA to the data folder)")
    return path


def test_first_minute_of_the_real_file(victoria_park, tmp_path):
    out = tmp_path / "vp60.mcap"
    st = import_victoria_park(victoria_park, out, duration=60.0)
    # the whole file's counts, and the first minute's
    assert (st.scans_in_file, st.detections, st.gps_fixes, st.gps_outliers) == (7249, 52974, 4466, 17)
    assert any(abs(t - 1244.251) < 1e-6 for t in st.gps_outlier_times)  # the gross one, 136 m off
    assert (st.control_records, st.control_steps, st.scans, st.empty_scans) == (2401, 2672, 281, 0)
    assert st.t0 == pytest.approx(21.94) and st.steps_with_truth == 199
    assert st.start_fix_t == pytest.approx(24.77) and 37.0 < st.start_heading_deg < 38.0
    cfg = recorded_config(read_recording(out, topics=()))
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, particles=10))
    summary = reprocess(out, tmp_path / "re", cfg, record=False)
    assert summary["inputs_complete"] and summary["steps"] == 199 and summary["scans"] == 281
    # the first minute, laser point against GPS: the importer's frames and offsets agree with GPS
    assert summary["rmse_position_m"] < 4.0


def test_the_whole_run_stays_with_gps(victoria_park, tmp_path):
    """The whole 26 minutes with the importer's configuration (FastSLAM 1.0, ml association, the
    calibrated preset, misses within 30 m), 20 particles, seed 1: within 5 m of GPS in RMS, no two
    trees within 1 m (2.18 m and 276 trees measured; misses to 75 m gave 11.6 m and 109 trees)."""
    out = tmp_path / "vp.mcap"
    import_victoria_park(victoria_park, out)
    cfg = recorded_config(read_recording(out, topics=()))
    assert cfg.filter.evidence_range_m == 30.0 and cfg.scenario.sensor_yaw_deg == -1.0
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, particles=20), keyframe_every=0)
    summary = reprocess(out, tmp_path / "re", cfg, record=False)
    assert summary["inputs_complete"] and summary["scans"] == 7248
    assert summary["rmse_position_m"] < 5.0, summary["rmse_position_m"]
    assert summary["final_map_labels"] > 200 and summary["duplicate_fraction"] < 0.05


def test_an_adapted_r_stays_above_a_trunks_radius(victoria_park, tmp_path):
    """nf-pso on the first 300 s, 20 particles, seed 6: with R free to fall to 1 mm it did so within
    3 s and the estimate turned by 6.6°, 9.6 m RMS; with the importer's floor at a trunk's radius,
    2.1 m measured (seeds 2, 4, 9: 3.6-7.6 m against 1.8-2.1 m)."""
    out = tmp_path / "vp300.mcap"
    import_victoria_park(victoria_park, out, duration=300.0)
    cfg = recorded_config(read_recording(out, topics=()))
    keep = {f.name: getattr(cfg.filter, f.name) for f in dataclasses.fields(cfg.filter) if f.name not in VARIANT_FIELDS}
    fc = make_filter_config("nf-pso", **{**keep, "particles": 20})
    cfg = dataclasses.replace(cfg, seed=6, filter=fc, keyframe_every=0)
    summary = reprocess(out, tmp_path / "re", cfg, record=False)
    assert summary["inputs_complete"]
    assert summary["rmse_position_m"] < 4.0, summary["rmse_position_m"]
