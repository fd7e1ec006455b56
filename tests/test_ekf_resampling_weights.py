"""EKF update against a hand-computed case and a linear Kalman filter; resampling; log-weights."""

from __future__ import annotations

import numpy as np
import pytest

from swarmslam.common.config import FilterConfig
from swarmslam.services.mapper.ekf import ekf_update
from swarmslam.services.mapper.step import LandmarkMaps
from swarmslam.services.pose_filter import weights as W
from swarmslam.services.pose_filter.likelihood import ScanObservation, scan_loglik
from swarmslam.services.pose_filter.resampling import RESAMPLERS
from swarmslam.services.pose_filter.samplers import gaussian_proposal


def test_ekf_update_hand_computed():
    # landmark straight ahead at 10 m: H = [[1, 0], [0, 0.1]]; S = diag(1.01, 0.0101)
    mean = np.array([[[10.0, 0.0]]])
    cov = np.array([[np.eye(2)]])
    poses = np.zeros((1, 3))
    z = np.array([[10.5, 0.1]])
    r = np.diag([0.01, 0.0001])
    u = ekf_update(mean, cov, poses, z, r)
    np.testing.assert_allclose(u.s[0, 0], np.diag([1.01, 0.0101]), rtol=1e-12)
    np.testing.assert_allclose(u.innovation[0, 0], [0.5, 0.1], rtol=1e-12)
    np.testing.assert_allclose(u.mean[0, 0], [10.0 + 0.5 / 1.01, 0.1 * 0.1 / 0.0101], rtol=1e-12)
    np.testing.assert_allclose(u.cov[0, 0], np.diag([1 - 1 / 1.01, 1 - 0.01 / 0.0101]), rtol=1e-9)


def test_ekf_equals_kalman_filter_when_measurement_is_linear():
    # far landmark, tiny covariance: the range-bearing model is locally linear, so the EKF must
    # agree with the plain Kalman update x + K (z - Hx) built from the same Jacobian
    rng = np.random.default_rng(1)
    mean = np.array([[[50.0, 20.0]]])
    a = rng.normal(size=(2, 2)) * 1e-3
    cov = np.array([[a @ a.T + 1e-6 * np.eye(2)]])
    poses = np.array([[1.0, 2.0, 0.3]])
    r = np.diag([1e-4, 1e-6])
    z = np.array([[np.hypot(49, 18) + 1e-3, np.arctan2(18, 49) - 0.3 + 1e-4]])
    u = ekf_update(mean, cov, poses, z, r)
    from swarmslam.common.models import observe_jacobians

    zp, _, h = observe_jacobians(poses[0], mean[0, 0])
    s = h @ cov[0, 0] @ h.T + r
    k = cov[0, 0] @ h.T @ np.linalg.inv(s)
    np.testing.assert_allclose(u.mean[0, 0], mean[0, 0] + k @ (z[0] - zp), rtol=1e-12)
    np.testing.assert_allclose(u.cov[0, 0], (np.eye(2) - k @ h) @ cov[0, 0], rtol=1e-6, atol=1e-18)


@pytest.mark.parametrize("name", sorted(RESAMPLERS))
def test_resampler_offspring_counts_average_mw(name):
    w = np.array([0.7, 0.3])
    counts = np.zeros(2)
    n = 4000
    for i in range(n):
        anc = RESAMPLERS[name](w, np.random.default_rng(i))
        counts += np.bincount(anc, minlength=2)
        assert np.all(np.diff(anc) >= 0)
    np.testing.assert_allclose(counts / n, 2 * w, atol=0.03)
    w = np.random.default_rng(5).dirichlet(np.ones(10))
    counts = sum(np.bincount(RESAMPLERS[name](w, np.random.default_rng(i)), minlength=10) for i in range(n))
    np.testing.assert_allclose(counts / n, 10 * w, atol=0.1)


def test_log_weights_never_nan_or_all_zero():
    lw = W.normalise(np.array([-1e6, -1e6 - 1, -np.inf, np.nan]))
    assert np.isfinite(lw[:2]).all() and abs(np.exp(lw).sum() - 1) < 1e-12
    lw = W.normalise(np.full(4, -np.inf))
    np.testing.assert_allclose(np.exp(lw), 0.25)
    assert W.neff(np.log(np.array([1.0, 0, 0, 0]) + 1e-300)) == pytest.approx(1.0)


def test_resampled_maps_share_no_memory():
    maps = LandmarkMaps(4)
    maps.add_observed(np.array([7]), np.zeros((4, 3)), np.array([[5.0, 0.1]]), np.diag([0.01, 1e-4]))
    maps.reorder(np.array([0, 0, 2, 2]))
    maps.means[0, 0] += 1.0
    assert maps.means[1, 0, 0] != maps.means[0, 0, 0]
    assert not np.shares_memory(maps.means[0], maps.means[1])


def test_fastslam2_proposal_is_kalman_update_of_pose():
    # one landmark, one particle: the proposal mean and covariance equal a Kalman update of the
    # pose with the measurement, landmark uncertainty folded into the noise
    poses = np.array([[0.0, 0.0, 0.0]])
    pv = np.array([np.diag([0.04, 0.04, 0.001])])
    obs = ScanObservation(
        np.array([[10.2, 0.01]]), np.array([[[10.0, 0.0]]]), np.array([[np.eye(2) * 0.01]]), np.diag([0.01, 1e-4])
    )
    mean, cov = gaussian_proposal(poses, pv, obs)
    from swarmslam.common.models import observe_jacobians

    zp, hv, hf = observe_jacobians(poses[0], obs.mean[0, 0])
    q = hf @ obs.cov[0, 0] @ hf.T + obs.r
    k = pv[0] @ hv.T @ np.linalg.inv(hv @ pv[0] @ hv.T + q)
    np.testing.assert_allclose(mean[0], poses[0] + k @ (obs.z[0] - zp), rtol=1e-10)
    np.testing.assert_allclose(cov[0], (np.eye(3) - k @ hv) @ pv[0], rtol=1e-8, atol=1e-14)
    assert np.isfinite(scan_loglik(mean, obs)).all()
    assert FilterConfig().resample_fraction == 0.75


def test_slot_table_lookups_follow_inserts_in_any_order():
    maps = LandmarkMaps(2)
    rng = np.random.default_rng(7)
    ids = rng.permutation(np.arange(0, 4000, 7))
    for chunk in np.array_split(ids, 40):
        maps.insert(chunk, np.zeros((2, len(chunk), 2)), np.zeros((2, len(chunk), 2, 2)))
    probe = rng.choice(ids, 50)
    assert maps.slots(probe).tolist() == [maps.slot[int(i)] for i in probe]
    known, new = maps.split(np.array([7, 8, 14, 3999, 21]))
    assert known.tolist() == [0, 2, 4] and new.tolist() == [1, 3]
    with pytest.raises(KeyError):
        maps.slots(np.array([8]))
