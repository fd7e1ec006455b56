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

from swarmslam.common.models import innovation, inv2, mahalanobis2, observe_jacobians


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
    """
    zp, _, hf = observe_jacobians(poses[:, None, :], mean)
    hft = np.swapaxes(hf, -1, -2)
    hph = hf @ cov @ hft
    s = hph + r
    s_inv, _ = inv2(s)
    gain = cov @ hft @ s_inv  # eq. 19
    v = innovation(np.broadcast_to(z, zp.shape).copy(), zp)
    new_mean = mean + (gain @ v[..., None])[..., 0]  # eq. 20
    ikh = np.eye(2) - gain @ hf
    new_cov = ikh @ cov @ np.swapaxes(ikh, -1, -2) + gain @ r @ np.swapaxes(gain, -1, -2)  # eq. 21, Joseph form
    new_cov = 0.5 * (new_cov + np.swapaxes(new_cov, -1, -2))
    if gate is None:
        return EkfUpdate(new_mean, new_cov, v, s, hph)
    fused = mahalanobis2(v, s_inv) <= gate
    new_mean = np.where(fused[..., None], new_mean, mean)
    new_cov = np.where(fused[..., None, None], new_cov, cov)
    return EkfUpdate(new_mean, new_cov, v, s, hph, fused)
