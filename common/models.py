"""Motion and measurement models, vectorised over particles.

Pure numpy, no I/O; transcendentals and products go through ``fmath`` (docs/architecture.md,
"Determinism"). Poses are arrays of shape (..., 3) holding (x, y, phi); landmarks (..., 2).
Equation numbers refer to Havangi et al., "A Neuro-Fuzzy Multi Swarm FastSLAM Framework"
(eqs. 45-46), and to Bailey's FastSLAM simulator, whose functions are named where they are ported.
"""

from __future__ import annotations

import math

import numpy as np

from swarmslam.common import fmath as fm

TWO_PI = 2.0 * np.pi


def wrap(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi] as Bailey's ``pi_to_pi`` does (mod 2 pi, then shift)."""
    a = np.mod(angle, TWO_PI)
    return np.where(a > np.pi, a - TWO_PI, a)


def wrap_scalar(angle: float) -> float:
    """``wrap`` for one Python float, bit for bit, without numpy's per-call cost."""
    r = math.fmod(angle, TWO_PI)
    if r == 0.0:
        r = 0.0  # numpy's mod gives +0.0 where fmod gives -0.0
    elif r < 0.0:
        r += TWO_PI
    return r - TWO_PI if r > math.pi else r


# --- bicycle model (Bailey's vehicle_model, paper eq. 45) -----------------------------------


def bicycle_predict(
    pose: np.ndarray, v: np.ndarray | float, g: np.ndarray | float, wheelbase: float, dt: float
) -> np.ndarray:
    """Move poses (..., 3) by speed ``v`` and steer ``g`` for ``dt`` (Bailey's vehicle_model)."""
    x, y, phi = pose[..., 0], pose[..., 1], pose[..., 2]
    vdt = v * dt
    out = np.empty(np.broadcast(x, np.asarray(vdt)).shape + (3,))
    out[..., 0] = x + vdt * fm.cos(g + phi)
    out[..., 1] = y + vdt * fm.sin(g + phi)
    out[..., 2] = wrap(phi + vdt * fm.sin(g) / wheelbase)
    return out


def bicycle_jacobians(
    pose: np.ndarray, v: float, g: float, wheelbase: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of ``bicycle_predict`` w.r.t. pose (..., 3, 3) and control (..., 3, 2)."""
    phi = pose[..., 2]
    s, c = fm.sin(g + phi), fm.cos(g + phi)
    shape = phi.shape
    gv = np.zeros(shape + (3, 3))
    gv[..., 0, 0] = gv[..., 1, 1] = gv[..., 2, 2] = 1.0
    gv[..., 0, 2] = -v * dt * s
    gv[..., 1, 2] = v * dt * c
    gu = np.zeros(shape + (3, 2))
    gu[..., 0, 0] = dt * c
    gu[..., 0, 1] = -v * dt * s
    gu[..., 1, 0] = dt * s
    gu[..., 1, 1] = v * dt * c
    gu[..., 2, 0] = dt * fm.sin(g) / wheelbase
    gu[..., 2, 1] = v * dt * fm.cos(g) / wheelbase
    return gv, gu


# --- range-bearing sensor (paper eq. 46, Bailey's compute_jacobians) ------------------------


def observe(pose: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """Predicted range and bearing (..., 2) of landmarks ``lm`` (..., 2) seen from ``pose``.

    ``pose`` broadcasts against ``lm`` with a trailing landmark axis, e.g. pose (M, 1, 3) and
    lm (M, K, 2). The bearing is wrapped.
    """
    dx = lm[..., 0] - pose[..., 0]
    dy = lm[..., 1] - pose[..., 1]
    out = np.empty(dx.shape + (2,))
    out[..., 0] = fm.hypot(dx, dy)
    out[..., 1] = wrap(fm.arctan2(dy, dx) - pose[..., 2])
    return out


def observe_jacobians(pose: np.ndarray, lm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted measurement and its Jacobians w.r.t. pose (..., 2, 3) and landmark (..., 2, 2)."""
    dx = lm[..., 0] - pose[..., 0]
    dy = lm[..., 1] - pose[..., 1]
    d2 = dx * dx + dy * dy
    d = np.sqrt(d2)
    zp = np.empty(dx.shape + (2,))
    zp[..., 0] = d
    zp[..., 1] = wrap(fm.arctan2(dy, dx) - pose[..., 2])
    hv = np.zeros(dx.shape + (2, 3))
    hv[..., 0, 0] = -dx / d
    hv[..., 0, 1] = -dy / d
    hv[..., 1, 0] = dy / d2
    hv[..., 1, 1] = -dx / d2
    hv[..., 1, 2] = -1.0
    hf = np.empty(dx.shape + (2, 2))
    hf[..., 0, 0] = dx / d
    hf[..., 0, 1] = dy / d
    hf[..., 1, 0] = -dy / d2
    hf[..., 1, 1] = dx / d2
    return zp, hv, hf


def innovation(z: np.ndarray, zp: np.ndarray) -> np.ndarray:
    """z - zp with the bearing wrapped (..., 2)."""
    v = z - zp
    v[..., 1] = wrap(v[..., 1])
    return v


def inverse_observe(pose: np.ndarray, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """New landmark mean (..., 2) and covariance (..., 2, 2) from a measurement (Bailey's add_feature).

    ``pose`` (..., 3) broadcasts against ``z`` (..., 2); ``r`` is the 2x2 measurement covariance.
    """
    rng, b = z[..., 0], z[..., 1]
    ang = pose[..., 2] + b
    s, c = fm.sin(ang), fm.cos(ang)
    mu = np.empty(np.broadcast(ang, rng).shape + (2,))
    mu[..., 0] = pose[..., 0] + rng * c
    mu[..., 1] = pose[..., 1] + rng * s
    gz = np.empty(mu.shape[:-1] + (2, 2))
    gz[..., 0, 0] = c
    gz[..., 0, 1] = -rng * s
    gz[..., 1, 0] = s
    gz[..., 1, 1] = rng * c
    cov = fm.matmul(fm.matmul(gz, r), np.swapaxes(gz, -1, -2))
    return mu, cov


# --- small 2x2 / 3x3 helpers ----------------------------------------------------------------


def inv2(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of a stack of 2x2 matrices (..., 2, 2), in closed form."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    inv = np.empty_like(a)
    inv[..., 0, 0] = a[..., 1, 1] / det
    inv[..., 1, 1] = a[..., 0, 0] / det
    inv[..., 0, 1] = -a[..., 0, 1] / det
    inv[..., 1, 0] = -a[..., 1, 0] / det
    return inv, det


def mahalanobis2(v: np.ndarray, s_inv: np.ndarray) -> np.ndarray:
    """vᵀ S⁻¹ v for stacks v (..., 2) and S⁻¹ (..., 2, 2)."""
    v0, v1 = v[..., 0], v[..., 1]
    return v0 * (s_inv[..., 0, 0] * v0 + s_inv[..., 0, 1] * v1) + v1 * (s_inv[..., 1, 0] * v0 + s_inv[..., 1, 1] * v1)


def gate_threshold(probability: float | None) -> float | None:
    """The χ²₂ quantile that gates a range-bearing innovation, -2 ln(1 - p); None (no gate) for None.

    A measurement whose squared Mahalanobis innovation vᵀ S⁻¹ v exceeds it is an outlier at level
    1 - p (e.g. 13.82 for p = 0.999). Closed form: the χ² distribution with 2 degrees of freedom is
    exponential with mean 2.
    """
    if probability is None:
        return None
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {probability}")
    return -2.0 * math.log1p(-probability)


def gauss_logpdf2(v: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Log-density of N(0, S) at v for stacks of 2-vectors (paper eq. 31, in log space)."""
    s_inv, det = inv2(s)
    return -0.5 * mahalanobis2(v, s_inv) - math.log(2.0 * math.pi) - 0.5 * fm.log(det)


# --- unicycle model (v, omega), for wheeled robots such as the MRCLAM ones -------------------


def unicycle_predict(pose: np.ndarray, v: np.ndarray | float, w: np.ndarray | float, dt: float) -> np.ndarray:
    """Move poses (..., 3) by speed ``v`` and turn rate ``w`` for ``dt`` (Euler step)."""
    x, y, phi = pose[..., 0], pose[..., 1], pose[..., 2]
    vdt = v * dt
    out = np.empty(np.broadcast(x, np.asarray(vdt), np.asarray(w)).shape + (3,))
    out[..., 0] = x + vdt * fm.cos(phi)
    out[..., 1] = y + vdt * fm.sin(phi)
    out[..., 2] = wrap(phi + w * dt)
    return out


def unicycle_jacobians(pose: np.ndarray, v: float, w: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of ``unicycle_predict`` w.r.t. pose (..., 3, 3) and control (..., 3, 2)."""
    phi = pose[..., 2]
    s, c = fm.sin(phi), fm.cos(phi)
    shape = phi.shape
    gv = np.zeros(shape + (3, 3))
    gv[..., 0, 0] = gv[..., 1, 1] = gv[..., 2, 2] = 1.0
    gv[..., 0, 2] = -v * dt * s
    gv[..., 1, 2] = v * dt * c
    gu = np.zeros(shape + (3, 2))
    gu[..., 0, 0] = dt * c
    gu[..., 1, 0] = dt * s
    gu[..., 2, 1] = dt
    return gv, gu


# --- Ackermann vehicle with an encoder off the axle's centre (the Victoria Park utility car) -----


def ackermann_predict(
    pose: np.ndarray, v: np.ndarray | float, g: np.ndarray | float, wheelbase: float, encoder_offset: float, dt: float
) -> np.ndarray:
    """Move rear-axle poses (..., 3) by encoder speed ``v`` and steer ``g``: the numpy reference of
    ``kernels.predict_noisy``'s model 2, which the filter runs."""
    x, y, phi = pose[..., 0], pose[..., 1], pose[..., 2]
    tg = np.tan(g)
    vcdt = v * dt / (1.0 - tg * encoder_offset / wheelbase)
    out = np.empty(np.broadcast(x, np.asarray(vcdt)).shape + (3,))
    out[..., 0] = x + vcdt * fm.cos(phi)
    out[..., 1] = y + vcdt * fm.sin(phi)
    out[..., 2] = wrap(phi + vcdt * tg / wheelbase)
    return out


def ackermann_jacobians(
    pose: np.ndarray, v: float, g: float, wheelbase: float, encoder_offset: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of ``ackermann_predict`` w.r.t. pose (..., 3, 3) and control (..., 3, 2)."""
    phi = pose[..., 2]
    s, c = fm.sin(phi), fm.cos(phi)
    tg = math.tan(g)
    den = 1.0 - tg * encoder_offset / wheelbase
    k, sec2 = 1.0 / den, 1.0 + tg * tg
    dk = encoder_offset / wheelbase * sec2 / (den * den)
    gv = np.zeros(phi.shape + (3, 3))
    gv[..., 0, 0] = gv[..., 1, 1] = gv[..., 2, 2] = 1.0
    gv[..., 0, 2] = -v * dt * k * s
    gv[..., 1, 2] = v * dt * k * c
    gu = np.zeros(phi.shape + (3, 2))
    gu[..., 0, 0] = dt * k * c
    gu[..., 1, 0] = dt * k * s
    gu[..., 2, 0] = dt * k * tg / wheelbase
    gu[..., 0, 1] = v * dt * dk * c
    gu[..., 1, 1] = v * dt * dk * s
    gu[..., 2, 1] = v * dt * (dk * tg + k * sec2) / wheelbase
    return gv, gu


def sensor_poses(poses: np.ndarray, offset: np.ndarray | None) -> np.ndarray:
    """The sensor's pose (..., 3) for vehicle poses (..., 3), the sensor mounted at ``offset``
    (ahead, left) in the vehicle frame and facing its heading; ``poses`` itself for no offset."""
    if offset is None:
        return poses
    c, s = fm.cos(poses[..., 2]), fm.sin(poses[..., 2])
    out = np.array(poses, dtype=np.float64, copy=True)
    out[..., 0] = poses[..., 0] + offset[0] * c - offset[1] * s
    out[..., 1] = poses[..., 1] + offset[0] * s + offset[1] * c
    return out


def turned_poses(poses: np.ndarray, yaw_deg: float) -> np.ndarray:
    """Poses (..., 3) with the heading turned ``yaw_deg`` left: where a sensor mounted with that yaw
    faces; ``poses`` itself for no yaw."""
    if yaw_deg == 0.0:
        return poses
    out = np.array(poses, dtype=np.float64, copy=True)
    out[..., 2] += math.radians(yaw_deg)
    return out


def vehicle_poses(sensor: np.ndarray, offset: np.ndarray | None) -> np.ndarray:
    """The inverse of :func:`sensor_poses`."""
    if offset is None:
        return sensor
    c, s = fm.cos(sensor[..., 2]), fm.sin(sensor[..., 2])
    out = np.array(sensor, dtype=np.float64, copy=True)
    out[..., 0] = sensor[..., 0] - offset[0] * c + offset[1] * s
    out[..., 1] = sensor[..., 1] - offset[0] * s - offset[1] * c
    return out


def sensor_jacobian(poses: np.ndarray, offset: np.ndarray, inverse: bool = False) -> np.ndarray:
    """∂ sensor pose / ∂ vehicle pose (..., 3, 3) (or its inverse): the identity but for column 2."""
    c, s = fm.cos(poses[..., 2]), fm.sin(poses[..., 2])
    j = np.zeros(poses.shape[:-1] + (3, 3))
    j[..., 0, 0] = j[..., 1, 1] = j[..., 2, 2] = 1.0
    sign = -1.0 if inverse else 1.0
    j[..., 0, 2] = sign * (-offset[0] * s - offset[1] * c)
    j[..., 1, 2] = sign * (offset[0] * c - offset[1] * s)
    return j


MOTION_MODELS = ("bicycle", "unicycle", "ackermann")


class MotionModel:
    """A motion model chosen by name: ``bicycle`` (V, steer; Bailey), ``unicycle`` (v, omega), or
    ``ackermann`` (encoder speed, steer; pose at the rear axle, encoder ``encoder_offset`` left).

    ``predict(pose, u0, u1, dt)`` and ``jacobians(pose, u0, u1, dt)`` share one signature so the
    samplers never need to know which model they drive.
    """

    def __init__(self, name: str, wheelbase: float = 4.0, encoder_offset: float = 0.0) -> None:
        if name not in MOTION_MODELS:
            raise ValueError(f"unknown motion model {name!r}: use one of {', '.join(MOTION_MODELS)}")
        self.name = name
        self.wheelbase = float(wheelbase)
        self.encoder_offset = float(encoder_offset)
        self.code = MOTION_MODELS.index(name)  # the compiled kernels' model switch

    def predict(self, pose: np.ndarray, u0, u1, dt: float) -> np.ndarray:
        if self.name == "bicycle":
            return bicycle_predict(pose, u0, u1, self.wheelbase, dt)
        if self.name == "ackermann":
            return ackermann_predict(pose, u0, u1, self.wheelbase, self.encoder_offset, dt)
        return unicycle_predict(pose, u0, u1, dt)

    def jacobians(self, pose: np.ndarray, u0: float, u1: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self.name == "bicycle":
            return bicycle_jacobians(pose, u0, u1, self.wheelbase, dt)
        if self.name == "ackermann":
            return ackermann_jacobians(pose, u0, u1, self.wheelbase, self.encoder_offset, dt)
        return unicycle_jacobians(pose, u0, u1, dt)


def control_calibration(
    speed_scale: float, turn_scale: float, steer_offset_deg: float = 0.0
) -> tuple[np.ndarray, np.ndarray | None] | None:
    """The (scale, offset) a filter applies to each control, ``u · scale + offset``; None for the
    identity, and offset None when zero (so an uncalibrated control keeps its exact bits)."""
    if (speed_scale, turn_scale, steer_offset_deg) == (1.0, 1.0, 0.0):
        return None
    offset = None if steer_offset_deg == 0.0 else np.array([0.0, math.radians(steer_offset_deg)])
    return np.array([speed_scale, turn_scale], dtype=np.float64), offset


def calibrate_controls(us: np.ndarray, calibration: tuple[np.ndarray, np.ndarray | None] | None) -> np.ndarray:
    """Controls (..., 2) through :func:`control_calibration`'s (scale, offset)."""
    if calibration is None:
        return us
    scale, offset = calibration
    out = us * scale
    return out if offset is None else out + offset


def rotate_bearings(scan: dict, yaw_deg: float) -> dict:
    """A scan's observations in the vehicle's orientation, for a sensor mounted ``yaw_deg`` left of
    the heading: every bearing plus the yaw, wrapped; the scan itself for no yaw."""
    if yaw_deg == 0.0 or not len(scan["z"]):
        return scan
    z = np.array(scan["z"], dtype=np.float64, copy=True)
    z[:, 1] = wrap(z[:, 1] + math.radians(yaw_deg))
    return {**scan, "z": z}
