"""Portable float math for the output path: the same bits on every x86-64-v3 CPU.

NumPy and OpenBLAS choose their code by CPU at run time. OpenBLAS's kernel families (Haswell,
SkylakeX, ...) sum matrix products in different orders, and NumPy's float64 ``sin``, ``exp``,
``arctan2``... take SVML code on CPUs with AVX-512 and the C library's elsewhere; either way the
last bits of a result depend on the machine. Everything that ends in a recorded number therefore
goes through this module instead (docs/architecture.md, "Determinism"):

- elementwise transcendentals are compiled loops that call the C library (glibc picks one variant
  for every CPU with AVX2 and FMA), bit for bit what Python's ``math`` module returns;
- small matrix algebra (products, 2x2 and 3x3 Cholesky factors, triangular solves) is written out
  as elementwise arithmetic, whose IEEE results do not depend on vector width, in a fixed order.

``tests/test_fmath.py`` checks both against references; ``tests/test_determinism_guard.py`` runs a
reprocess with NumPy's dispatched routines disabled, so a new call on the output path fails there.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, vectorize


@vectorize(["float64(float64)"], cache=True)
def sin(x: float) -> float:
    """sin, the C library's."""
    return math.sin(x)


@vectorize(["float64(float64)"], cache=True)
def cos(x: float) -> float:
    """cos, the C library's."""
    return math.cos(x)


@vectorize(["float64(float64)"], cache=True)
def exp(x: float) -> float:
    """exp, the C library's."""
    return math.exp(x)


@vectorize(["float64(float64)"], cache=True)
def log(x: float) -> float:
    """Natural logarithm, the C library's (-inf at 0, NaN below)."""
    if x < 0.0:
        return math.nan
    if x == 0.0:
        return -math.inf
    return math.log(x)


@vectorize(["float64(float64, float64)"], cache=True)
def arctan2(y: float, x: float) -> float:
    """atan2(y, x), the C library's."""
    return math.atan2(y, x)


def hypot(x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
    """sqrt(x² + y²), correctly rounded at each step (no libm hypot: it differs between libraries)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    return np.sqrt(x * x + y * y)


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Stacked matrix product a (..., n, k) @ b (..., k, p), summed over k in index order."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    k = a.shape[-1]
    if b.shape[-2] != k:
        raise ValueError(f"matmul: shapes {a.shape} and {b.shape} do not align")
    out = a[..., :, 0:1] * b[..., 0:1, :]
    for j in range(1, k):
        out = out + a[..., :, j : j + 1] * b[..., j : j + 1, :]
    return out


def matvec(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Stacked matrix-vector product a (..., n, k) @ v (..., k), summed over k in index order."""
    return matmul(a, np.asarray(v, dtype=np.float64)[..., None])[..., 0]


def weighted_sum(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Σₘ w[m] x[m] over the first axis in index order: w (M,), x (M, ...) -> (...)."""
    w = np.asarray(w, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    out = w[0] * x[0]
    for m in range(1, len(w)):
        out = out + w[m] * x[m]
    return out


def dot(a: np.ndarray, b: np.ndarray) -> float:
    """Σ aᵢ bᵢ of two vectors, in index order."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    return _dot(a, b)


@njit(cache=True)
def _dot(a: np.ndarray, b: np.ndarray) -> float:
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


class NotPositiveDefinite(np.linalg.LinAlgError):
    """A Cholesky factor was asked of a matrix that is not positive definite."""


@njit(cache=True)
def _chol3(a: np.ndarray, out: np.ndarray) -> bool:
    ok = True
    for i in range(a.shape[0]):
        l00 = a[i, 0, 0]
        if not l00 > 0.0:
            ok = False
            l00 = math.nan
        else:
            l00 = math.sqrt(l00)
        l10 = a[i, 1, 0] / l00
        l20 = a[i, 2, 0] / l00
        d1 = a[i, 1, 1] - l10 * l10
        if not d1 > 0.0:
            ok = False
            l11 = math.nan
        else:
            l11 = math.sqrt(d1)
        l21 = (a[i, 2, 1] - l20 * l10) / l11
        d2 = a[i, 2, 2] - l20 * l20 - l21 * l21
        if not d2 > 0.0:
            ok = False
            l22 = math.nan
        else:
            l22 = math.sqrt(d2)
        out[i, 0, 0], out[i, 0, 1], out[i, 0, 2] = l00, 0.0, 0.0
        out[i, 1, 0], out[i, 1, 1], out[i, 1, 2] = l10, l11, 0.0
        out[i, 2, 0], out[i, 2, 1], out[i, 2, 2] = l20, l21, l22
    return ok


def cholesky3(a: np.ndarray, *, strict: bool = True) -> np.ndarray:
    """Lower Cholesky factors L (..., 3, 3) of symmetric matrices (..., 3, 3), from their lower triangle.

    ``strict``: raise :class:`NotPositiveDefinite` (a ``numpy.linalg.LinAlgError``) when any matrix
    is not positive definite, as ``numpy.linalg.cholesky`` does; otherwise such factors hold NaN.
    """
    a = np.asarray(a, dtype=np.float64)
    flat = np.ascontiguousarray(a.reshape(-1, 3, 3))
    out = np.empty_like(flat)
    if not _chol3(flat, out) and strict:
        raise NotPositiveDefinite("Matrix is not positive definite")
    return out.reshape(a.shape)


def cholesky2(a: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of one symmetric positive semi-definite 2x2 matrix (zero rows allowed)."""
    a = np.asarray(a, dtype=np.float64)
    l00 = math.sqrt(a[0, 0]) if a[0, 0] > 0.0 else 0.0
    l10 = a[1, 0] / l00 if l00 > 0.0 else 0.0
    d = a[1, 1] - l10 * l10
    if a[0, 0] < 0.0 or d < -1e-12 * max(abs(a[1, 1]), 1.0):
        raise NotPositiveDefinite("Matrix is not positive semi-definite")
    return np.array([[l00, 0.0], [l10, math.sqrt(max(d, 0.0))]])


def solve_lower3(chol: np.ndarray, d: np.ndarray) -> np.ndarray:
    """y (..., 3) with L y = d by forward substitution, for L (..., 3, 3) lower triangular."""
    y0 = d[..., 0] / chol[..., 0, 0]
    y1 = (d[..., 1] - chol[..., 1, 0] * y0) / chol[..., 1, 1]
    y2 = (d[..., 2] - chol[..., 2, 0] * y0 - chol[..., 2, 1] * y1) / chol[..., 2, 2]
    return np.stack([y0, y1, y2], axis=-1)


def inv_lower3(chol: np.ndarray) -> np.ndarray:
    """L⁻¹ (..., 3, 3) of lower triangular L (..., 3, 3), column by column by forward substitution."""
    eye = np.broadcast_to(np.eye(3), chol.shape)
    cols = [solve_lower3(chol, eye[..., :, j]) for j in range(3)]
    return np.stack(cols, axis=-1)
