"""The compiled kernels against the numpy formulas they replace (models.py), on random inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from swarmslam.common import kernels as K
from swarmslam.common.models import ackermann_predict, bicycle_predict, unicycle_predict, wrap, wrap_scalar

EDGES = [0.0, -0.0, np.pi, -np.pi, 2 * np.pi, -2 * np.pi, 3 * np.pi, 1e-300, -1e-300, np.nan, np.inf, -np.inf]


def test_wrap_kernel_and_scalar_equal_numpy_wrap_bit_for_bit():
    rng = np.random.default_rng(0)
    near = [np.nextafter(x, s) for x in (np.pi, -np.pi, 2 * np.pi, -2 * np.pi) for s in (-10.0, 10.0)]
    a = np.concatenate([rng.normal(0, 20, 20000), rng.normal(0, 3, 20000), EDGES, near])
    with np.errstate(invalid="ignore"):
        want = wrap(a).view(np.int64)
    assert np.array_equal(np.array([K.wrap1(float(x)) for x in a]).view(np.int64), want)
    finite = np.isfinite(a)
    assert np.array_equal(np.array([wrap_scalar(float(x)) for x in a[finite]]).view(np.int64), want[finite])


@njit(cache=False)
def _sincos_all(xs: np.ndarray) -> np.ndarray:
    out = np.empty((xs.shape[0], 2))
    for i in range(xs.shape[0]):
        out[i, 0], out[i, 1] = K.sincos(xs[i])
    return out


def _ulps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    return np.abs(got - want) / np.spacing(np.abs(want))


def test_sincos_is_within_one_ulp_of_the_c_library_where_headings_live():
    """Headings and heading plus steer lie in (-4 pi, 4 pi): there within 1 ulp of the C library's
    sin and cos (which are within 1 ulp of the exact values); up to the reduction limit within 2."""
    rng = np.random.default_rng(7)
    k = np.arange(-8, 9) * (np.pi / 2)
    near = np.concatenate([np.nextafter(k, np.inf), k, np.nextafter(k, -np.inf)])
    for bound, tol in ((4 * np.pi, 1.0), (1e6, 2.0)):
        xs = np.concatenate([rng.uniform(-bound, bound, 400_000), near, rng.uniform(-1e-7, 1e-7, 1000)])
        got = _sincos_all(xs)
        want_s = np.array([math.sin(x) for x in xs])
        want_c = np.array([math.cos(x) for x in xs])
        assert _ulps(got[:, 0], want_s).max() <= tol and _ulps(got[:, 1], want_c).max() <= tol, bound


def test_sincos_many_equals_sincos_bit_for_bit():
    """The vectorised loop and the scalar function give the same bits, edges included."""
    rng = np.random.default_rng(8)
    xs = np.concatenate([rng.uniform(-20, 20, 10_001), [0.0, -0.0, 1e-300, np.inf, -np.inf, np.nan, 2e6, -1e-9]])
    s, c = np.empty(len(xs)), np.empty(len(xs))
    K.sincos_many(xs, s, c)
    want = _sincos_all(xs)
    assert np.array_equal(s.view(np.int64), want[:, 0].view(np.int64))
    assert np.array_equal(c.view(np.int64), want[:, 1].view(np.int64))


def test_sincos_edges():
    """Signed zero kept, tiny arguments exact, NaN for infinities and NaN, the C library past the
    reduction limit."""
    xs = np.array([0.0, -0.0, 1e-300, -1e-300, 2.0**-28, np.inf, -np.inf, np.nan, 2e6, -3e7])
    got = _sincos_all(xs)
    assert np.array_equal(got[:5, 0].view(np.int64), xs[:5].view(np.int64)) and np.all(got[:5, 1] == 1.0)
    assert np.all(np.isnan(got[5:8]))
    assert [tuple(r) for r in got[8:]] == [(math.sin(x), math.cos(x)) for x in xs[8:]]


@pytest.mark.parametrize("model", [0, 1, 2])
def test_predict_kernels_match_the_numpy_motion_models(model):
    rng = np.random.default_rng(1)
    poses = rng.normal(0, 5, (200, 3))
    poses[:, 2] = wrap(poses[:, 2])
    normals = rng.standard_normal((200, 2))
    chol = np.linalg.cholesky(np.array([[0.09, 0.01], [0.01, 0.0027]]))
    u = np.array([3.0, 0.2])
    noisy = u + normals @ chol.T
    if model == 0:
        want = bicycle_predict(poses, noisy[:, 0], noisy[:, 1], 4.0, 0.025)
    elif model == 1:
        want = unicycle_predict(poses, noisy[:, 0], noisy[:, 1], 0.025)
    else:
        want = ackermann_predict(poses, noisy[:, 0], noisy[:, 1], 4.0, 0.76, 0.025)
    got = K.predict_noisy(poses, u[0], u[1], normals, chol, model, 4.0, 0.025, 0.76)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_pose_moments_match_the_weighted_circular_mean_and_covariance():
    rng = np.random.default_rng(2)
    poses = np.column_stack([rng.normal(3, 1, 500), rng.normal(-2, 2, 500), wrap(rng.normal(3.1, 0.2, 500))])
    w = rng.random(500)
    w /= w.sum()
    mean, cov = K.pose_moments(poses, w)
    want = np.array([w @ poses[:, 0], w @ poses[:, 1], np.arctan2(w @ np.sin(poses[:, 2]), w @ np.cos(poses[:, 2]))])
    d = poses - want
    d[:, 2] = wrap(d[:, 2])  # headings straddle ±pi: deviations must be wrapped about the mean
    np.testing.assert_allclose(mean, want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cov, (d * w[:, None]).T @ d, rtol=1e-10, atol=1e-14)
    assert np.array_equal(cov, cov.T)


@pytest.mark.parametrize("model", ["bicycle", "unicycle", "ackermann"])
def test_covariance_prediction_matches_the_numpy_jacobians(model):
    from swarmslam.common.models import MotionModel

    rng = np.random.default_rng(3)
    mm = MotionModel(model, 4.0, 0.76 if model == "ackermann" else 0.0)
    poses = rng.normal(0, 5, (50, 3))
    a = rng.normal(size=(50, 3, 3))
    pv = a @ np.swapaxes(a, -1, -2) * 1e-3
    q = np.array([[0.09, 0.0], [0.0, 0.0027]])
    gv, gu = mm.jacobians(poses, 3.0, 0.2, 0.025)
    want = gv @ pv @ np.swapaxes(gv, -1, -2) + gu @ q @ np.swapaxes(gu, -1, -2)
    got_poses, got_pv = K.predict_with_covariance(poses, pv, 3.0, 0.2, q, mm.code, 4.0, 0.025, mm.encoder_offset)
    np.testing.assert_allclose(got_pv, want, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got_poses, mm.predict(poses, 3.0, 0.2, 0.025), rtol=0, atol=1e-12)


def test_mixture_moments_match_the_einsum_formula():
    rng = np.random.default_rng(4)
    mu = rng.normal(size=(300, 7, 2))
    a = rng.normal(size=(300, 7, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2)
    w = rng.random(300)
    w /= w.sum()
    mean, c = K.mixture_moments(mu, cov, w)
    want = np.einsum("m,mkd->kd", w, mu)
    d = mu - want
    np.testing.assert_allclose(mean, want, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(
        c, np.einsum("m,mkij->kij", w, cov) + np.einsum("m,mki,mkj->kij", w, d, d), rtol=1e-12, atol=1e-14
    )


def test_lazy_resampling_gives_exactly_the_eager_copies():
    """LandmarkMaps applies resamplings when a landmark is next touched: same values as copying at once."""
    from swarmslam.services.mapper import step

    rng = np.random.default_rng(5)
    m, n = 20, 12
    lazy = step.LandmarkMaps(m)
    means = rng.normal(size=(m, n, 2))
    a = rng.normal(size=(m, n, 2, 2))
    covs = a @ np.swapaxes(a, -1, -2)
    lazy.insert(np.arange(n), means, covs)
    eager_m, eager_c = means.copy(), covs.copy()
    for scan in range(200):
        anc = np.sort(rng.integers(0, m, m))
        lazy.reorder(anc)
        eager_m, eager_c = eager_m[anc], eager_c[anc]
        touched = rng.choice(n, size=rng.integers(0, 4), replace=False)
        if len(touched):
            got_m, got_c = lazy.gather(touched)
            assert np.array_equal(got_m, eager_m[:, touched]) and np.array_equal(got_c, eager_c[:, touched])
        if scan % 17 == 0:  # a new landmark joins mid-history
            mu, c = rng.normal(size=(m, 1, 2)), np.broadcast_to(np.eye(2), (m, 1, 2, 2))
            lazy.insert(np.array([100 + scan]), mu, c)
            eager_m, eager_c = np.concatenate([eager_m, mu], 1), np.concatenate([eager_c, c], 1)
    assert np.array_equal(lazy.means[:, : lazy.size], eager_m) and np.array_equal(lazy.covs[:, : lazy.size], eager_c)
