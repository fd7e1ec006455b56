"""Landmark EKF update, vectorised over particles and landmarks (paper eqs. 16-21).

``ekf_update`` is the textbook update written once for stacks of 2-D landmarks; the covariance
uses the Joseph form so it stays symmetric positive definite in finite precision. With a χ²₂ gate,
a (particle, landmark) pair whose innovation is an outlier (d² = vᵀ S⁻¹ v above the gate) keeps its
prior: the same decision the pose filter makes when it caps that term of the particle's weight
(pose_filter/likelihood.py explains why both sides agree).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarmslam.common import kernels as K


@dataclass
class EkfUpdate:
    """Posterior mean (..., 2) and covariance (..., 2, 2), the innovation r (..., 2), its covariance
    S = G Σ Gᵀ + R (..., 2, 2) and the map part G Σ Gᵀ (..., 2, 2), for the R adaptation (eqs. 32-33);
    with a gate, ``fused`` (...) says which pairs were updated (None: all were)."""

    mean: np.ndarray
    cov: np.ndarray
    innovation: np.ndarray
    s: np.ndarray
    hph: np.ndarray
    fused: np.ndarray | None = None


def ekf_update(
    mean: np.ndarray, cov: np.ndarray, poses: np.ndarray, z: np.ndarray, r: np.ndarray, gate: float | None = None
) -> EkfUpdate:
    """Update landmark EKFs mean (M, K, 2), cov (M, K, 2, 2) with measurements z (K, 2) from poses (M, 3).

    ``gate`` (a χ²₂ quantile, ``models.gate_threshold``): pairs with vᵀ S⁻¹ v above it keep their prior.
    One compiled loop over the pairs (``kernels.ekf_update``).
    """
    c = np.ascontiguousarray
    gated = gate is not None
    new_mean, new_cov, v, s, hph, fused = K.ekf_update(
        c(mean, dtype=np.float64),
        c(cov, dtype=np.float64),
        c(poses, dtype=np.float64),
        c(z, dtype=np.float64),
        c(r, dtype=np.float64),
        gated,
        float(gate) if gated else np.inf,
    )
    return EkfUpdate(new_mean, new_cov, v, s, hph, fused if gated else None)
