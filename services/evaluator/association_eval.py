"""Scoring unknown data association (``--association ml``): where observations went, and the map.

Landmarks estimated without ids have labels, not true ids. Where the source knows the true id of
each observation (a simulator, MRCLAM's barcodes) each label gets the true id that most of the
observations associated to it carry; every observation the filter accepted is then classified by
where it went. The final map is matched to the true landmarks by an optimal assignment within a
gate, so that real data without ids is scored too. No I/O.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarmslam.common.association import NEW, REJECTED, new_label

MATCH_GATE_M = 2.0  # an estimated landmark farther than this from every true one is spurious
DUPLICATE_RADIUS_M = 1.0  # two estimated landmarks closer than this count as duplicates
CLUSTER_RADIUS_M = 0.5  # true landmarks closer than this (transitively) form a cluster


def clusters(truth: dict[int, np.ndarray], radius: float = CLUSTER_RADIUS_M) -> dict[int, int]:
    """Each true landmark's cluster: connected components of the 'closer than ``radius``' graph."""
    ids = sorted(truth)
    parent = {i: i for i in ids}

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    pts = np.array([truth[i] for i in ids]).reshape(-1, 2)
    for a in range(len(ids)):
        d = np.sqrt(np.sum((pts[a + 1 :] - pts[a]) ** 2, axis=1))
        for b in np.flatnonzero(d < radius):
            parent[root(ids[a + 1 + b])] = root(ids[a])
    return {i: root(i) for i in ids}


@dataclass
class AssociationScorer:
    """The highest-weight particle's decisions, scan by scan, against the observations' true ids."""

    particles: int
    votes: dict[int, Counter] = field(default_factory=dict)  # label -> true ids of its observations
    accepted: list[tuple[int, int]] = field(default_factory=list)  # (label, true id)
    created: list[tuple[int, int]] = field(default_factory=list)  # (label, true id) of new landmarks
    rejected: int = 0
    clutter_accepted: int = 0
    clutter_new: int = 0
    observations: int = 0

    def add(self, scan: int, best: int, assoc: np.ndarray, true_ids: np.ndarray) -> None:
        """One scan: the best particle's ``assoc`` (n,) and the observations' true ids (n,; -1 clutter)."""
        for j, (a, t) in enumerate(zip(assoc.tolist(), true_ids.tolist(), strict=True)):
            self.observations += 1
            if a == REJECTED:
                self.rejected += 1
                continue
            label = int(new_label(scan, best, j, self.particles)) if a == NEW else a
            if t < 0:
                if a == NEW:
                    self.clutter_new += 1
                else:
                    self.clutter_accepted += 1
                continue
            self.votes.setdefault(label, Counter())[t] += 1
            (self.created if a == NEW else self.accepted).append((label, t))

    def labels(self) -> dict[int, int]:
        """Each label's true id: the most common among its observations (ties: the lower id)."""
        return {lab: min(c.items(), key=lambda kv: (-kv[1], kv[0]))[0] for lab, c in self.votes.items()}

    def summary(self, truth: dict[int, np.ndarray], final_labels: np.ndarray) -> dict[str, Any]:
        """Fractions of accepted observations by where they went, and the final map's landmarks by
        their true id: seen once only (unlabelled), or sharing their true id with another."""
        lab = self.labels()
        cl = clusters(truth)
        own = cluster = wrong = 0
        for label, t in self.accepted:
            got = lab[label]
            if got == t:
                own += 1
            elif cl.get(got) is not None and cl.get(got) == cl.get(t):
                cluster += 1
            else:
                wrong += 1
        final = [int(x) for x in final_labels if int(x) in lab]
        per_id = Counter(lab[x] for x in final)
        n = max(len(self.accepted), 1)
        return {
            "association_observations": self.observations,
            "association_accepted": len(self.accepted),
            "association_own_fraction": own / n,
            "association_cluster_fraction": cluster / n,
            "association_wrong_fraction": wrong / n,
            "association_error_rate": wrong / n,
            "association_new": len(self.created),
            "association_rejected": self.rejected,
            "association_clutter_accepted": self.clutter_accepted,
            "association_clutter_new": self.clutter_new,
            "final_map_seen_once": sum(1 for x in final if sum(self.votes[x].values()) <= 1),
            "final_map_duplicates": sum(c - 1 for c in per_id.values() if c > 1),
            "final_map_unscored": int(len(final_labels) - len(final)),  # never associated by a best particle
        }


def match_map(est: np.ndarray, truth: dict[int, np.ndarray], gate: float = MATCH_GATE_M) -> dict[str, Any]:
    """Optimal one-to-one assignment of estimated landmarks (N, 2) to true ones within ``gate``:
    the RMS error of the matched pairs, and how many estimates are spurious or duplicates."""
    ids = sorted(truth)
    tru = np.array([truth[i] for i in ids]).reshape(-1, 2)
    est = np.asarray(est, dtype=np.float64).reshape(-1, 2)
    out: dict[str, Any] = {"landmarks_mapped": len(est)}
    if len(est) and len(tru):
        d = np.sqrt(((est[:, None, :] - tru[None, :, :]) ** 2).sum(axis=2))
        cost = np.where(d <= gate, d * d, 1e12)
        from scipy.optimize import linear_sum_assignment  # only ml runs need it: not at start-up

        r, c = linear_sum_assignment(cost)
        ok = d[r, c] <= gate
        matched = d[r, c][ok]
        out["map_rmse_m"] = float(np.sqrt(np.mean(matched * matched))) if len(matched) else None
        out["landmarks_matched"] = int(ok.sum())
        out["pairs"] = {ids[int(ci)]: est[int(ri)] for ri, ci, good in zip(r, c, ok, strict=True) if good}
    else:
        out["map_rmse_m"], out["landmarks_matched"], out["pairs"] = None, 0, {}
    out["landmarks_spurious"] = out["landmarks_mapped"] - out["landmarks_matched"]
    out["duplicate_fraction"] = duplicate_fraction(est)
    return out


def duplicate_fraction(est: np.ndarray, radius: float = DUPLICATE_RADIUS_M) -> float | None:
    """Fraction of estimated landmarks (N, 2) with another one closer than ``radius``."""
    est = np.asarray(est, dtype=np.float64).reshape(-1, 2)
    if len(est) < 2:
        return None if not len(est) else 0.0
    d2 = ((est[:, None, :] - est[None, :, :]) ** 2).sum(axis=2)
    np.fill_diagonal(d2, np.inf)
    return float(np.mean(d2.min(axis=1) < radius * radius))
