"""Compiled kernels for the per-control-step hot path (numba), one loop over particles each.

A control step costs little arithmetic (a few flops per particle) but, written as a chain of numpy
calls, pays a microsecond of dispatch per call on arrays of 100 particles; 17,000 steps a run make
that the filter's main cost. These kernels fuse each step into one call. They are the only
implementation (the services and the offline engine both call them), compiled once and cached on
disk (``cache=True``). No fast-math: results are IEEE-exact and the same on every run.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def wrap1(a: float) -> float:
    """One angle to [-pi, pi] exactly as ``models.wrap`` does (numpy's mod 2 pi, then shift).

    Inside (-2 pi, 2 pi) numpy's mod is a itself or a + 2 pi, so the costly fmod is skipped there;
    the result is bit for bit the same (tests/test_kernels.py).
    """
    if not (-TWO_PI < a < TWO_PI):  # also NaN
        r = np.fmod(a, TWO_PI)
        if r == 0.0:
            r = 0.0  # numpy's mod gives +0.0 where fmod gives -0.0
        elif r < 0.0:
            r += TWO_PI
    elif a > 0.0:
        r = a
    elif a < 0.0:
        r = a + TWO_PI
    else:
        r = 0.0
    if r > math.pi:
        r -= TWO_PI
    return r


# --- sine and cosine together, in plain arithmetic -----------------------------------------------
# The motion step and the circular mean take a sine and a cosine of each particle's heading every
# control step: with the C library's sin and cos that was about a third of a 10,000-particle run.
# Here the argument is reduced by pi/2 (Cody-Waite: pi/2 in three parts, the first two of 33
# significant bits, so k * part is exact while |k| < 2**20) and both Taylor polynomials are
# evaluated on [-pi/4, pi/4] (to r**17 and r**16: truncation below 1e-19). Only IEEE multiplies,
# adds, floors and selects, in a fixed order and without fused multiply-adds, so the bits are the
# same on every CPU and at every vector width; within 1 ulp of the C library's where headings live
# (tests/test_kernels.py). ``sincos_many`` is a loop LLVM vectorises: about 3 ns a pair here
# against 13 ns for the scalar polynomial and 20-30 ns for the C library's calls.
_PIO2_1 = float.fromhex("0x1.921fb54400000p+0")
_PIO2_2 = float.fromhex("0x1.0b4611a600000p-34")
_PIO2_3 = float.fromhex("0x1.3198a2e037073p-69")
_TWO_OVER_PI = 2.0 / math.pi
_REDUCE_LIMIT = 1.0e6  # |x| beyond this (never a heading) goes to the C library
_TINY = 2.0**-27  # below it sin x rounds to x and cos x to 1
_S1, _S2, _S3, _S4, _S5, _S6, _S7, _S8 = (float((-1) ** k / math.factorial(2 * k + 1)) for k in range(1, 9))
_C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8 = (float((-1) ** k / math.factorial(2 * k)) for k in range(1, 9))


@njit(cache=True, inline="always")
def _sincos_poly(x: float) -> tuple[float, float]:
    """(sin x, cos x) for _TINY <= |x| < _REDUCE_LIMIT, without branches (selects only)."""
    k = np.floor(x * _TWO_OVER_PI + 0.5)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    z = r * r
    s = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * (_S6 + z * (_S7 + z * _S8)))))))
    c = 1.0 + z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * (_C6 + z * (_C7 + z * _C8)))))))
    q = k - 4.0 * np.floor(k * 0.25)  # the quadrant, 0 to 3
    swap = (q == 1.0) | (q == 3.0)  # sin and cos trade places
    sign_s = -1.0 if q >= 2.0 else 1.0
    sign_c = -1.0 if (q == 1.0) | (q == 2.0) else 1.0
    return sign_s * (c if swap else s), sign_c * (s if swap else c)


@njit(cache=True, inline="always")
def _outside(x: float) -> bool:
    return not (-_REDUCE_LIMIT < x < _REDUCE_LIMIT) or (-_TINY < x < _TINY)


@njit(cache=True, inline="always")
def sincos(x: float) -> tuple[float, float]:
    """(sin x, cos x), portable to the bit (the section above); NaN for infinite or NaN x."""
    if _outside(x):
        if -_TINY < x < _TINY:
            return x, 1.0  # -0.0 keeps its sign
        return math.sin(x), math.cos(x)
    return _sincos_poly(x)


@njit(cache=True)
def sincos_many(xs: np.ndarray, s_out: np.ndarray, c_out: np.ndarray) -> None:
    """``sincos`` of every element of the contiguous ``xs``, bit for bit, vectorised."""
    n = xs.shape[0]
    for i in range(n):  # no calls and no branches: LLVM vectorises it
        s_out[i], c_out[i] = _sincos_poly(xs[i])
    for i in range(n):  # the rare arguments the polynomial does not cover
        if _outside(xs[i]):
            s_out[i], c_out[i] = sincos(xs[i])


@njit(cache=True)
def predict_noisy(
    poses: np.ndarray,
    u0: float,
    u1: float,
    normals: np.ndarray,
    chol: np.ndarray,
    model: int,
    wheelbase: float,
    dt: float,
    encoder_offset: float = 0.0,
) -> np.ndarray:
    """Each particle moved by the control plus its own noise ``chol @ normal`` (Bailey's predict).

    ``model`` 0 is the bicycle (speed a, steer b, ``wheelbase`` L): x += a dt cos(b + phi),
    y += a dt sin(b + phi), phi += a dt sin(b) / L. 1 the unicycle (speed, turn rate). 2 the
    Ackermann vehicle of the Victoria Park data, pose at the rear axle's centre: the encoder wheel
    sits ``encoder_offset`` (H) left of that centre, so the centre moves at vc = a / (1 - tan(b) H /
    L); then x += dt vc cos phi, y += dt vc sin phi, phi += dt vc tan(b) / L.
    """
    m = poses.shape[0]
    a = np.empty(m)
    b = np.empty(m)
    for i in range(m):
        a[i] = u0 + chol[0, 0] * normals[i, 0] + chol[0, 1] * normals[i, 1]
        b[i] = u1 + chol[1, 0] * normals[i, 0] + chol[1, 1] * normals[i, 1]
    return _move_all(poses, a, b, model, wheelbase, dt, encoder_offset)


@njit(cache=True)
def predict_noisy_steps(
    poses: np.ndarray,
    us: np.ndarray,
    normals: np.ndarray,
    chols: np.ndarray,
    model: int,
    wheelbase: float,
    dts: np.ndarray,
    encoder_offset: float,
    ws: np.ndarray,
    best: int,
    estimate: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``predict_noisy`` for k steps in a row (``us`` (k, 2), ``normals`` (k, M, 2), ``chols``
    (k, 2, 2), ``dts`` (k,)), each step followed, where ``estimate[j]``, by ``pose_moments`` under
    ``ws`` and the pose of particle ``best``. The same calls in the same order as k steps one by one,
    so the same bits, without k round trips through Python. Returns the poses after the last step
    and the means (k, 3), covariances (k, 3, 3) and best poses (k, 3) (zeros where not estimated)."""
    k = us.shape[0]
    means = np.zeros((k, 3))
    covs = np.zeros((k, 3, 3))
    bests = np.zeros((k, 3))
    for j in range(k):
        poses = predict_noisy(poses, us[j, 0], us[j, 1], normals[j], chols[j], model, wheelbase, dts[j], encoder_offset)
        if estimate[j]:
            mean, cov = pose_moments(poses, ws)
            means[j] = mean
            covs[j] = cov
            bests[j] = poses[best]
    return poses, means, covs, bests


@njit(cache=True)
def _move_all(
    poses: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    model: int,
    wheelbase: float,
    dt: float,
    encoder_offset: float,
) -> np.ndarray:
    """Every particle moved by its own control (a[i], b[i]), by ``predict_noisy``'s models; the
    sines and cosines in vectorised passes (``sincos_many``) between the per-particle loops."""
    m = poses.shape[0]
    ang = np.empty(m)
    for i in range(m):
        ang[i] = b[i] + poses[i, 2] if model == 0 else poses[i, 2]
    s = np.empty(m)
    c = np.empty(m)
    sincos_many(ang, s, c)
    out = np.empty((m, 3))
    if model == 0:
        sb = np.empty(m)
        sincos_many(b, sb, ang)  # ang is free again: it takes the unused cosines
        for i in range(m):
            vdt = a[i] * dt
            out[i, 0] = poses[i, 0] + vdt * c[i]
            out[i, 1] = poses[i, 1] + vdt * s[i]
            out[i, 2] = wrap1(poses[i, 2] + vdt * sb[i] / wheelbase)
    elif model == 2:
        for i in range(m):
            tb = math.tan(b[i])
            vcdt = a[i] * dt / (1.0 - tb * encoder_offset / wheelbase)
            out[i, 0] = poses[i, 0] + vcdt * c[i]
            out[i, 1] = poses[i, 1] + vcdt * s[i]
            out[i, 2] = wrap1(poses[i, 2] + vcdt * tb / wheelbase)
    else:
        for i in range(m):
            vdt = a[i] * dt
            out[i, 0] = poses[i, 0] + vdt * c[i]
            out[i, 1] = poses[i, 1] + vdt * s[i]
            out[i, 2] = wrap1(poses[i, 2] + b[i] * dt)
    return out


@njit(cache=True)
def pose_moments(poses: np.ndarray, ws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (circular for heading) and covariance of poses (M, 3) under weights ``ws`` (M,).

    Heading deviations are wrapped about the circular mean; the covariance is symmetric by
    construction. The weights must sum to one.
    """
    m = poses.shape[0]
    heading = poses[:, 2].copy()
    sh = np.empty(m)
    ch = np.empty(m)
    sincos_many(heading, sh, ch)
    mean = np.zeros(3)
    s = 0.0
    c = 0.0
    for i in range(m):
        w = ws[i]
        mean[0] += w * poses[i, 0]
        mean[1] += w * poses[i, 1]
        s += w * sh[i]
        c += w * ch[i]
    mean[2] = math.atan2(s, c)
    cov = np.zeros((3, 3))
    for i in range(m):
        w = ws[i]
        d0 = poses[i, 0] - mean[0]
        d1 = poses[i, 1] - mean[1]
        d2 = wrap1(poses[i, 2] - mean[2])
        cov[0, 0] += w * d0 * d0
        cov[0, 1] += w * d0 * d1
        cov[0, 2] += w * d0 * d2
        cov[1, 1] += w * d1 * d1
        cov[1, 2] += w * d1 * d2
        cov[2, 2] += w * d2 * d2
    cov[1, 0] = cov[0, 1]
    cov[2, 0] = cov[0, 2]
    cov[2, 1] = cov[1, 2]
    return mean, cov


@njit(cache=True)
def permute_columns(means: np.ndarray, covs: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> None:
    """In place, for each landmark column c of ``cols``: ``means[:, c] = means[rows, c]`` and the
    same for ``covs`` (M, C, 2) and (M, C, 2, 2): the mapper's resampling of the columns it reads
    (``LandmarkMaps._bring``), a tenth of NumPy's two-array fancy indexing at 1,000 particles."""
    m = rows.shape[0]
    tm = np.empty((m, 2))
    tc = np.empty((m, 2, 2))
    for c in cols:
        for i in range(m):
            r = rows[i]
            tm[i, 0] = means[r, c, 0]
            tm[i, 1] = means[r, c, 1]
            tc[i, 0, 0] = covs[r, c, 0, 0]
            tc[i, 0, 1] = covs[r, c, 0, 1]
            tc[i, 1, 0] = covs[r, c, 1, 0]
            tc[i, 1, 1] = covs[r, c, 1, 1]
        for i in range(m):
            means[i, c, 0] = tm[i, 0]
            means[i, c, 1] = tm[i, 1]
            covs[i, c, 0, 0] = tc[i, 0, 0]
            covs[i, c, 0, 1] = tc[i, 0, 1]
            covs[i, c, 1, 0] = tc[i, 1, 0]
            covs[i, c, 1, 1] = tc[i, 1, 1]


# --- range-bearing terms shared by the pose filter's weights and the mapper's EKF update -------
# Both sides must take the same gate decision from the same numbers (pose_filter/likelihood.py),
# so both call ``_innovation`` and ``_mahalanobis``.


@njit(cache=True, inline="always")
def _innovation(pose: np.ndarray, zk: np.ndarray, lm: np.ndarray, c: np.ndarray, r: np.ndarray):
    """Innovation v, landmark Jacobian Hf, map part Hf Σ Hfᵀ and S = Hf Σ Hfᵀ + R of one pair (eq. 18)."""
    dx = lm[0] - pose[0]
    dy = lm[1] - pose[1]
    d2 = dx * dx + dy * dy
    d = math.sqrt(d2)
    v0 = zk[0] - d
    v1 = wrap1(zk[1] - wrap1(math.atan2(dy, dx) - pose[2]))
    h00, h01, h10, h11 = dx / d, dy / d, -dy / d2, dx / d2
    a00 = h00 * c[0, 0] + h01 * c[1, 0]  # A = Hf Σ
    a01 = h00 * c[0, 1] + h01 * c[1, 1]
    a10 = h10 * c[0, 0] + h11 * c[1, 0]
    a11 = h10 * c[0, 1] + h11 * c[1, 1]
    p00 = a00 * h00 + a01 * h01  # Hf Σ Hfᵀ
    p01 = a00 * h10 + a01 * h11
    p10 = a10 * h00 + a11 * h01
    p11 = a10 * h10 + a11 * h11
    return v0, v1, h00, h01, h10, h11, p00, p01, p10, p11, p00 + r[0, 0], p01 + r[0, 1], p10 + r[1, 0], p11 + r[1, 1]


@njit(cache=True, inline="always")
def _mahalanobis(v0: float, v1: float, s00: float, s01: float, s10: float, s11: float):
    """vᵀ S⁻¹ v with S⁻¹ in closed form, and det S."""
    det = s00 * s11 - s01 * s10
    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
    return v0 * (i00 * v0 + i01 * v1) + v1 * (i10 * v0 + i11 * v1), det, i00, i01, i10, i11


LOG_2PI = math.log(2.0 * math.pi)


@njit(cache=True, inline="always")
def _scan_term(pose: np.ndarray, zq: np.ndarray, lm: np.ndarray, c: np.ndarray, r: np.ndarray, gate: float):
    """One (pose, landmark) pair's capped d² (the fitness term) and log-likelihood term (eqs. 27, 31)."""
    t = _innovation(pose, zq, lm, c, r)
    d2, det, _, _, _, _ = _mahalanobis(t[0], t[1], t[10], t[11], t[12], t[13])
    if d2 > gate:
        d2 = gate
    return d2, -0.5 * d2 - LOG_2PI - 0.5 * math.log(det)


@njit(cache=True)
def scan_terms(
    poses: np.ndarray, z: np.ndarray, mean: np.ndarray, cov: np.ndarray, r: np.ndarray, gate: float
) -> tuple[np.ndarray, np.ndarray]:
    """Fitness (sum of capped d², eq. 27) and log-likelihood (eq. 31) of a scan at N poses.

    ``poses`` (N, 3) are candidate poses of the M particles in turn (pose n belongs to particle
    n mod M), ``mean`` (M, K, 2) and ``cov`` (M, K, 2, 2) the particles' EKFs of the K re-observed
    landmarks, z (K, 2) their measurements, ``gate`` the χ²₂ cap on d² (inf: none).
    """
    n, m, k = poses.shape[0], mean.shape[0], z.shape[0]
    fit = np.zeros(n)
    ll = np.zeros(n)
    for i in range(n):
        j = i % m
        for q in range(k):
            d2, term = _scan_term(poses[i], z[q], mean[j, q], cov[j, q], r, gate)
            fit[i] += d2
            ll[i] += term
    return fit, ll


@njit(cache=True)
def ekf_update(
    mean: np.ndarray, cov: np.ndarray, poses: np.ndarray, z: np.ndarray, r: np.ndarray, gated: bool, gate: float
):
    """Landmark EKF update of every (particle, landmark) pair (eqs. 16-21), Joseph-form covariance.

    Returns the posterior mean (M, K, 2) and covariance (M, K, 2, 2), the innovation (M, K, 2), S and
    Hf Σ Hfᵀ (M, K, 2, 2), and which pairs were fused: with ``gated``, those with d² <= ``gate``
    (the others keep their prior); without, all.
    """
    m, k = mean.shape[0], mean.shape[1]
    new_mean = np.empty((m, k, 2))
    new_cov = np.empty((m, k, 2, 2))
    innov = np.empty((m, k, 2))
    s_out = np.empty((m, k, 2, 2))
    hph = np.empty((m, k, 2, 2))
    fused = np.empty((m, k), dtype=np.bool_)
    for i in range(m):
        for q in range(k):
            c = cov[i, q]
            v0, v1, h00, h01, h10, h11, p00, p01, p10, p11, s00, s01, s10, s11 = _innovation(
                poses[i], z[q], mean[i, q], c, r
            )
            d2, _, i00, i01, i10, i11 = _mahalanobis(v0, v1, s00, s01, s10, s11)
            innov[i, q, 0], innov[i, q, 1] = v0, v1
            s_out[i, q, 0, 0], s_out[i, q, 0, 1], s_out[i, q, 1, 0], s_out[i, q, 1, 1] = s00, s01, s10, s11
            hph[i, q, 0, 0], hph[i, q, 0, 1], hph[i, q, 1, 0], hph[i, q, 1, 1] = p00, p01, p10, p11
            ok = d2 <= gate or not gated
            fused[i, q] = ok
            if not ok:
                new_mean[i, q] = mean[i, q]
                new_cov[i, q] = c
                continue
            b00 = c[0, 0] * h00 + c[0, 1] * h01  # B = Σ Hfᵀ
            b01 = c[0, 0] * h10 + c[0, 1] * h11
            b10 = c[1, 0] * h00 + c[1, 1] * h01
            b11 = c[1, 0] * h10 + c[1, 1] * h11
            g00 = b00 * i00 + b01 * i10  # W = Σ Hfᵀ S⁻¹ (eq. 19)
            g01 = b00 * i01 + b01 * i11
            g10 = b10 * i00 + b11 * i10
            g11 = b10 * i01 + b11 * i11
            new_mean[i, q, 0] = mean[i, q, 0] + g00 * v0 + g01 * v1  # eq. 20
            new_mean[i, q, 1] = mean[i, q, 1] + g10 * v0 + g11 * v1
            e00 = 1.0 - (g00 * h00 + g01 * h10)  # I - W Hf
            e01 = -(g00 * h01 + g01 * h11)
            e10 = -(g10 * h00 + g11 * h10)
            e11 = 1.0 - (g10 * h01 + g11 * h11)
            f00 = e00 * c[0, 0] + e01 * c[1, 0]  # (I - W Hf) Σ
            f01 = e00 * c[0, 1] + e01 * c[1, 1]
            f10 = e10 * c[0, 0] + e11 * c[1, 0]
            f11 = e10 * c[0, 1] + e11 * c[1, 1]
            q00 = g00 * r[0, 0] + g01 * r[1, 0]  # W R
            q01 = g00 * r[0, 1] + g01 * r[1, 1]
            q10 = g10 * r[0, 0] + g11 * r[1, 0]
            q11 = g10 * r[0, 1] + g11 * r[1, 1]
            n00 = f00 * e00 + f01 * e01 + q00 * g00 + q01 * g01  # eq. 21, Joseph form
            n01 = f00 * e10 + f01 * e11 + q00 * g10 + q01 * g11
            n10 = f10 * e00 + f11 * e01 + q10 * g00 + q11 * g01
            n11 = f10 * e10 + f11 * e11 + q10 * g10 + q11 * g11
            sym = 0.5 * (n01 + n10)
            new_cov[i, q, 0, 0], new_cov[i, q, 0, 1], new_cov[i, q, 1, 0], new_cov[i, q, 1, 1] = n00, sym, sym, n11
    return new_mean, new_cov, innov, s_out, hph, fused


@njit(cache=True)
def predict_with_covariance(
    poses: np.ndarray,
    pv: np.ndarray,
    u0: float,
    u1: float,
    q: np.ndarray,
    model: int,
    wheelbase: float,
    dt: float,
    encoder_offset: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free move and motion covariance Pv ← Gv Pv Gvᵀ + Gu Q Guᵀ per particle (FastSLAM 2.0, PSO).

    The Jacobians are those of ``models.bicycle_jacobians`` / ``unicycle_jacobians`` at the pose
    before the move: Gv is the identity but for column 2 (a, b, 1), Gu is 3x2; the products are
    written out (numba's ``@`` calls BLAS, slow for 3x3).
    """
    m = poses.shape[0]
    pv_out = np.empty((m, 3, 3))
    vdt = u0 * dt
    gu = np.zeros((3, 2))
    t = np.empty((3, 2))
    a_ = np.empty((3, 3))
    tb = math.tan(u1)
    den = 1.0 - tb * encoder_offset / wheelbase  # Ackermann: vc = k u0, k = 1 / den
    k = 1.0 / den
    sec2 = 1.0 + tb * tb
    dk = encoder_offset / wheelbase * sec2 / (den * den)  # dk/du1
    for i in range(m):
        phi = poses[i, 2]
        ang = u1 + phi if model == 0 else phi
        s, c = math.sin(ang), math.cos(ang)
        if model == 2:
            ga, gb = -vdt * k * s, vdt * k * c
            gu[0, 0] = dt * k * c
            gu[1, 0] = dt * k * s
            gu[2, 0] = dt * k * tb / wheelbase
            gu[0, 1] = vdt * dk * c
            gu[1, 1] = vdt * dk * s
            gu[2, 1] = vdt * (dk * tb + k * sec2) / wheelbase
        else:
            ga, gb = -vdt * s, vdt * c
            gu[0, 0] = dt * c
            gu[1, 0] = dt * s
        if model == 0:
            gu[0, 1] = -vdt * s
            gu[1, 1] = vdt * c
            gu[2, 0] = dt * math.sin(u1) / wheelbase
            gu[2, 1] = vdt * math.cos(u1) / wheelbase
        elif model == 1:
            gu[2, 1] = dt
        p = pv[i]
        for j in range(3):  # A = Gv P
            a_[0, j] = p[0, j] + ga * p[2, j]
            a_[1, j] = p[1, j] + gb * p[2, j]
            a_[2, j] = p[2, j]
        for r in range(3):  # T = Gu Q
            t[r, 0] = gu[r, 0] * q[0, 0] + gu[r, 1] * q[1, 0]
            t[r, 1] = gu[r, 0] * q[0, 1] + gu[r, 1] * q[1, 1]
        for r in range(3):  # A Gvᵀ + T Guᵀ
            pv_out[i, r, 0] = a_[r, 0] + ga * a_[r, 2] + t[r, 0] * gu[0, 0] + t[r, 1] * gu[0, 1]
            pv_out[i, r, 1] = a_[r, 1] + gb * a_[r, 2] + t[r, 0] * gu[1, 0] + t[r, 1] * gu[1, 1]
            pv_out[i, r, 2] = a_[r, 2] + t[r, 0] * gu[2, 0] + t[r, 1] * gu[2, 1]
    return _move_all(poses, np.full(m, u0), np.full(m, u1), model, wheelbase, dt, encoder_offset), pv_out


@njit(cache=True)
def mixture_moments(mu: np.ndarray, cov: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (K, 2) and covariance (K, 2, 2) of the particles' Gaussian mixture of each landmark:
    Σ w μ and Σ w (Σ + d dᵀ) with d = μ − mean, from μ (M, K, 2), Σ (M, K, 2, 2) and weights w (M,)."""
    m, k = mu.shape[0], mu.shape[1]
    mean = np.zeros((k, 2))
    out = np.zeros((k, 2, 2))
    for i in range(m):
        for q in range(k):
            mean[q, 0] += w[i] * mu[i, q, 0]
            mean[q, 1] += w[i] * mu[i, q, 1]
    for i in range(m):
        wi = w[i]
        for q in range(k):
            d0 = mu[i, q, 0] - mean[q, 0]
            d1 = mu[i, q, 1] - mean[q, 1]
            out[q, 0, 0] += wi * (cov[i, q, 0, 0] + d0 * d0)
            out[q, 0, 1] += wi * (cov[i, q, 0, 1] + d0 * d1)
            out[q, 1, 0] += wi * (cov[i, q, 1, 0] + d1 * d0)
            out[q, 1, 1] += wi * (cov[i, q, 1, 1] + d1 * d1)
    return mean, out


def warm_up() -> None:
    """Load every kernel from the on-disk cache (compiling it the first time) on tiny inputs.

    A service calls this before it announces itself ready, so the first scan does not pay the
    loading (about a second for the first kernel of a process, milliseconds for the others).
    """
    poses, w = np.zeros((2, 3)), np.full(2, 0.5)
    eye2, pv = np.eye(2), np.zeros((2, 3, 3))
    z, lm, cov = np.array([[5.0, 0.1]]), np.full((2, 1, 2), 3.0), np.broadcast_to(eye2, (2, 1, 2, 2)).copy()
    predict_noisy(poses, 1.0, 0.0, np.zeros((2, 2)), eye2, 0, 4.0, 0.1, 0.0)
    predict_with_covariance(poses, pv, 1.0, 0.0, eye2, 0, 4.0, 0.1, 0.0)
    pose_moments(poses, w)
    scan_terms(poses, z, lm, cov, eye2, np.inf)
    ekf_update(lm, cov, poses, z, eye2, False, np.inf)
    mixture_moments(lm, cov, w)


# --- unknown data association (docs/architecture.md, "Unknown data association") ----------------


@njit(cache=True)
def _pair_d2(pose: np.ndarray, zj: np.ndarray, lm: np.ndarray, c: np.ndarray, r: np.ndarray, p: np.ndarray):
    """Squared Mahalanobis distance and det S of one (observation, landmark) pair, with S =
    Hf Σ Hfᵀ + R + Hv Pv Hvᵀ (the pose uncertainty ``p`` (3, 3) the particle does not carry)."""
    t = _innovation(pose, zj, lm, c, r)
    s00, s01, s10, s11 = t[10], t[11], t[12], t[13]
    # pose part Hv Pv Hvᵀ, Hv = [[-dx/d, -dy/d, 0], [dy/d², -dx/d², -1]] = [[-h00, -h01, 0], [-h10, -h11, -1]]
    a0 = -t[2]
    a1 = -t[3]
    b0 = -t[4]
    b1 = -t[5]
    q0 = a0 * p[0, 0] + a1 * p[1, 0]
    q1 = a0 * p[0, 1] + a1 * p[1, 1]
    q2 = a0 * p[0, 2] + a1 * p[1, 2]
    w0 = b0 * p[0, 0] + b1 * p[1, 0] - p[2, 0]
    w1 = b0 * p[0, 1] + b1 * p[1, 1] - p[2, 1]
    w2 = b0 * p[0, 2] + b1 * p[1, 2] - p[2, 2]
    s00 += q0 * a0 + q1 * a1
    s01 += q0 * b0 + q1 * b1 - q2
    s10 += w0 * a0 + w1 * a1
    s11 += w0 * b0 + w1 * b1 - w2
    d2, det, _, _, _, _ = _mahalanobis(t[0], t[1], s00, s01, s10, s11)
    return d2, det


@njit(cache=True)
def associate(
    poses: np.ndarray,
    z: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    cov_map: np.ndarray,
    valid: np.ndarray,
    r: np.ndarray,
    pv: np.ndarray,
    assoc_d2: float,
    new_d2: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Maximum-likelihood association with mutual exclusion, per particle.

    For particle i at ``poses[i]``, observation j (``z`` (n, 2)) and prior landmark c (``mean``
    (M, K, 2), ``cov`` (M, K, 2, 2), ``valid`` (M, K)), the log-likelihood is that of N(v; 0, S),
    S = Hf Σ Hfᵀ + R + Hv Pv Hvᵀ (``pv`` (M, 3, 3), zeros for samplers without motion covariance).
    Pairs whose squared Mahalanobis distance is at most ``assoc_d2`` are candidates (the
    likelihood's p0, expressed as a gate: it stays meaningful when S holds pose uncertainty);
    they are taken greedily by descending log-likelihood (ties: lower j, then lower c), each
    observation and landmark at most once.
    Returns ``col`` (M, n): the landmark's column; -1 (a new landmark) where the observation has
    no candidate and its squared Mahalanobis distance to every landmark exceeds ``new_d2``; -2
    (rejected) where it has no candidate but is within ``new_d2`` of one (ambiguous: neither
    evidence for that landmark nor a new one), or all its candidates were taken by better pairs;
    the chosen pair's log-likelihood (M, n), -inf where none; and ``agreed`` (M, n): whether the
    chosen pair is also within ``assoc_d2`` with the landmark covariance ``cov_map`` (``cov``
    without the widening for a landmark long out of sight), i.e. the frames agree again.
    """
    m, k, n = mean.shape[0], mean.shape[1], z.shape[0]
    col = np.full((m, n), -1, dtype=np.int64)
    best = np.full((m, n), -np.inf)
    agreed = np.zeros((m, n), dtype=np.bool_)
    ll = np.empty((n, k))
    for i in range(m):
        pose = poses[i]
        p = pv[i]
        any_cand = np.zeros(n, dtype=np.bool_)
        near = np.zeros(n, dtype=np.bool_)
        for j in range(n):
            for c in range(k):
                if not valid[i, c]:
                    ll[j, c] = -np.inf
                    continue
                d2, det = _pair_d2(pose, z[j], mean[i, c], cov[i, c], r, p)
                if not det > 0.0:
                    ll[j, c] = -np.inf
                    continue
                if d2 <= new_d2:
                    near[j] = True
                v = -0.5 * d2 - LOG_2PI - 0.5 * math.log(det)
                if d2 <= assoc_d2:
                    ll[j, c] = v
                    any_cand[j] = True
                else:
                    ll[j, c] = -np.inf
        taken_obs = np.zeros(n, dtype=np.bool_)
        taken_lm = np.zeros(k, dtype=np.bool_)
        while True:
            top = -np.inf
            bj, bc = -1, -1
            for j in range(n):
                if taken_obs[j]:
                    continue
                for c in range(k):
                    if taken_lm[c]:
                        continue
                    v = ll[j, c]
                    if v > top:
                        top, bj, bc = v, j, c
            if bj < 0:
                break
            col[i, bj] = bc
            best[i, bj] = top
            taken_obs[bj] = True
            taken_lm[bc] = True
            d2, det = _pair_d2(pose, z[bj], mean[i, bc], cov_map[i, bc], r, p)
            agreed[i, bj] = det > 0.0 and d2 <= assoc_d2
        for j in range(n):
            if col[i, j] < 0 and (any_cand[j] or near[j]):
                col[i, j] = -2
    return col, best, agreed


@njit(cache=True)
def scan_terms_associated(
    poses: np.ndarray,
    z: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    used: np.ndarray,
    r: np.ndarray,
    gate: float,
    logp0: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``scan_terms`` with each particle's own association: observation q of particle j counts
    against ``mean[j, q]`` where ``used[j, q]``; elsewhere (a new landmark, or rejected) it adds
    ``logp0`` to the log-likelihood and nothing to the fitness."""
    n, m, k = poses.shape[0], mean.shape[0], z.shape[0]
    fit = np.zeros(n)
    ll = np.zeros(n)
    for i in range(n):
        j = i % m
        for q in range(k):
            if not used[j, q]:
                ll[i] += logp0
                continue
            d2, term = _scan_term(poses[i], z[q], mean[j, q], cov[j, q], r, gate)
            fit[i] += d2
            ll[i] += term
    return fit, ll


@njit(cache=True)
def near_columns(
    means: np.ndarray,
    labels: np.ndarray,
    poses: np.ndarray,
    radius: float,
    seen: np.ndarray,
    t: float,
    grow: float,
    cap: float,
) -> np.ndarray:
    """Per particle, the columns of its landmarks (``labels`` >= 0) near its pose, in column order,
    padded with -1 to the largest count: (M, K). Near: within ``radius`` plus, for a landmark last
    seen at ``seen`` (M, C), ``grow`` · √(t - seen) metres, at most ``cap`` (how far the vehicle's
    frame may have drifted from the landmark's since; ``grow`` 0: ``radius`` alone)."""
    m, c = labels.shape[0], labels.shape[1]
    counts = np.zeros(m, dtype=np.int64)
    keep = np.zeros((m, c), dtype=np.bool_)
    for i in range(m):
        for s in range(c):
            if labels[i, s] >= 0:
                reach = radius
                if grow > 0.0:
                    reach += min(grow * math.sqrt(max(t - seen[i, s], 0.0)), cap)
                dx = means[i, s, 0] - poses[i, 0]
                dy = means[i, s, 1] - poses[i, 1]
                if dx * dx + dy * dy <= reach * reach:
                    keep[i, s] = True
                    counts[i] += 1
    k = 0
    for i in range(m):
        if counts[i] > k:
            k = counts[i]
    out = np.full((m, k), -1, dtype=np.int64)
    for i in range(m):
        q = 0
        for s in range(c):
            if keep[i, s]:
                out[i, q] = s
                q += 1
    return out


@njit(cache=True)
def ekf_update_pairs(
    means: np.ndarray,
    covs: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    poses: np.ndarray,
    z: np.ndarray,
    obs: np.ndarray,
    r: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """EKF update (``ekf_update``'s arithmetic, ungated) of the (particle, column) pairs ``rows``,
    ``cols`` (P,) with observations ``z[obs]``, in place; returns the innovations (P, 2) and S (P, 2, 2)."""
    p = rows.shape[0]
    innov = np.empty((p, 2))
    s_out = np.empty((p, 2, 2))
    one_m = np.empty((1, 1, 2))
    one_c = np.empty((1, 1, 2, 2))
    one_p = np.empty((1, 3))
    one_z = np.empty((1, 2))
    for a in range(p):
        i, s, j = rows[a], cols[a], obs[a]
        one_m[0, 0] = means[i, s]
        one_c[0, 0] = covs[i, s]
        one_p[0] = poses[i]
        one_z[0] = z[j]
        nm, nc, iv, so, _, _ = ekf_update(one_m, one_c, one_p, one_z, r, False, np.inf)
        means[i, s] = nm[0, 0]
        covs[i, s] = nc[0, 0]
        innov[a] = iv[0, 0]
        s_out[a] = so[0, 0]
    return innov, s_out
