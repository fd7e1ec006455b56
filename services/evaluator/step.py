"""Evaluation math: pose and map errors against the truth, NEES, and run summaries. No I/O."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from swarmslam.common.models import wrap


def pose_errors(est: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Position error (m) and absolute heading error (rad) of one pose estimate."""
    return float(math.hypot(est[0] - truth[0], est[1] - truth[1])), float(abs(wrap(est[2] - truth[2])))


def nees(est: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> float | None:
    """Normalised estimation error squared eᵀ P⁻¹ e of a 3-D pose; None where P is not positive definite."""
    e = est - truth
    e[2] = wrap(e[2])
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return None
    if np.min(np.diag(chol)) < 1e-9:
        return None
    y = np.linalg.solve(chol, e)
    return float(y @ y)


def map_rmse(est: dict[int, np.ndarray], truth: dict[int, np.ndarray]) -> float | None:
    """RMS distance of estimated landmarks to their true positions (those with a known truth)."""
    common = [i for i in est if i in truth]
    if not common:
        return None
    d = np.array([est[i] - truth[i] for i in common])
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


@dataclass
class ErrorAccumulator:
    """Running sums for RMSE over steps and NEES over scans."""

    n: int = 0
    sq_pos: float = 0.0
    sq_head: float = 0.0
    sq_best: float = 0.0
    nees_values: list[float] = field(default_factory=list)
    nees_undefined: int = 0
    last_pos: float = float("nan")
    last_head: float = float("nan")

    def add(self, pos: float, head: float, best: float) -> None:
        self.n += 1
        self.sq_pos += pos * pos
        self.sq_head += head * head
        self.sq_best += best * best
        self.last_pos, self.last_head = pos, head

    def add_nees(self, value: float | None) -> None:
        if value is None:
            self.nees_undefined += 1
        else:
            self.nees_values.append(value)

    def rmse(self) -> tuple[float, float, float]:
        n = max(self.n, 1)
        return math.sqrt(self.sq_pos / n), math.sqrt(self.sq_head / n), math.sqrt(self.sq_best / n)
