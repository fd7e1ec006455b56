"""Per-particle landmark maps for unknown data association (``--association ml``). No I/O.

Each particle owns its map: labels (M, C) (-1 marks a free column), means (M, C, 2), covariances
(M, C, 2, 2) and existence evidence (M, C). Particles hold different landmarks in different
columns; a label (``common.association.new_label``) names a landmark across the particles of one
lineage. The pose filter decides the association (``particles.assoc``); this module applies it:
EKF updates of the associated pairs, new landmarks, existence evidence, removals, resampling
(docs/architecture.md, "Unknown data association").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmslam.common import kernels as K
from swarmslam.common.association import NEW, REJECTED, in_view, new_label
from swarmslam.common.models import inverse_observe, turned_poses


@dataclass
class Prior:
    """What the map prior of one scan sent: each particle's columns (M, K) (-1 padding) near its pose."""

    cols: np.ndarray
    labels: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    seen: np.ndarray  # (M, K) sim time each landmark was last associated in agreement (or created)


@dataclass
class Applied:
    """What applying one scan's association did: counts over all particles, and the pairs updated."""

    rows: np.ndarray  # (P,) particle of each updated pair
    cols: np.ndarray  # (P,) its column
    labels: np.ndarray  # (P,) its label
    obs: np.ndarray  # (P,) the observation
    innovation: np.ndarray  # (P, 2)
    s: np.ndarray  # (P, 2, 2)
    hph: np.ndarray  # (P, 2, 2)
    new: np.ndarray  # (M,) landmarks added per particle
    associated: np.ndarray  # (M,)
    rejected: np.ndarray  # (M,)
    removed: np.ndarray  # (M,)


class AssociatedMaps:
    """Every particle's own landmark map (module docstring)."""

    def __init__(self, particles: int, capacity: int = 16) -> None:
        self.particles = particles
        self.labels = np.full((particles, capacity), -1, dtype=np.int64)
        self.means = np.zeros((particles, capacity, 2))
        self.covs = np.zeros((particles, capacity, 2, 2))
        self.evidence = np.zeros((particles, capacity))
        self.seen = np.zeros((particles, capacity))
        self.last_t: float | None = None  # the sim time of the last scan applied

    @property
    def capacity(self) -> int:
        return int(self.labels.shape[1])

    def sizes(self) -> np.ndarray:
        """Landmarks per particle (M,)."""
        return np.sum(self.labels >= 0, axis=1)

    def prior(self, poses: np.ndarray, radius: float, t: float = 0.0, grow: float = 0.0, cap: float = 0.0) -> Prior:
        """Each particle's landmarks near its pose (M, 3), padded to the largest count: within ``radius``,
        widened for a landmark last seen Δt before ``t`` by ``grow`` · √Δt metres, at most ``cap``."""
        cols = K.near_columns(
            self.means,
            self.labels,
            np.ascontiguousarray(poses, dtype=np.float64),
            float(radius),
            self.seen,
            float(t),
            float(grow),
            float(cap),
        )
        rows = np.arange(self.particles)[:, None]
        safe = np.maximum(cols, 0)
        valid = cols >= 0
        labels = np.where(valid, self.labels[rows, safe], -1)
        mean = np.where(valid[..., None], self.means[rows, safe], 0.0)
        cov = np.where(valid[..., None, None], self.covs[rows, safe], 0.0)
        seen = np.where(valid, self.seen[rows, safe], 0.0)
        return Prior(cols, labels, mean, cov, seen)

    def _free_columns(self, need: np.ndarray) -> np.ndarray:
        """For each particle, its first ``need[i]`` free columns in order (M, max need), growing as needed."""
        most = int(need.max(initial=0))
        free_count = np.sum(self.labels < 0, axis=1)
        short = int(np.max(need - free_count, initial=0))
        if short > 0:
            self._grow(self.capacity + short)
        out = np.full((self.particles, most), -1, dtype=np.int64)
        for i in np.flatnonzero(need):
            out[i, : need[i]] = np.flatnonzero(self.labels[i] < 0)[: need[i]]
        return out

    def _grow(self, at_least: int) -> None:
        cap = max(2 * self.capacity, at_least)
        m, c = self.particles, self.capacity
        labels = np.full((m, cap), -1, dtype=np.int64)
        means, covs, ev, seen = np.zeros((m, cap, 2)), np.zeros((m, cap, 2, 2)), np.zeros((m, cap)), np.zeros((m, cap))
        labels[:, :c], means[:, :c], covs[:, :c], ev[:, :c] = self.labels, self.means, self.covs, self.evidence
        seen[:, :c] = self.seen
        self.labels, self.means, self.covs, self.evidence, self.seen = labels, means, covs, ev, seen

    def apply(
        self,
        prior: Prior,
        assoc: np.ndarray,
        poses: np.ndarray,
        z: np.ndarray,
        r: np.ndarray,
        scan: int,
        *,
        t: float,
        hit: float,
        miss: float,
        max_range: float,
        fov_deg: float,
        view_margin: float,
        fov_yaw_deg: float = 0.0,
        agreed: np.ndarray | None = None,
    ) -> Applied:
        """Apply the pose filter's association ``assoc`` (M, n) for observations ``z`` (n, 2) seen from
        ``poses`` (M, 3): update associated landmarks, add new ones, count evidence, remove the
        landmarks whose evidence fell to zero or below. The sensor's field is centred ``fov_yaw_deg``
        left of the poses' heading (its mount's yaw). An associated landmark counts as seen at ``t``
        (its drift widening starts again) where ``agreed`` (M, n) says the pair passed the gate
        without the widening (None: every pair); elsewhere its age stays what it was at the last
        scan: a landmark found again after a loop keeps its wide gate until the particles agree
        with it, and one in view keeps its narrow one. Raises
        ValueError for a label the prior did not hold for that particle (the decision cannot be
        applied)."""
        m, n = assoc.shape
        if m != self.particles or n != len(z):
            raise ValueError(f"association is {assoc.shape}, expected ({self.particles}, {len(z)})")
        hitmask = assoc[:, :, None] == prior.labels[:, None, :]  # (M, n, K)
        hitmask &= (assoc >= 0)[:, :, None]
        found = hitmask.any(axis=2)
        bad = (assoc >= 0) & ~found
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise ValueError(f"particle {i} associates observation {j} with label {assoc[i, j]}, not in its prior")
        if (assoc < REJECTED).any():
            raise ValueError("association entries must be a label, -1 (new) or -2 (rejected)")
        rows, obs = np.nonzero(found)
        kcol = np.argmax(hitmask[rows, obs], axis=1) if len(rows) else np.zeros(0, dtype=np.int64)
        cols = prior.cols[rows, kcol]
        pairs = rows * self.capacity + cols
        if len(np.unique(pairs)) < len(pairs):
            raise ValueError("two observations of one particle are associated with the same landmark")
        c = np.ascontiguousarray
        innov, s = K.ekf_update_pairs(
            self.means, self.covs, rows, cols, c(poses, dtype=np.float64), c(z, dtype=np.float64), obs, c(r)
        )
        self.evidence[rows, cols] += hit
        fresh = np.ones(len(rows), dtype=bool) if agreed is None else agreed[rows, obs]
        self.seen[rows[fresh], cols[fresh]] = t
        if self.last_t is not None and not fresh.all():
            self.seen[rows[~fresh], cols[~fresh]] += t - self.last_t
        self.last_t = t
        # misses: landmarks of the prior in the field of view and not associated
        seen = np.zeros(prior.labels.shape, dtype=bool)
        seen[rows, kcol] = True
        view = (
            in_view(turned_poses(poses, fov_yaw_deg), prior.mean, max_range, fov_deg, view_margin)
            & (prior.labels >= 0)
            & ~seen
        )
        mr, mk = np.nonzero(view)
        self.evidence[mr, prior.cols[mr, mk]] -= miss
        # new landmarks
        is_new = assoc == NEW
        need = is_new.sum(axis=1)
        free = self._free_columns(need)
        nr, nj = np.nonzero(is_new)
        rank = np.cumsum(is_new, axis=1)[nr, nj] - 1
        nc = free[nr, rank]
        if len(nr):
            mu, cov = inverse_observe(poses[nr], z[nj], r)
            self.means[nr, nc], self.covs[nr, nc] = mu, cov
            self.labels[nr, nc] = new_label(scan, nr, nj, self.particles)
            self.evidence[nr, nc] = hit
            self.seen[nr, nc] = t
        dead = (self.labels >= 0) & (self.evidence <= 0.0)
        removed = dead.sum(axis=1)
        self.labels[dead] = -1
        # the map part H Σ Hᵀ of S, for the R adaptation: S - R
        hph = s - r
        return Applied(
            rows,
            cols,
            prior.labels[rows, kcol],
            obs,
            innov,
            s,
            hph,
            need,
            found.sum(axis=1),
            (assoc == REJECTED).sum(axis=1),
            removed,
        )

    def reorder(self, ancestors: np.ndarray) -> None:
        """Resample: particle i's map becomes a copy of particle ancestors[i]'s."""
        a = np.asarray(ancestors, dtype=np.int64)
        self.labels, self.means, self.covs, self.evidence, self.seen = (
            self.labels[a],
            self.means[a],
            self.covs[a],
            self.evidence[a],
            self.seen[a],
        )

    def particle_map(self, i: int, poses: np.ndarray | None = None, radius: float | None = None) -> dict[str, Any]:
        """Particle i's landmarks (all, or those within ``radius`` of ``poses[i]``), in column order."""
        keep = self.labels[i] >= 0
        if radius is not None and poses is not None:
            d = self.means[i] - poses[i, :2]
            keep &= d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= radius * radius
        cols = np.flatnonzero(keep)
        return {
            "labels": self.labels[i, cols].copy(),
            "mean": self.means[i, cols].copy(),
            "cov": self.covs[i, cols].copy(),
            "evidence": self.evidence[i, cols].copy(),
        }

    def state(self) -> dict[str, Any]:
        return {
            "labels": self.labels.copy(),
            "means": self.means.copy(),
            "covs": self.covs.copy(),
            "evidence": self.evidence.copy(),
            "seen": self.seen.copy(),
            "last_t": self.last_t,
        }

    def load(
        self,
        labels: np.ndarray,
        means: np.ndarray,
        covs: np.ndarray,
        evidence: np.ndarray,
        seen: np.ndarray,
        last_t: float | None = None,
    ) -> None:
        self.labels, self.means, self.covs = labels.copy(), means.copy(), covs.copy()
        self.evidence, self.seen, self.last_t = evidence.copy(), seen.copy(), last_t
