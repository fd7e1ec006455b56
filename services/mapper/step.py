"""Mapper math: every particle's landmark EKFs, as a struct of arrays. No I/O.

means (M, C, 2) and covariances (M, C, 2, 2) with C >= the landmarks seen so far (capacity
doubles as needed); ``slot`` maps a landmark id to its column. Data association is known, so
every particle has seen the same landmarks and one slot table serves all particles. Resampling
reorders rows by ancestor index (a copy: no two particles ever share memory).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarmslam.common.models import inverse_observe
from swarmslam.services.mapper.ekf import EkfUpdate, ekf_update

KNOWN_MAP_VARIANCE = 1e-10  # m², "negligible": the known-map mode measures the pose filter alone


@dataclass
class LandmarkMaps:
    particles: int
    means: np.ndarray = field(init=False)
    covs: np.ndarray = field(init=False)
    slot: dict[int, int] = field(default_factory=dict)
    ids: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.means = np.zeros((self.particles, 16, 2))
        self.covs = np.zeros((self.particles, 16, 2, 2))

    @property
    def size(self) -> int:
        return len(self.ids)

    def split(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row indices of ``ids`` already in the map and of the new ones, in scan order."""
        known = np.array([i for i, lid in enumerate(ids) if int(lid) in self.slot], dtype=np.int64)
        new = np.array([i for i, lid in enumerate(ids) if int(lid) not in self.slot], dtype=np.int64)
        return known, new

    def slots(self, ids: np.ndarray) -> np.ndarray:
        return np.array([self.slot[int(i)] for i in ids], dtype=np.int64)

    def gather(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every particle's mean (M, K, 2) and covariance (M, K, 2, 2) of landmarks ``ids``."""
        s = self.slots(ids)
        return self.means[:, s], self.covs[:, s]

    def _grow(self, n: int) -> None:
        cap = self.means.shape[1]
        if self.size + n <= cap:
            return
        new_cap = max(2 * cap, self.size + n)
        means = np.zeros((self.particles, new_cap, 2))
        covs = np.zeros((self.particles, new_cap, 2, 2))
        means[:, :cap], covs[:, :cap] = self.means, self.covs
        self.means, self.covs = means, covs

    def insert(self, ids: np.ndarray, means: np.ndarray, covs: np.ndarray) -> None:
        """Add landmarks ``ids`` with per-particle means (M, n, 2) and covariances (M, n, 2, 2)."""
        self._grow(len(ids))
        start = self.size
        for j, lid in enumerate(ids):
            self.slot[int(lid)] = start + j
            self.ids.append(int(lid))
        self.means[:, start : start + len(ids)] = means
        self.covs[:, start : start + len(ids)] = covs

    def add_observed(self, ids: np.ndarray, poses: np.ndarray, z: np.ndarray, r: np.ndarray) -> None:
        """Initialise new landmarks from measurements z (n, 2) seen from poses (M, 3) (Bailey's add_feature)."""
        mu, cov = inverse_observe(poses[:, None, :], z[None], r)
        self.insert(ids, mu, cov)

    def add_known(self, ids: np.ndarray, positions: np.ndarray) -> None:
        """Seed landmarks at their true positions with negligible covariance (``--known-map``)."""
        m, n = self.particles, len(ids)
        self.insert(
            ids, np.broadcast_to(positions, (m, n, 2)), np.broadcast_to(KNOWN_MAP_VARIANCE * np.eye(2), (m, n, 2, 2))
        )

    def update(
        self, ids: np.ndarray, poses: np.ndarray, z: np.ndarray, r: np.ndarray, gate: float | None = None
    ) -> EkfUpdate:
        """EKF-update landmarks ``ids`` of every particle with measurements z (K, 2) from poses (M, 3);
        with ``gate``, outlier pairs keep their prior (``ekf_update``)."""
        s = self.slots(ids)
        upd = ekf_update(self.means[:, s], self.covs[:, s], poses, z, r, gate)
        self.means[:, s] = upd.mean
        self.covs[:, s] = upd.cov
        return upd

    def reorder(self, ancestors: np.ndarray) -> None:
        """Resample: particle i's maps become copies of particle ancestors[i]'s."""
        self.means = self.means[ancestors]
        self.covs = self.covs[ancestors]

    def estimate(self, ids: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weighted mixture mean (K, 2) and covariance (K, 2, 2) of landmarks ``ids`` over particles."""
        mu, cov = self.gather(ids)
        mean = np.einsum("m,mkd->kd", w, mu)
        d = mu - mean
        c = np.einsum("m,mkij->kij", w, cov) + np.einsum("m,mki,mkj->kij", w, d, d)
        return mean, c

    def state(self) -> dict[str, Any]:
        n = self.size
        return {
            "ids": np.array(self.ids, dtype=np.int64),
            "means": self.means[:, :n].copy(),
            "covs": self.covs[:, :n].copy(),
        }


def gate_counts(upd: EkfUpdate, w: np.ndarray) -> dict[str, int]:
    """A gated update's counts: ``gated``, the measurements that particles holding more than half
    the weight ``w`` (M,) did not fuse, and ``gated_pairs``, the (particle, landmark) pairs not fused."""
    assert upd.fused is not None
    gated_weight = w @ ~upd.fused  # (K,): weight of the particles that gated each measurement
    return {"gated": int(np.sum(gated_weight > 0.5)), "gated_pairs": int(np.sum(~upd.fused))}
