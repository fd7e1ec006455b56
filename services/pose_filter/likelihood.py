"""Scan likelihood and fitness of poses given each particle's landmark EKFs (paper eqs. 27, 31).

``ScanObservation`` bundles what one scan brings to the pose filter: the measurements of the
re-observed landmarks and, from the mapper's map prior, every particle's EKF of each of them.
Poses may carry extra leading axes (e.g. candidate poses of a swarm): shape (..., M, 3).

**Outlier gate** (``ScanObservation.gate``, from ``FilterConfig.gate_probability``): a measurement
whose squared Mahalanobis innovation d² = vᵀ Z⁻¹ v at a particle's pose exceeds the χ²₂ quantile γ
is an outlier for that particle. The mapper does not fuse it into that particle's EKF
(``mapper.ekf.ekf_update``), and here its term is capped: d² is replaced by min(d², γ) in the
fitness and the log-likelihood, so a gated term scores the density at the gate's edge. Capping
rather than dropping the term: a particle must not gain weight by being so far off that it gates
a measurement its neighbours explain. Both sides decide from the same numbers: the particles'
poses as published, the map prior's means and covariances (the mapper's EKFs before the update)
and its R, through the same compiled code (``kernels._innovation``, ``kernels._mahalanobis``); and
because the capped term is continuous at d² = γ, a measurement at the gate's edge weighs the same
whichever side of it rounding puts it on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common import kernels as K
from swarmslam.common.models import innovation, observe_jacobians


@dataclass(frozen=True)
class ScanObservation:
    """z (K, 2) measured; mean (M, K, 2) and cov (M, K, 2, 2) per particle; r (2, 2); the χ²₂ gate
    on d² (None: every measurement counts in full; module docstring)."""

    z: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    r: np.ndarray
    gate: float | None = None
    # unknown association: which (particle, observation) pairs have a landmark (M, K); the others
    # (new landmarks, rejected) weigh the new-landmark log-likelihood ``logp0`` (common/association.py)
    used: np.ndarray | None = None
    logp0: float = 0.0

    @property
    def k(self) -> int:
        return int(self.z.shape[0])

    @property
    def k_associated(self) -> int:
        """Observations with a landmark: all of them with known ids, else the median over particles."""
        if self.used is None:
            return self.k
        return int(np.median(self.used.sum(axis=1)))


def innovations(poses: np.ndarray, obs: ScanObservation) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Innovation v (..., M, K, 2), its covariance Z (eq. 18), pose Jacobian Hv and landmark Jacobian Hf."""
    zp, hv, hf = observe_jacobians(poses[..., None, :], obs.mean)
    s = fm.matmul(fm.matmul(hf, obs.cov), np.swapaxes(hf, -1, -2)) + obs.r
    v = innovation(np.broadcast_to(obs.z, zp.shape).copy(), zp)
    return v, s, hv, hf


def scan_terms(poses: np.ndarray, obs: ScanObservation) -> tuple[np.ndarray, np.ndarray]:
    """Fitness (eq. 27) and log-likelihood (eq. 31) of the scan at poses (..., M, 3), each (..., M).

    One compiled loop over poses and landmarks (``kernels.scan_terms``), the gated d² computed by
    the same code as the mapper's EKF update.
    """
    c = np.ascontiguousarray
    flat = c(poses, dtype=np.float64).reshape(-1, 3)
    gate = np.inf if obs.gate is None else float(obs.gate)
    if obs.used is not None:
        fit, ll = K.scan_terms_associated(
            flat, c(obs.z), c(obs.mean), c(obs.cov), c(obs.used), c(obs.r), gate, float(obs.logp0)
        )
    else:
        fit, ll = K.scan_terms(flat, c(obs.z), c(obs.mean), c(obs.cov), c(obs.r), gate)
    return fit.reshape(poses.shape[:-1]), ll.reshape(poses.shape[:-1])


def scan_fitness(poses: np.ndarray, obs: ScanObservation) -> np.ndarray:
    """Sum over re-observed landmarks of the Mahalanobis innovation (eq. 27), shape (..., M)."""
    return scan_terms(poses, obs)[0]


def scan_loglik(poses: np.ndarray, obs: ScanObservation) -> np.ndarray:
    """Log-likelihood of the scan at each pose (eq. 31, summed over landmarks), shape (..., M)."""
    return scan_terms(poses, obs)[1]


def gauss_logpdf3(d: np.ndarray, cov: np.ndarray, jitter: float = 1e-12) -> np.ndarray:
    """Log-density of N(0, cov) at d for stacks d (..., 3), cov (..., 3, 3); heading already wrapped."""
    c = cov + jitter * np.eye(3)
    chol = fm.cholesky3(c)
    y = fm.solve_lower3(chol, d)
    logdet = 2.0 * (fm.log(chol[..., 0, 0]) + fm.log(chol[..., 1, 1]) + fm.log(chol[..., 2, 2]))
    return (
        -0.5 * (y[..., 0] * y[..., 0] + y[..., 1] * y[..., 1] + y[..., 2] * y[..., 2])
        - 1.5 * math.log(2.0 * math.pi)
        - 0.5 * logdet
    )


def sample_gauss3(mean: np.ndarray, cov: np.ndarray, rng: np.random.Generator, jitter: float = 1e-12) -> np.ndarray:
    """One draw per particle from N(mean (M, 3), cov (M, 3, 3))."""
    chol = fm.cholesky3(cov + jitter * np.eye(3))
    e = rng.standard_normal(mean.shape)
    return mean + fm.matvec(chol, e)
