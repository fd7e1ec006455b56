"""Pose samplers, looked up by name with :func:`get_sampler`.

Every sampler has one signature::

    sampler(poses, pv, obs, cfg, rng) -> SampleResult

``poses`` (M, 3) are the predicted particles and ``pv`` (M, 3, 3) the motion covariance
accumulated since the last scan (zeros for samplers that draw motion noise per control step);
``obs`` is the scan's :class:`ScanObservation` with K >= 1 re-observed landmarks. The result holds
the new poses, the log-weight increment (the importance weight of eq. 9 in log space), the
covariance left for the next interval, and per-scan statistics for the particles message.
"""

from __future__ import annotations

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common.config import FilterConfig
from swarmslam.common.models import inv2, mahalanobis2, wrap
from swarmslam.services.pose_filter.likelihood import (
    ScanObservation,
    gauss_logpdf3,
    innovations,
    sample_gauss3,
    scan_loglik,
)
from swarmslam.services.pose_filter.pso import sample_pso
from swarmslam.services.pose_filter.sampling import Sampler, SampleResult, delta_pose


def sample_prior(poses, pv, obs, cfg, rng) -> SampleResult:
    """FastSLAM 1.0: keep the prior samples, weight by the scan likelihood (eq. 12)."""
    return SampleResult(poses.copy(), scan_loglik(poses, obs), pv, {})


def gaussian_proposal(poses: np.ndarray, pv: np.ndarray, obs: ScanObservation) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of FastSLAM 2.0's proposal, landmark by landmark (Bailey's sample_proposal).

    Each landmark is a Kalman update of the pose, relinearised at the running mean. The Kalman form
    equals Bailey's information form (matrix inversion lemma) without inverting a possibly singular Pv.
    With a gate, a landmark whose innovation is an outlier for a particle (d² under the innovation
    covariance Hv Pv Hvᵀ + Z, pose uncertainty included, above the gate) leaves that particle's
    proposal unchanged; the weight then caps its term (likelihood.py).
    """
    xv, p = poses.copy(), pv.copy()
    for k in range(obs.k):
        one = ScanObservation(obs.z[k : k + 1], obs.mean[:, k : k + 1], obs.cov[:, k : k + 1], obs.r)
        v, s, hv, _ = innovations(xv, one)
        v, s, hv = v[:, 0], s[:, 0], hv[:, 0]  # (M, 2), (M, 2, 2), (M, 2, 3)
        pht = fm.matmul(p, np.swapaxes(hv, -1, -2))  # (M, 3, 2)
        t_inv, _ = inv2(fm.matmul(hv, pht) + s)
        gain = fm.matmul(pht, t_inv)
        if obs.used is not None:  # a particle whose observation k has no landmark leaves its proposal
            gain = gain * obs.used[:, k, None, None]
        if obs.gate is not None:
            gain = gain * (mahalanobis2(v, t_inv) <= obs.gate)[:, None, None]
        xv = xv + fm.matvec(gain, v)
        xv[:, 2] = wrap(xv[:, 2])
        p = p - fm.matmul(gain, np.swapaxes(pht, -1, -2))
        p = 0.5 * (p + np.swapaxes(p, -1, -2))
    return xv, p


def sample_fastslam2(poses, pv, obs, cfg, rng) -> SampleResult:
    """FastSLAM 2.0: draw from the Gaussian proposal; weight = likelihood × prior / proposal."""
    mean, cov = gaussian_proposal(poses, pv, obs)
    xs = sample_gauss3(mean, cov, rng)
    xs[:, 2] = wrap(xs[:, 2])
    dlogw = scan_loglik(xs, obs) + gauss_logpdf3(delta_pose(xs, poses), pv) - gauss_logpdf3(delta_pose(xs, mean), cov)
    return SampleResult(xs, dlogw, np.zeros_like(pv), {})


SAMPLERS: dict[str, Sampler] = {"prior": sample_prior, "pso": sample_pso, "fastslam2": sample_fastslam2}


def get_sampler(name: str) -> Sampler:
    """The sampler called ``name`` (prior, pso or fastslam2)."""
    if name not in SAMPLERS:
        raise ValueError(f"unknown sampler {name!r}: use prior, pso or fastslam2")
    return SAMPLERS[name]


def needs_motion_covariance(cfg: FilterConfig) -> bool:
    """True where the sampler draws the pose at the scan from a Gaussian around a noise-free prediction."""
    return cfg.sampler == "fastslam2" or (cfg.sampler == "pso" and cfg.weighting == "corrected")
