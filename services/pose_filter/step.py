"""Pose filter math: prediction, sampling at scans, weighting and resampling. No I/O.

The pose filter owns the particles' poses and log-weights; the landmark EKFs live in the
mapper and reach it as a map prior each scan (docs/architecture.md, "The per-scan handshake"). Arrays are a struct of arrays:
poses (M, 3), log-weights (M,), accumulated motion covariance (M, 3, 3).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common import kernels as K
from swarmslam.common.association import log_p0
from swarmslam.common.config import FilterConfig, Scenario
from swarmslam.common.models import (
    MotionModel,
    calibrate_controls,
    control_calibration,
    gate_threshold,
    sensor_jacobian,
    sensor_poses,
    vehicle_poses,
    wrap,
)
from swarmslam.common.rng import POSE_PREDICT, POSE_RESAMPLE, POSE_SCAN, step_rng
from swarmslam.services.pose_filter import weights as W
from swarmslam.services.pose_filter.likelihood import ScanObservation, sample_gauss3
from swarmslam.services.pose_filter.resampling import RESAMPLERS
from swarmslam.services.pose_filter.samplers import get_sampler, needs_motion_covariance


@dataclass
class ScanResult:
    """What one scan did: poses and log-weights before resampling, ancestors, statistics."""

    poses: np.ndarray
    logw: np.ndarray
    ancestors: np.ndarray
    resampled: bool
    neff: float
    stats: dict[str, Any]


class PoseFilter:
    """Particles over the vehicle pose, advanced by controls and corrected by scans."""

    def __init__(
        self,
        fcfg: FilterConfig,
        scenario: Scenario,
        seed: int,
        start_pose: np.ndarray,
        motion: MotionModel,
        sensor_offset: np.ndarray | None = None,
    ):
        m = fcfg.particles
        self.cfg = fcfg
        self.seed = int(seed)
        self.motion = motion
        self.q = scenario.q_filter()
        self.q_chol = fm.cholesky2(self.q)
        self.q_rate = scenario.q_rate()  # per unit time (unicycle odometry), else None: q per step
        self.q_rate_sqrt = None if self.q_rate is None else np.sqrt(self.q_rate)  # diagonal: its Cholesky factor
        self.u_cal = control_calibration(scenario.speed_scale, scenario.turn_scale, scenario.steer_offset_deg)
        self.gate = gate_threshold(fcfg.gate_probability)
        self.poses = np.tile(np.asarray(start_pose, dtype=np.float64), (m, 1))
        self.logw = np.full(m, -math.log(m))
        self.pv = np.zeros((m, 3, 3))
        self.with_cov = needs_motion_covariance(fcfg)
        self.sampler = get_sampler(fcfg.sampler)
        self.resampler = RESAMPLERS["systematic"]
        self.scans = 0
        self._weight_terms: tuple[np.ndarray, np.ndarray, int, float] | None = None  # see estimate()
        self._interval_rng: np.random.Generator | None = None
        # the sensor's mount in the vehicle frame (None: at the pose): observations are taken from
        # the sensor's pose, so samplers work on sensor poses and the results map back exactly
        off = None if sensor_offset is None else np.asarray(sensor_offset, dtype=np.float64)
        self.sensor_offset = None if off is None or not np.any(off != 0.0) else off
        self.logp0 = log_p0(scenario.r_filter(), fcfg.association_probability)
        self.assoc_d2 = -2.0 * math.log1p(-fcfg.association_probability)
        self.new_d2 = -2.0 * math.log1p(-fcfg.new_landmark_probability)

    # -- unknown association --------------------------------------------------------------------
    def associate(
        self,
        z: np.ndarray,
        labels: np.ndarray,
        mean: np.ndarray,
        cov: np.ndarray,
        r: np.ndarray,
        age: np.ndarray | None = None,
    ) -> tuple[ScanObservation, np.ndarray, np.ndarray | None]:
        """Each particle's association of observations ``z`` (n, 2) with its prior landmarks
        (``labels`` (M, K), -1 padding; ``mean``, ``cov``) at its predicted pose, with the motion
        covariance where the sampler keeps one (FastSLAM 2.0's proposal, corrected PSO).

        With ``association_pose_spread`` the particle set's weighted pose covariance is added to
        every particle's S for the association (not for the weights): FastSLAM 1.0's particles
        carry no pose uncertainty of their own, and at a loop closure the drift of the whole set
        can be many σ of R, so without it every old landmark would be re-created as new.

        Returns the scan observation for the sampler (per particle, observation j's landmark),
        ``assoc`` (M, n): the landmark's label, NEW or REJECTED (common/association.py), and
        ``agreed`` (M, n): the pair passes the gate without the drift widening too (the mapper then
        restarts the landmark's age; at a loop closure the first association does not bring the
        particles to the old landmark yet, and the next scans need the wide gate as well); None
        without ``association_hold_drift``: every association restarts the age.
        """
        c = np.ascontiguousarray
        m, n = len(self.poses), len(z)
        poses, pv = self._to_sensor(self.poses, self.pv if self.with_cov else np.zeros((m, 3, 3)))
        if self.cfg.association_pose_spread:  # the particle set's spread: how far the map may be off
            _, spread = K.pose_moments(poses, W.weights(self.logw))
            pv = pv + spread
        cov_assoc = cov
        if age is not None and self.cfg.association_drift > 0.0:  # a landmark out of sight for long
            drift = self.cfg.association_drift**2 * np.maximum(age, 0.0)
            cov_assoc = cov + drift[..., None, None] * np.eye(2)
        col, _, agreed = K.associate(
            c(poses),
            c(z, dtype=np.float64),
            c(mean),
            c(cov_assoc),
            c(cov),
            c(labels >= 0),
            c(r),
            c(pv),
            self.assoc_d2,
            self.new_d2,
        )
        used = col >= 0
        rows = np.arange(m)[:, None]
        safe = np.maximum(col, 0)
        if mean.shape[1] == 0:  # no landmark near any particle: every observation is new
            lm_mean, lm_cov = np.zeros((m, n, 2)), np.broadcast_to(np.eye(2), (m, n, 2, 2)).copy()
            assoc = col
        else:
            lm_mean = np.where(used[..., None], mean[rows, safe], 0.0)
            lm_cov = np.where(used[..., None, None], cov[rows, safe], np.eye(2))
            assoc = np.where(used, labels[rows, safe], col)
        obs = ScanObservation(c(z, dtype=np.float64), lm_mean, lm_cov, r, used=used, logp0=self.logp0)
        return obs, assoc, agreed if self.cfg.association_hold_drift else None

    # -- control step -------------------------------------------------------------------------
    def predict(self, u: np.ndarray, dt: float) -> None:
        """Advance every particle by control ``u`` over ``dt``.

        FastSLAM 1.0 and the paper's PSO draw each particle's own control noise (Bailey's
        SWITCH_PREDICT_NOISE = 1); Gaussian-proposal samplers move the mean noise-free and
        accumulate the motion covariance Pv = Gv Pv Gvᵀ + Gu Q Guᵀ instead. The control is first
        calibrated as the scenario says (speed_scale, turn_scale, steer_offset_deg) when it does.
        """
        if not self.with_cov:
            self.predict_steps(np.array(u, dtype=np.float64)[None], np.array([dt], dtype=np.float64), np.zeros(1, bool))
            return
        u = calibrate_controls(u, self.u_cal)
        q, _ = self._control_noise(u, dt)
        self.poses, self.pv = K.predict_with_covariance(
            self.poses,
            self.pv,
            float(u[0]),
            float(u[1]),
            q,
            self.motion.code,
            self.motion.wheelbase,
            float(dt),
            self.motion.encoder_offset,
        )

    def predict_steps(self, us: np.ndarray, dts: np.ndarray, estimate: np.ndarray) -> list[dict[str, Any] | None]:
        """``predict`` by each control of ``us`` (k, 2) over ``dts`` (k,) in turn, and the estimate
        after each step where ``estimate`` (k,) says so (else None). For the samplers that draw
        control noise, the k steps are one kernel call; the bits equal k calls of ``predict`` and
        ``estimate`` (the same draws from the interval's generator, the same arithmetic)."""
        if self.with_cov:
            out: list[dict[str, Any] | None] = []
            for u, dt, want in zip(us, dts, estimate, strict=True):
                self.predict(u, float(dt))
                out.append(self.estimate() if want else None)
            return out
        k = len(us)
        us = calibrate_controls(us, self.u_cal)
        chols = np.empty((k, 2, 2))
        for j in range(k):
            chols[j] = self._control_noise(us[j], float(dts[j]))[1]
        if self._interval_rng is None:  # one generator per interval between scans, seeded by its index
            self._interval_rng = step_rng(self.seed, POSE_PREDICT, self.scans)
        normals = self._interval_rng.standard_normal((k, len(self.poses), 2))
        w, best, neff = self._terms()
        self.poses, means, covs, bests = K.predict_noisy_steps(
            self.poses,
            us,
            normals,
            chols,
            self.motion.code,
            self.motion.wheelbase,
            dts,
            self.motion.encoder_offset,
            w,
            best,
            estimate,
        )
        return [
            {"mean": means[j], "cov": covs[j], "best": bests[j], "neff": neff} if estimate[j] else None
            for j in range(k)
        ]

    def _control_noise(self, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The control noise covariance of this step and its Cholesky factor, both (2, 2).

        Q per step (Bailey) unless the scenario gives noise per unit time: then Q = q_rate / dt, so
        the pose error Gu Q Guᵀ of the step grows like q_rate · dt for the unicycle (Gu ∝ dt), and
        zero while the command is zero (a robot told to stand still does not drift).
        """
        if self.q_rate is None:
            return self.q, self.q_chol
        assert self.q_rate_sqrt is not None
        if dt <= 0.0 or not np.any(u != 0.0):
            return np.zeros((2, 2)), np.zeros((2, 2))
        return self.q_rate / dt, self.q_rate_sqrt / np.sqrt(dt)

    # -- scan ---------------------------------------------------------------------------------
    def update(self, obs: ScanObservation, n_new: int) -> ScanResult:
        """Sample and weight the particles with the scan, then resample when Neff < fraction·M."""
        m = len(self.poses)
        rng = step_rng(self.seed, POSE_SCAN, self.scans)
        if self.gate is not None:
            obs = dataclasses.replace(obs, gate=self.gate)
        neff_before = W.neff(self.logw)
        stats: dict[str, Any] = {"reobserved": obs.k, "new": n_new}
        if obs.k > 0:
            poses, pv = self._to_sensor(self.poses, self.pv)
            res = self.sampler(poses, pv, obs, self.cfg, rng)
            self.poses, self.pv = self._to_vehicle(res.poses, res.pv)
            self.logw = W.normalise(self.logw + res.dlogw)
            stats.update(res.stats)
        elif self.with_cov and n_new > 0:  # only new landmarks: draw from the motion prior (Bailey)
            self.poses = sample_gauss3(self.poses, self.pv, rng)
            self.poses[:, 2] = wrap(self.poses[:, 2])
            self.pv = np.zeros_like(self.pv)
        neff = W.neff(self.logw)
        stats["neff_before"] = neff_before
        stats["neff_after"] = neff
        poses, logw = self.poses.copy(), self.logw.copy()
        resampled = obs.k > 0 and neff < self.cfg.resample_fraction * m
        if resampled:
            anc = self.resampler(W.weights(self.logw), step_rng(self.seed, POSE_RESAMPLE, self.scans))
            self.poses = self.poses[anc]
            self.pv = self.pv[anc]
            self.logw = np.full(m, -math.log(m))
        else:
            anc = np.arange(m, dtype=np.int64)
        self.scans += 1
        self._interval_rng = None
        return ScanResult(poses, logw, anc, bool(resampled), neff, stats)

    def _to_sensor(self, poses: np.ndarray, pv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vehicle poses and motion covariances as the sensor's (J Pv Jᵀ); unchanged without a mount."""
        if self.sensor_offset is None:
            return poses, pv
        j = sensor_jacobian(poses, self.sensor_offset)
        return sensor_poses(poses, self.sensor_offset), fm.matmul(fm.matmul(j, pv), np.swapaxes(j, -1, -2))

    def _to_vehicle(self, poses: np.ndarray, pv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of ``_to_sensor``."""
        if self.sensor_offset is None:
            return poses, pv
        j = sensor_jacobian(poses, self.sensor_offset, inverse=True)
        return vehicle_poses(poses, self.sensor_offset), fm.matmul(fm.matmul(j, pv), np.swapaxes(j, -1, -2))

    # -- estimate -----------------------------------------------------------------------------
    def estimate(self) -> dict[str, Any]:
        """The current particles' weighted mean (circular for heading), covariance, best particle and
        Neff. The log-weights change only at scans (every update assigns a new array), so their
        exponentials, best index and Neff are kept for the control steps between: at 10,000
        particles that exponential was 6 % of a run."""
        return estimate_with(self.poses, *self._terms())

    def _terms(self) -> tuple[np.ndarray, int, float]:
        """``weight_terms`` of the current log-weights, computed once per scan (``estimate``)."""
        terms = self._weight_terms
        if terms is None or terms[0] is not self.logw:
            terms = self._weight_terms = (self.logw, *weight_terms(self.logw))
        return terms[1:]


def weight_terms(logw: np.ndarray) -> tuple[np.ndarray, int, float]:
    """Normalised log-weights' weights, the index of the best particle, and Neff."""
    w = W.weights(logw)
    return w, int(np.argmax(logw)), float(1.0 / fm.dot(w, w))


def estimate_with(poses: np.ndarray, w: np.ndarray, best: int, neff: float) -> dict[str, Any]:
    """The estimate from the poses and their weight terms (``weight_terms``)."""
    mean, cov = K.pose_moments(poses, w)
    return {"mean": mean, "cov": cov, "best": poses[best].copy(), "neff": neff}


def pose_estimate(poses: np.ndarray, logw: np.ndarray) -> dict[str, Any]:
    """Weighted particle mean and covariance (heading deviations wrapped about the circular mean)."""
    return estimate_with(poses, *weight_terms(logw))
