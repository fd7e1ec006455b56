"""Mapper math: every particle's landmark EKFs, as a struct of arrays. No I/O.

means (M, C, 2) and covariances (M, C, 2, 2) with C >= the landmarks seen so far (capacity
doubles as needed); ``slot`` maps a landmark id to its column. Data association is known, so
every particle has seen the same landmarks and one slot table serves all particles. Resampling
reorders rows by ancestor index, lazily (``LandmarkMaps``); no two particles ever share memory.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common import kernels as K
from swarmslam.common.models import inverse_observe
from swarmslam.services.mapper.ekf import EkfUpdate, ekf_update

KNOWN_MAP_VARIANCE = 1e-10  # m², "negligible": the known-map mode measures the pose filter alone


HISTORY_FACTOR = 6  # all columns are brought up to date once (resamplings pending)² ≥ this × map size
HISTORY_MIN = 8


class LandmarkMaps:
    """Every particle's landmark EKFs: means (M, C, 2), covariances (M, C, 2, 2), one slot table.

    **Lazy resampling.** ``reorder`` does not copy the maps: it appends the ancestor indices to a
    history, and a column (landmark) is brought up to date only when it is next read or written,
    through the composition of the ancestor arrays since it was last current (row i now is row
    a_g[a_g+1[... a_now-1[i]]] of generation g). A scan so costs what its re-observed landmarks cost,
    not the whole map's copy. With h resamplings pending, composing costs about h·M per touched
    group and a full copy about 6·C·M, so all columns are brought up to date (one full copy) once
    h² ≥ ``HISTORY_FACTOR`` · C (and h ≥ ``HISTORY_MIN``): both parts then cost about √C per scan
    instead of C. The values are exactly those an eager copy gives.
    ``means`` and ``covs`` as attributes are always current.
    """

    def __init__(self, particles: int, capacity: int = 16) -> None:
        self.particles = particles
        self.slot: dict[int, int] = {}
        self.ids: list[int] = []
        self._sorted_ids = np.zeros(0, dtype=np.int64)  # the slot table as sorted arrays, for lookups
        self._sorted_slots = np.zeros(0, dtype=np.int64)
        self._means = np.zeros((particles, capacity, 2))
        self._covs = np.zeros((particles, capacity, 2, 2))
        self._history: list[np.ndarray] = []
        self._base = 0  # resampling count of _history[0]
        self._gen = np.zeros(capacity, dtype=np.int64)  # resampling count each column is current at

    @property
    def means(self) -> np.ndarray:
        self._bring_all()
        return self._means

    @property
    def covs(self) -> np.ndarray:
        self._bring_all()
        return self._covs

    @property
    def size(self) -> int:
        return len(self.ids)

    @property
    def capacity(self) -> int:
        """Columns allocated (at least ``size``; doubles as landmarks are added)."""
        return int(self._means.shape[1])

    @property
    def generation(self) -> int:
        """Resamplings so far."""
        return self._base + len(self._history)

    def _lookup(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slot of each id (meaningless where not found) and which ids the map holds, vectorised."""
        ids = np.asarray(ids, dtype=np.int64)
        if not len(self._sorted_ids):
            return np.zeros(len(ids), dtype=np.int64), np.zeros(len(ids), dtype=bool)
        pos = np.minimum(np.searchsorted(self._sorted_ids, ids), len(self._sorted_ids) - 1)
        return self._sorted_slots[pos], self._sorted_ids[pos] == ids

    def split(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row indices of ``ids`` already in the map and of the new ones, in scan order."""
        _, found = self._lookup(ids)
        return np.flatnonzero(found), np.flatnonzero(~found)

    def slots(self, ids: np.ndarray) -> np.ndarray:
        s, found = self._lookup(ids)
        if not found.all():
            raise KeyError(int(np.asarray(ids)[~found][0]))
        return s

    def _bring(self, cols: np.ndarray) -> None:
        """Apply the pending resamplings to columns ``cols`` (lazy resampling, class docstring)."""
        now = self.generation
        stale = np.unique(cols[self._gen[cols] < now])
        if not len(stale):
            return
        rows = np.arange(self.particles)
        g = now
        for gen in np.unique(self._gen[stale])[::-1]:  # newest first: compose the ancestors walking back
            while g > gen:
                rows = self._history[g - 1 - self._base][rows]
                g -= 1
            K.permute_columns(self._means, self._covs, rows, stale[self._gen[stale] == gen])
        self._gen[stale] = now

    def _bring_all(self) -> None:
        if self._history:
            self._bring(np.arange(self.size, dtype=np.int64))
            self._base, self._history = self.generation, []
            self._gen[:] = self._base

    def gather(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every particle's mean (M, K, 2) and covariance (M, K, 2, 2) of landmarks ``ids``."""
        s = self.slots(ids)
        self._bring(s)
        return self._means[:, s], self._covs[:, s]

    def _grow(self, n: int) -> None:
        cap = self._means.shape[1]
        if self.size + n <= cap:
            return
        new_cap = max(2 * cap, self.size + n)
        means = np.zeros((self.particles, new_cap, 2))
        covs = np.zeros((self.particles, new_cap, 2, 2))
        means[:, :cap], covs[:, :cap] = self._means, self._covs
        gen = np.full(new_cap, self.generation, dtype=np.int64)
        gen[:cap] = self._gen
        self._means, self._covs, self._gen = means, covs, gen

    def insert(self, ids: np.ndarray, means: np.ndarray, covs: np.ndarray) -> None:
        """Add landmarks ``ids`` with per-particle means (M, n, 2) and covariances (M, n, 2, 2)."""
        self._grow(len(ids))
        start = self.size
        new = np.asarray(ids, dtype=np.int64)
        _, present = self._lookup(new)
        for j, lid in enumerate(new.tolist()):
            self.slot[lid] = start + j
            self.ids.append(lid)
        if present.any() or len(np.unique(new)) < len(new):  # ids seen again: rebuild from the dict
            keys = np.fromiter(self.slot.keys(), dtype=np.int64, count=len(self.slot))
            vals = np.fromiter(self.slot.values(), dtype=np.int64, count=len(self.slot))
            order = np.argsort(keys)
            self._sorted_ids, self._sorted_slots = keys[order], vals[order]
        else:  # the usual case: merge the new ids into the sorted table
            order = np.argsort(new)
            pos = np.searchsorted(self._sorted_ids, new[order])
            self._sorted_ids = np.insert(self._sorted_ids, pos, new[order])
            self._sorted_slots = np.insert(self._sorted_slots, pos, start + order)
        self._means[:, start : start + len(ids)] = means
        self._covs[:, start : start + len(ids)] = covs
        self._gen[start : start + len(ids)] = self.generation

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
        self._bring(s)
        upd = ekf_update(self._means[:, s], self._covs[:, s], poses, z, r, gate)
        self._means[:, s] = upd.mean
        self._covs[:, s] = upd.cov
        return upd

    def reorder(self, ancestors: np.ndarray) -> None:
        """Resample: particle i's maps become copies of particle ancestors[i]'s (applied lazily)."""
        self._history.append(np.array(ancestors, dtype=np.int64))
        h = len(self._history)
        if h >= HISTORY_MIN and h * h >= HISTORY_FACTOR * self.size:
            self._bring_all()

    def estimate(self, ids: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weighted mixture mean (K, 2) and covariance (K, 2, 2) of landmarks ``ids`` over particles."""
        mu, cov = self.gather(ids)
        return K.mixture_moments(mu, cov, np.ascontiguousarray(w, dtype=np.float64))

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
    gated_weight = fm.weighted_sum(w, ~upd.fused)  # (K,): weight of the particles that gated each measurement
    return {"gated": int(np.sum(gated_weight > 0.5)), "gated_pairs": int(np.sum(~upd.fused))}
