"""Models: angle wrapping, Jacobians against finite differences, inverse observation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmslam.common.models import (
    ackermann_jacobians,
    ackermann_predict,
    bicycle_jacobians,
    bicycle_predict,
    inverse_observe,
    observe,
    observe_jacobians,
    sensor_jacobian,
    sensor_poses,
    unicycle_jacobians,
    unicycle_predict,
    vehicle_poses,
    wrap,
)


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_stays_in_range_and_preserves_angle(a):
    w = float(wrap(a))
    assert -np.pi <= w <= np.pi
    assert abs(np.sin(w) - np.sin(a)) < 1e-8 and abs(np.cos(w) - np.cos(a)) < 1e-8


def _num_jac(f, x, eps=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        diff = f(x + d) - f(x - d)
        cols.append(diff / (2 * eps))
    return np.stack(cols, axis=-1)


def test_observe_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = rng.normal(size=3)
        lm = pose[:2] + rng.uniform(2, 20, size=2) * rng.choice([-1, 1], size=2)
        zp, hv, hf = observe_jacobians(pose, lm)
        np.testing.assert_allclose(zp, observe(pose, lm))
        np.testing.assert_allclose(hv, _num_jac(lambda p, lm=lm: observe(p, lm), pose), atol=1e-6)
        np.testing.assert_allclose(hf, _num_jac(lambda m, pose=pose: observe(pose, m), lm), atol=1e-6)


def test_motion_jacobians_match_finite_differences():
    pose = np.array([1.0, -2.0, 0.7])
    v, g, wb, dt = 3.0, 0.2, 4.0, 0.025
    gv, gu = bicycle_jacobians(pose, v, g, wb, dt)
    np.testing.assert_allclose(gv, _num_jac(lambda p: bicycle_predict(p, v, g, wb, dt), pose), atol=1e-7)
    np.testing.assert_allclose(gu, _num_jac(lambda u: bicycle_predict(pose, u[0], u[1], wb, dt), [v, g]), atol=1e-7)
    gv, gu = unicycle_jacobians(pose, 0.3, 0.1, 0.015)
    np.testing.assert_allclose(gv, _num_jac(lambda p: unicycle_predict(p, 0.3, 0.1, 0.015), pose), atol=1e-7)
    np.testing.assert_allclose(gu, _num_jac(lambda u: unicycle_predict(pose, u[0], u[1], 0.015), [0.3, 0.1]), atol=1e-7)
    gv, gu = ackermann_jacobians(pose, 3.0, 0.3, 2.83, 0.76, 0.025)
    f = lambda p: ackermann_predict(p, 3.0, 0.3, 2.83, 0.76, 0.025)  # noqa: E731
    np.testing.assert_allclose(gv, _num_jac(f, pose), atol=1e-7)
    g = lambda u: ackermann_predict(pose, u[0], u[1], 2.83, 0.76, 0.025)  # noqa: E731
    np.testing.assert_allclose(gu, _num_jac(g, [3.0, 0.3]), atol=1e-7)


def test_ackermann_centre_speed_and_sensor_mount():
    """The encoder wheel H left of the axle centre turns slower in a left turn: the centre moves at
    v / (1 - tan(α) H / L); a sensor mounted at (a, b) maps back and forth exactly."""
    p = ackermann_predict(np.zeros(3), 2.0, 0.2, 2.83, 0.76, 1.0)
    assert p[0] == pytest.approx(2.0 / (1 - np.tan(0.2) * 0.76 / 2.83))
    poses = np.array([[1.0, 2.0, 0.3], [-4.0, 0.5, -2.9]])
    off = np.array([3.78, 0.5])
    s = sensor_poses(poses, off)
    assert s[0, :2] == pytest.approx(
        [1.0 + 3.78 * np.cos(0.3) - 0.5 * np.sin(0.3), 2.0 + 3.78 * np.sin(0.3) + 0.5 * np.cos(0.3)]
    )
    np.testing.assert_allclose(vehicle_poses(s, off), poses, atol=1e-12)
    j = sensor_jacobian(poses, off)
    np.testing.assert_allclose(j[0], _num_jac(lambda q: sensor_poses(q[None], off)[0], poses[0]), atol=1e-7)
    np.testing.assert_allclose(
        j @ sensor_jacobian(poses, off, inverse=True), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-12
    )


def test_inverse_observe_inverts_observe_and_maps_covariance():
    pose = np.array([3.0, 4.0, 2.5])
    z = np.array([12.0, -0.4])
    r = np.diag([0.01, 1e-4])
    mu, cov = inverse_observe(pose, z, r)
    np.testing.assert_allclose(observe(pose, mu), z, atol=1e-12)
    # the landmark covariance maps back to R through the landmark Jacobian
    _, _, hf = observe_jacobians(pose, mu)
    np.testing.assert_allclose(hf @ cov @ hf.T, r, atol=1e-12)


def test_vectorised_shapes():
    poses = np.zeros((7, 3))
    lm = np.ones((7, 4, 2)) * 5
    zp, hv, hf = observe_jacobians(poses[:, None, :], lm)
    assert zp.shape == (7, 4, 2) and hv.shape == (7, 4, 2, 3) and hf.shape == (7, 4, 2, 2)
    assert bicycle_predict(poses, np.full(7, 3.0), 0.1, 4.0, 0.025).shape == (7, 3)
