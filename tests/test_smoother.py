"""The factor-graph smoother: a hand-checkable graph, the odometry covariance, determinism, accuracy
against FastSLAM 1.0, and the pipeline with ``run --smoother`` over Zenoh."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import time

import gtsam
import numpy as np
import psutil
import pytest

from swarmslam.common import codec, messages
from swarmslam.common.cli.options import filter_config
from swarmslam.common.config import RunConfig, Scenario, load_scenario
from swarmslam.common.models import MotionModel, observe, sensor_poses, wrap
from swarmslam.common.recording import read_recording
from swarmslam.common.studies import experiment as E
from swarmslam.common.studies.report import build_report
from swarmslam.common.tools.offline import run_offline
from swarmslam.common.tools.replay import diff_recordings, record_offline_run, reprocess
from swarmslam.services.smoother.node import huber_of
from swarmslam.services.smoother.step import BATCH, HUBER_K, ISAM2, Odometry, Smoother
from tests.conftest import short_config
from tests.test_pipeline import swarmslam
from tests.waiting import wait_for_data, wait_until

TINY = Scenario(sigma_v=1e-4, sigma_steer_deg=1e-4, sigma_r=1e-4, sigma_b_deg=1e-4)


@pytest.mark.parametrize("offset", [None, (3.78, 0.5)])
@pytest.mark.parametrize("final", [ISAM2, BATCH])
def test_three_poses_and_one_landmark_with_tiny_noise_recover_the_truth(final, offset):
    """Exact controls and measurements: the truth is a zero-residual solution, which the smoother must find;
    also with the sensor mounted off the pose (Victoria Park's laser, 3.78 m ahead and 0.5 m left)."""
    motion = MotionModel("unicycle")
    start = np.array([1.0, -2.0, 0.3])
    landmark = np.array([6.0, 3.0])
    mount = None if offset is None else np.array(offset)
    sm = Smoother(filter_config("isam2"), TINY, start, motion, final=final, sensor_offset=mount)
    pose = start[None, :]
    truth = []
    for _ in range(3):
        for _ in range(10):  # one interval: 10 controls of 1 m/s, 0.2 rad/s for 0.1 s
            sm.predict(np.array([1.0, 0.2]), 0.1)
            pose = motion.predict(pose, 1.0, 0.2, 0.1)
        truth.append(pose[0].copy())
        z = observe(sensor_poses(pose[0], mount), landmark[None, :])
        res = sm.update(np.array([7]), z)
        assert np.max(np.abs(res.pose[:2] - pose[0, :2])) < 1e-6 and abs(wrap(res.pose[2] - pose[0, 2])) < 1e-6
    f = sm.finish()
    assert f.path.shape == (3, 3) and f.ids.tolist() == [7]
    np.testing.assert_allclose(f.path[:, :2], np.array(truth)[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap(f.path[:, 2] - np.array(truth)[:, 2]), 0.0, atol=1e-6)
    np.testing.assert_allclose(f.means[0], landmark, atol=1e-6)
    assert f.chi2 < 1e-6 and f.dof == 3 + 3 * 3 + 2 * 3 - 3 * 4 - 2


def test_the_sensor_mount_leaves_the_vehicles_odometry_covariance_unchanged():
    """Odometry only (no observations): the vehicle's online pose and marginal covariance must not depend
    on where the sensor is mounted, since the graph on sensor poses is the same one moved by M."""
    motion = MotionModel("bicycle", 2.83)
    sc = load_scenario("bailey")
    out = []
    for mount in (None, np.array([3.78, 0.5])):
        sm = Smoother(filter_config("isam2"), sc, np.array([1.0, 2.0, 0.4]), motion, sensor_offset=mount)
        for _ in range(5):
            for _ in range(8):
                sm.predict(np.array([3.0, 0.1]), 0.025)
            res = sm.update(np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
        out.append(res)
    np.testing.assert_allclose(out[1].pose, out[0].pose, atol=1e-9)
    np.testing.assert_allclose(out[1].cov, out[0].cov, rtol=1e-5, atol=1e-12)


def straight_run_with_one_outlier(huber: float | None, outlier: float) -> tuple[float, float]:
    """12 scans along a straight line past 4 landmarks (σr 0.1 m, σb 1°, seed 5), one range of scan 6 made
    ``outlier`` m long: the batch fit's RMS position error over the scans and its largest landmark error."""
    sc = Scenario(sigma_v=0.05, sigma_steer_deg=1.0, sigma_r=0.1, sigma_b_deg=1.0)
    rng = np.random.default_rng(5)
    motion = MotionModel("unicycle")
    lms = np.array([[5.0, 4.0], [10.0, -3.0], [15.0, 5.0], [20.0, -2.0]])
    sm = Smoother(filter_config("batch"), sc, np.zeros(3), motion, final=BATCH, huber=huber)
    pose = np.zeros((1, 3))
    truth = []
    for k in range(12):
        for _ in range(10):
            sm.predict(np.array([2.0, 0.0]), 0.1)
            pose = motion.predict(pose, 2.0, 0.0, 0.1)
        truth.append(pose[0].copy())
        z = observe(pose[0], lms) + rng.standard_normal((4, 2)) * [0.1, math.radians(1.0)]
        if k == 6:
            z[1, 0] += outlier
        sm.update(np.arange(4), z)
    f = sm.finish()
    d = f.path[:, :2] - np.array(truth)[:, :2]
    return math.sqrt(float(np.mean(np.sum(d * d, axis=1)))), float(np.max(np.abs(f.means - lms)))


def test_huber_factors_hold_the_fit_against_one_gross_outlier():
    """Measured: without the outlier both fits are at 0.043 m (path) and 0.077 m (map); with a 5 m outlier
    the Huber fit stays at 0.040 m and 0.073 m, the Gaussian one moves to 0.13 m and 0.28 m."""
    clean_path, clean_map = straight_run_with_one_outlier(HUBER_K, 0.0)
    assert clean_path < 0.05 and clean_map < 0.1
    path, lm = straight_run_with_one_outlier(HUBER_K, 5.0)
    assert path < 0.05 and lm < 0.1
    gauss_path, gauss_lm = straight_run_with_one_outlier(None, 5.0)
    assert gauss_path > 2 * path and gauss_lm > 2 * lm


def test_the_range_bearing_factors_are_robust_only_for_sources_without_a_simulator():
    """A world with ``r_true`` (the simulator's) gets Gaussian factors; an imported one (none) Huber's."""
    assert huber_of({"r_true": np.eye(2)}) is None
    assert huber_of({}) == HUBER_K


def test_odometry_covariance_matches_monte_carlo():
    """The first-order covariance of 8 bicycle steps (Bailey's noise) against 40,000 noisy draws, seed 7:
    each variance within 5 % and each correlation within 0.02; in GTSAM's tangent space as well."""
    sc = load_scenario("bailey")
    q = sc.q_filter()
    motion = MotionModel("bicycle", 4.0)
    u, dt, steps = np.array([3.0, 0.2]), 0.025, 8
    odo = Odometry(motion)
    for _ in range(steps):
        odo.add(float(u[0]), float(u[1]), q, dt)
    rng = np.random.default_rng(7)
    n = 40_000
    poses = np.zeros((n, 3))
    for _ in range(steps):
        noise = rng.standard_normal((n, 2)) * np.sqrt(np.diag(q))
        poses = motion.predict(poses, u[0] + noise[:, 0], u[1] + noise[:, 1], dt)
    mc = np.cov(poses.T)
    first = odo.cov[0]

    def compare(a: np.ndarray, b: np.ndarray) -> None:
        np.testing.assert_allclose(np.diag(a), np.diag(b), rtol=0.05)
        ca = a / np.sqrt(np.outer(np.diag(a), np.diag(a)))
        cb = b / np.sqrt(np.outer(np.diag(b), np.diag(b)))
        np.testing.assert_allclose(ca, cb, atol=0.02)

    compare(first, mc)
    np.testing.assert_allclose(poses.mean(axis=0), odo.pose[0], atol=3e-3)
    measured = odo.relative()
    local = np.array([gtsam.Pose2.Logmap(measured.between(gtsam.Pose2(*p))) for p in poses.tolist()])
    compare(odo.factor_covariance(), np.cov(local.T))


def smoother_bytes(cfg: RunConfig, smoother: bool = False) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    run_offline(cfg, sink=lambda s, t, m: out.setdefault(t, []).append(codec.pack(m)), smoother=smoother)
    return out


@pytest.mark.parametrize("variant", ["isam2", "batch"])
def test_the_smoother_alone_gives_the_same_bytes_twice(small_world, variant):
    cfg = dataclasses.replace(short_config(small_world, seed=2), filter=filter_config(variant))
    a, b = smoother_bytes(cfg), smoother_bytes(cfg)
    assert a == b
    assert len(a["smoother_pose"]) == len(a["metrics"]) == 217
    assert len(a["smoother_path"]) == len(a["smoother_map"]) == 1 and len(a["summary"]) == 1
    assert "pose" not in a and "particles" not in a


def test_reprocess_with_the_smoother_beside_the_filter_reproduces_every_byte(small_world, tmp_path):
    cfg = short_config(small_world, particles=5, seed=3)
    rec = record_offline_run(cfg, tmp_path / "a", smoother=True)
    summary = reprocess(rec, tmp_path / "b")
    result = diff_recordings(rec, tmp_path / "b" / "run.mcap")
    assert result.identical, result.describe()
    assert set(messages.SMOOTHER_TOPICS) <= set(result.channels)
    assert summary["smoother"]["final"] == BATCH and summary["smoother"]["scans_scored"] == 217


def test_the_smoothers_messages_are_chunked(small_world):
    """More scans than a chunk holds: the path comes in chunks of at most SMOOTHER_CHUNK poses."""
    cfg = dataclasses.replace(short_config(small_world, seed=1, loops=5), filter=filter_config("isam2"))
    out = smoother_bytes(cfg)
    chunks = [codec.unpack(b) for b in out["smoother_path"]]
    assert [c["chunk"] for c in chunks] == list(range(len(chunks))) and len(chunks) == 2
    assert all(len(c["poses"]) <= messages.SMOOTHER_CHUNK for c in chunks)
    assert np.concatenate([c["scans"] for c in chunks]).tolist() == list(range(len(out["smoother_pose"])))


def scan_rms(cfg: RunConfig) -> tuple[float, dict]:
    """FastSLAM's RMS position error at the scan times (from its metrics), and its summary."""
    errs: list[float] = []

    def sink(service: str, topic: str, msg: dict) -> None:
        if topic == "metrics" and msg["pos_err"] is not None:
            errs.append(msg["pos_err"])

    s = run_offline(cfg, sink=sink)
    return math.sqrt(float(np.mean(np.square(errs)))), s


def test_isam2_online_beats_fastslam1_on_the_small_world(small_world):
    """Seed 1, 1 lap, FastSLAM 1.0 with 100 particles: measured 0.384 m (iSAM2 online) against 0.541 m at the
    scans (0.543 m over all steps). Not a law: on seed 2 FastSLAM 1.0 gives 0.177 m and iSAM2 0.183 m
    (docs/results/smoother.md)."""
    fs1, fs1_summary = scan_rms(short_config(small_world, particles=100, seed=1))
    s = run_offline(dataclasses.replace(short_config(small_world, seed=1), filter=filter_config("isam2")))
    assert s["rmse_position_m"] == s["smoother"]["online_rmse_position_m"]
    assert s["rmse_position_m"] < fs1 and s["rmse_position_m"] < fs1_summary["rmse_position_m"]
    assert 0.8 < s["smoother"]["chi2_per_dof"] < 1.2


def test_its_own_association_finds_the_known_one_without_clutter(small_world):
    """--association ml on the small world (seed 2, no clutter): the 9 landmarks, and the known-association
    figures to 1e-7 m (measured: 0.1828 m online, 0.2060 m smoothed; they differ only in the labels' order)."""
    figures = []
    for assoc in ("known", "ml"):
        cfg = dataclasses.replace(short_config(small_world, seed=2), filter=filter_config("batch", association=assoc))
        figures.append(run_offline(cfg)["smoother"])
    known, ml = figures
    assert ml["landmarks_mapped"] == known["landmarks_mapped"] == 9
    for k in ("online_rmse_position_m", "smoothed_rmse_position_m", "map_rmse_m"):
        assert abs(ml[k] - known[k]) < 1e-7, k


def test_a_simulated_sensor_mount_keeps_the_fit_consistent(small_world):
    """The simulator's laser 3.78 m ahead and 0.5 m left (seed 1, batch): measured χ²/dof 1.06 and 0.373 m
    online, 0.382 m smoothed, against 1.05, 0.384 m and 0.367 m with the sensor at the pose."""
    cfg = short_config(small_world, seed=1)
    scenario = dataclasses.replace(cfg.scenario, sensor_ahead=3.78, sensor_left=0.5)
    s = run_offline(dataclasses.replace(cfg, scenario=scenario, filter=filter_config("batch")))["smoother"]
    assert 0.8 < s["chi2_per_dof"] < 1.2
    assert s["online_rmse_position_m"] < 0.45 and s["smoothed_rmse_position_m"] < 0.45


def test_the_report_gives_the_smoother_a_row_and_the_filters_ratios(tmp_path):
    specs = E.make_specs(["bailey"], ["fastslam1", "isam2", "batch"], [5, 10], runs=2)
    assert sorted((s.variant, s.particles) for s in specs if s.seed == 1) == [
        ("batch", 0),
        ("fastslam1", 5),
        ("fastslam1", 10),
        ("isam2", 0),
    ]  # the smoother runs once per seed, whatever the particle counts
    specs = [s for s in specs if s.particles != 10]
    E.run_experiment(specs, tmp_path, world="small", loops=1, workers=0, progress=False)
    section = build_report(tmp_path).path.read_text().split("## Against the factor-graph smoother")[1]
    section = section.split("\n## ")[0]
    rows = {(r["variant"], r["particles"], r["seed"]): r["rmse_position_m"] for r in E.load_rows(tmp_path)}
    online = [rows[("isam2", 0, s)] for s in (1, 2)]
    assert f"| `bailey` | iSAM2 online | 2 | {float(np.median(online)):.2f} [" in section
    ratio = np.median([rows[("fastslam1", 5, s)] / rows[("isam2", 0, s)] for s in (1, 2)])
    batch = np.median([rows[("fastslam1", 5, s)] / rows[("batch", 0, s)] for s in (1, 2)])
    assert "| `bailey` | fastslam1 | 5 | " in section and f"| {ratio:.2f} (2) | {batch:.2f} (2) |" in section


SHORT_WORLD = {
    "description": "a short loop for the smoother's pipeline test",
    "landmarks": [[10, -6], [25, -5], [32, 8], [18, 20], [2, 12]],
    "waypoints": [[25, 0], [28, 14], [8, 14]],  # 828 steps, 103 scans
}


@pytest.mark.zenoh
def test_run_with_the_smoother_over_zenoh_matches_offline(tmp_path):
    world = tmp_path / "short.json"
    world.write_text(json.dumps(SHORT_WORLD))
    out = tmp_path / "run"
    args = ["--world", str(world), "--loops", "1", "--particles", "5", "--seed", "2"]
    p = swarmslam("run", *args, "--smoother", "--out", str(out), "--quiet", "--run", "smtest")
    text, _ = p.communicate(timeout=120)
    assert p.returncode == 0, text
    s = json.loads((out / "summary.json").read_text())
    assert s["messages_lost"] == 0 and s["messages_rejected"] == 0
    assert s["smoother"]["scans_scored"] == s["scans"] > 0
    rec = read_recording(out / "run.mcap")
    topics = rec.topics()
    assert topics["smoother_pose"] == topics["scan"] and topics["smoother_map"] == 1
    offline = smoother_bytes(short_config(world, particles=5, seed=2), smoother=True)
    for t in (*messages.SMOOTHER_TOPICS, "summary"):
        assert [m.data for m in rec.by_topic(t)] == offline[t], t


def smoother_process(parent: int, timeout: float = 60.0) -> psutil.Process:
    """The ``swarmslam smoother`` process among the descendants of ``parent``, once it has started."""
    found: list[psutil.Process] = []

    def look() -> bool:
        for c in psutil.Process(parent).children(recursive=True):
            with contextlib.suppress(psutil.Error):
                argv = c.cmdline()
                if len(argv) > 3 and argv[2].startswith("swarmslam.") and argv[3] == "smoother":
                    found.append(c)
        return bool(found)

    wait_until(look, timeout, "the smoother's process")
    return found[0]


@pytest.mark.zenoh
def test_a_killed_smoother_stops_the_run_and_is_named(tmp_path):
    out = tmp_path / "run"
    p = swarmslam("run", "--rate", "4", "--particles", "5", "--smoother", "--out", str(out), "--quiet", "--run", "kst")
    try:
        smoother = smoother_process(p.pid)
        wait_for_data(out, 150_000)  # mid-run, whatever the start-up took on a loaded machine
        os.kill(smoother.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        text, _ = p.communicate(timeout=30)
        stopped = time.monotonic() - t_kill
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode != 0
    assert "run failed: smoother " in text, text  # its token's loss or its exit code, whichever comes first
    assert stopped < 2.0, f"took {stopped:.2f} s to stop"
    assert read_recording(out / "run.mcap").topics().get("smoother_pose", 0) > 5
