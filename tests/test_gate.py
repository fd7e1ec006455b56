"""The χ² measurement gate (pose filter and mapper decide alike) and odometry noise per unit time."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.stats import chi2

from swarmslam.common.config import Scenario, load_scenario, make_filter_config
from swarmslam.common.models import MotionModel, gate_threshold, inv2, mahalanobis2, observe_jacobians
from swarmslam.services.mapper.ekf import ekf_update
from swarmslam.services.mapper.step import gate_counts
from swarmslam.services.pose_filter.likelihood import ScanObservation, innovations, scan_fitness, scan_loglik
from swarmslam.services.pose_filter.samplers import gaussian_proposal
from swarmslam.services.pose_filter.step import PoseFilter


def _scan(m: int = 30, k: int = 4, seed: int = 0) -> tuple[np.ndarray, ScanObservation]:
    """Particles around the origin, k landmarks, and a scan whose last range is 0.6 m short (an outlier)."""
    rng = np.random.default_rng(seed)
    poses = rng.normal(0.0, [0.05, 0.05, 0.03], size=(m, 3))
    lm = np.array([[3.0, 0.5], [2.0, -1.0], [4.0, 1.5], [3.5, -0.5]])[:k]
    mean = lm[None] + rng.normal(0.0, 0.02, size=(m, k, 2))
    cov = np.broadcast_to(np.diag([4e-4, 4e-4]), (m, k, 2, 2)).copy()
    r = np.diag([0.1**2, 0.02**2])
    zp, _, _ = observe_jacobians(np.zeros(3), lm)
    z = zp + rng.normal(0.0, [0.1, 0.02], size=(k, 2))
    z[-1, 0] -= 0.6
    return poses, ScanObservation(z, mean, cov, r)


def test_gate_threshold_is_the_chi2_quantile_with_two_degrees_of_freedom():
    assert gate_threshold(None) is None
    for p in (0.9, 0.99, 0.999):
        assert abs(gate_threshold(p) - chi2.ppf(p, 2)) < 1e-9


def test_pose_filter_caps_exactly_the_pairs_the_mapper_does_not_fuse():
    poses, obs = _scan()
    gate = gate_threshold(0.999)
    v, s, _, _ = innovations(poses, obs)
    s_inv, det = inv2(s)
    d2 = mahalanobis2(v, s_inv)  # (M, K)
    upd = ekf_update(obs.mean, obs.cov, poses, obs.z, obs.r, gate)
    np.testing.assert_array_equal(upd.fused, d2 <= gate)
    assert not upd.fused[:, -1].any() and upd.fused[:, :-1].all()  # the short range is gated by every particle
    # pose filter: each gated term scores the density at the gate's edge, the others in full
    terms = -0.5 * np.minimum(d2, gate) - np.log(2.0 * np.pi) - 0.5 * np.log(det)
    np.testing.assert_allclose(scan_loglik(poses, dataclasses.replace(obs, gate=gate)), terms.sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(scan_fitness(poses, dataclasses.replace(obs, gate=gate)), np.minimum(d2, gate).sum(1))
    # mapper: gated pairs keep their prior, fused pairs equal the ungated update bit for bit
    plain = ekf_update(obs.mean, obs.cov, poses, obs.z, obs.r)
    assert plain.fused is None
    np.testing.assert_array_equal(upd.mean[:, -1], obs.mean[:, -1])
    np.testing.assert_array_equal(upd.cov[:, -1], obs.cov[:, -1])
    np.testing.assert_array_equal(upd.mean[:, :-1], plain.mean[:, :-1])
    np.testing.assert_array_equal(upd.cov[:, :-1], plain.cov[:, :-1])
    assert gate_counts(upd, np.full(len(poses), 1.0 / len(poses))) == {"gated": 1, "gated_pairs": len(poses)}


def test_without_a_gate_the_likelihood_is_the_plain_sum():
    poses, obs = _scan()
    v, s, _, _ = innovations(poses, obs)
    s_inv, det = inv2(s)
    plain = (-0.5 * mahalanobis2(v, s_inv) - np.log(2.0 * np.pi) - 0.5 * np.log(det)).sum(axis=-1)
    # the compiled kernel sums in its own order: equal to round-off
    np.testing.assert_allclose(scan_loglik(poses, obs), plain, rtol=1e-13, atol=1e-12)


def test_fastslam2_proposal_ignores_a_gated_measurement():
    poses, obs = _scan(k=4)
    pv = np.broadcast_to(np.diag([1e-4, 1e-4, 1e-4]), (len(poses), 3, 3)).copy()
    gate = gate_threshold(0.999)
    mean_g, cov_g = gaussian_proposal(poses, pv, dataclasses.replace(obs, gate=gate))
    without = ScanObservation(obs.z[:3], obs.mean[:, :3], obs.cov[:, :3], obs.r)
    mean_3, cov_3 = gaussian_proposal(poses, pv, without)
    np.testing.assert_allclose(mean_g, mean_3, atol=1e-12)
    np.testing.assert_allclose(cov_g, cov_3, atol=1e-15)


def _filter(sc: Scenario, sampler: str = "prior", m: int = 4000) -> PoseFilter:
    fc = make_filter_config("fastslam1" if sampler == "prior" else "fastslam2", particles=m)
    return PoseFilter(fc, sc, 7, np.zeros(3), MotionModel("unicycle"))


def test_noise_per_unit_time_does_not_depend_on_the_control_rate():
    sc = load_scenario("utias")
    sd, sh = sc.sigma_displacement, np.deg2rad(sc.sigma_turn_deg)
    fine, coarse = _filter(sc), _filter(sc)
    for _ in range(100):
        fine.predict(np.array([0.2, 0.1]), 0.01)
    coarse.predict(np.array([0.2, 0.1]), 1.0)
    for pf in (fine, coarse):  # heading spread sigma_turn·√(1 s); along-track spread sigma_displacement·√(1 s)
        assert abs(np.std(pf.poses[:, 2]) / sh - 1.0) < 0.06
        assert abs(np.std(pf.poses[:, 0]) / sd - 1.0) < 0.06
    cov = _filter(sc, sampler="fastslam2", m=1)
    for _ in range(100):
        cov.predict(np.array([0.2, 0.0]), 0.01)
    assert abs(cov.pv[0, 2, 2] - sh**2 * 1.0) < 1e-12
    assert abs(cov.pv[0, 0, 0] - sd**2 * 1.0) < 1e-12


def test_a_robot_told_to_stand_still_does_not_drift_and_speed_is_scaled():
    sc = load_scenario("utias")
    pf = _filter(sc, m=50)
    for _ in range(10):
        pf.predict(np.zeros(2), 0.5)
    np.testing.assert_array_equal(pf.poses, np.zeros((50, 3)))
    still = dataclasses.replace(sc, sigma_displacement=0.0, sigma_turn_deg=0.0)
    pf = _filter(still, m=1)
    pf.predict(np.array([1.0, 0.0]), 2.0)
    np.testing.assert_allclose(pf.poses[0], [2.0 * sc.speed_scale, 0.0, 0.0])
