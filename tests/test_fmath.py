"""common/fmath.py: portable math equals the C library and hand-written references bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmslam.common import fmath as fm

RNG = np.random.default_rng(7)
X = np.concatenate([RNG.uniform(-50.0, 50.0, 20_000), RNG.normal(0.0, 1e-3, 2_000), [0.0, -0.0, 1e-300, 3.14159]])


@pytest.mark.parametrize(("name", "ref"), [("sin", math.sin), ("cos", math.cos)])
def test_trig_is_the_c_library_bit_for_bit(name, ref):
    got = getattr(fm, name)(X)
    want = np.array([ref(float(x)) for x in X])
    assert got.tobytes() == want.tobytes()


def test_exp_log_atan2_are_the_c_library_bit_for_bit():
    x = RNG.uniform(-700.0, 700.0, 20_000)
    assert fm.exp(x).tobytes() == np.array([math.exp(float(v)) for v in x]).tobytes()
    pos = np.abs(x) + 1e-12
    assert fm.log(pos).tobytes() == np.array([math.log(float(v)) for v in pos]).tobytes()
    y = RNG.normal(size=20_000)
    assert (
        fm.arctan2(y, x).tobytes()
        == np.array([math.atan2(float(a), float(b)) for a, b in zip(y, x, strict=True)]).tobytes()
    )
    assert fm.log(np.array([0.0, -1.0]))[0] == -np.inf and np.isnan(fm.log(np.array([-1.0]))[0])


def test_matmul_sums_in_index_order():
    a = RNG.normal(size=(50, 3, 3))
    b = RNG.normal(size=(50, 3, 2))
    got = fm.matmul(a, b)
    want = np.empty((50, 3, 2))
    for n in range(50):
        for i in range(3):
            for j in range(2):
                s = a[n, i, 0] * b[n, 0, j]
                s = s + a[n, i, 1] * b[n, 1, j]
                s = s + a[n, i, 2] * b[n, 2, j]
                want[n, i, j] = s
    assert got.tobytes() == want.tobytes()
    np.testing.assert_allclose(fm.matvec(a, b[..., 0]), (a @ b[..., :1])[..., 0], rtol=1e-13)
    with pytest.raises(ValueError, match="do not align"):
        fm.matmul(a, b.swapaxes(-1, -2))


def test_weighted_sum_and_dot():
    w = RNG.uniform(size=7)
    x = RNG.normal(size=(7, 4, 2))
    want = w[0] * x[0]
    for m in range(1, 7):
        want = want + w[m] * x[m]
    assert fm.weighted_sum(w, x).tobytes() == want.tobytes()
    s = 0.0
    for a in w:
        s += a * a
    assert fm.dot(w, w) == s


def spd(n: int) -> np.ndarray:
    g = RNG.normal(size=(n, 3, 3))
    return g @ g.swapaxes(-1, -2) + 0.1 * np.eye(3)


def test_cholesky3_and_triangular_solves_match_lapack():
    a = spd(200)
    chol = fm.cholesky3(a)
    np.testing.assert_allclose(chol, np.linalg.cholesky(a), rtol=1e-10, atol=1e-12)
    d = RNG.normal(size=(200, 3))
    np.testing.assert_allclose(fm.solve_lower3(chol, d), np.linalg.solve(chol, d[..., None])[..., 0], rtol=1e-9)
    np.testing.assert_allclose(fm.inv_lower3(chol), np.linalg.inv(chol), rtol=1e-9, atol=1e-12)


def test_cholesky3_refuses_what_is_not_positive_definite():
    a = spd(3)
    a[1] = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        fm.cholesky3(a)
    loose = fm.cholesky3(a, strict=False)
    assert np.isnan(loose[1, 1, 1]) and np.isfinite(loose[0]).all()


def test_cholesky2_of_diagonal_and_singular():
    assert fm.cholesky2(np.diag([4.0, 9.0])).tolist() == [[2.0, 0.0], [0.0, 3.0]]
    assert fm.cholesky2(np.zeros((2, 2))).tolist() == [[0.0, 0.0], [0.0, 0.0]]
    with pytest.raises(np.linalg.LinAlgError):
        fm.cholesky2(np.diag([1.0, -1.0]))


def test_elementwise_functions_take_what_a_ufunc_takes():
    """Scalars give NumPy scalars, lists and strided views work, arctan2 broadcasts; values as math's."""
    assert type(fm.sin(2.0)) is np.float64 and fm.sin(2.0) == math.sin(2.0)
    assert fm.cos([0.5, 1.5]).tolist() == [math.cos(0.5), math.cos(1.5)]
    grid = RNG.normal(size=(4, 6))
    view = grid[:, ::2]  # not contiguous
    assert fm.exp(view).tolist() == [[math.exp(v) for v in row] for row in view.tolist()]
    both = fm.arctan2(np.ones((3, 1)), np.arange(1.0, 5.0))
    assert both.shape == (3, 4) and both[2].tolist() == [math.atan2(1.0, b) for b in (1.0, 2.0, 3.0, 4.0)]
