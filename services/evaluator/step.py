"""Evaluation math: pose and map errors against the truth, NEES, and run summaries. No I/O."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common.models import wrap, wrap_scalar


def pose_errors(est: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Position error (m) and absolute heading error (rad) of one pose estimate."""
    e0, e1, e2 = est.tolist()
    t0, t1, t2 = truth.tolist()
    return math.hypot(e0 - t0, e1 - t1), abs(wrap_scalar(e2 - t2))


def nees(est: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> float | None:
    """Normalised estimation error squared eᵀ P⁻¹ e of a 3-D pose; None where P is not positive definite."""
    e = est - truth
    e[2] = wrap(e[2])
    chol = fm.cholesky3(cov, strict=False)
    diag = np.diag(chol)
    if not np.all(diag >= 1e-9):  # not positive definite (NaN), or nearly singular
        return None
    y = fm.solve_lower3(chol, e)
    return fm.dot(y, y)


def map_rmse(est: dict[int, np.ndarray], truth: dict[int, np.ndarray]) -> float | None:
    """RMS distance of estimated landmarks to their true positions (those with a known truth)."""
    common = [i for i in est if i in truth]
    if not common:
        return None
    d = np.array([est[i] - truth[i] for i in common])
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


class MapErrorTracker:
    """The map RMSE kept up to date landmark by landmark, so a scan costs its own landmarks only.

    Holds each estimated landmark's squared error to its truth and their running sum; a scan's
    update replaces the terms of the landmarks it holds. ``map_rmse`` recomputes the same figure
    from scratch (the run's summary uses that); the two agree to round-off.
    """

    def __init__(self, truth: dict[int, np.ndarray]) -> None:
        self.truth = truth
        self.sq: dict[int, float] = {}
        self.total = 0.0

    def update(self, ids: np.ndarray, means: np.ndarray) -> None:
        for i, mu in zip(ids.tolist(), means.tolist(), strict=True):
            t = self.truth.get(i)
            if t is None:
                continue
            dx, dy = mu[0] - float(t[0]), mu[1] - float(t[1])
            sq = dx * dx + dy * dy
            self.total += sq - self.sq.get(i, 0.0)
            self.sq[i] = sq

    def rmse(self) -> float | None:
        return math.sqrt(max(self.total, 0.0) / len(self.sq)) if self.sq else None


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


def rigid_align_2d(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray]:
    """Rotation angle θ and translation t (2,) minimising Σ |R(θ) srcᵢ + t - dstᵢ|² for points (n, 2).

    Kabsch in 2-D, no scale: with a, b the centred points, θ = atan2(Σ aₓb_y - a_ybₓ, Σ a·b).
    Needs n >= 2 distinct points for a defined rotation (n = 1 gives θ = 0, a pure shift).
    """
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    theta = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return theta, md - fm.matvec(rot, ms)


def aligned_errors(
    est_map: dict[int, np.ndarray], true_map: dict[int, np.ndarray], est_path: np.ndarray, true_path: np.ndarray
) -> dict[str, float] | None:
    """Errors after moving the estimate's frame onto the truth's by the rigid fit of the map.

    SLAM fixes its frame by the first pose only; on real data a heading error in the first
    minutes, while a single landmark cluster is in view, rotates map and path together and
    dominates the plain figures (docs/results/utias.md). The rotation and shift that best fit the mapped
    landmarks to their true positions are applied to the path estimate (poses (n, 3) against the
    truth (n, 3)). Returns position and heading RMSE, map RMSE, and the fit's rotation (deg) and
    shift (m); None when fewer than two landmarks are mapped.
    """
    common = sorted(i for i in est_map if i in true_map)
    if len(common) < 2 or len(est_path) == 0:
        return None
    src = np.array([est_map[i] for i in common])
    dst = np.array([true_map[i] for i in common])
    theta, t = rigid_align_2d(src, dst)
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    dm = fm.matmul(src, rot.T) + t - dst
    dp = fm.matmul(est_path[:, :2], rot.T) + t - true_path[:, :2]
    dh = wrap(est_path[:, 2] + theta - true_path[:, 2])
    return {
        "aligned_rmse_position_m": float(np.sqrt(np.mean(np.sum(dp * dp, axis=1)))),
        "aligned_rmse_heading_deg": float(np.degrees(np.sqrt(np.mean(dh * dh)))),
        "aligned_map_rmse_m": float(np.sqrt(np.mean(np.sum(dm * dm, axis=1)))),
        "alignment_rotation_deg": float(np.degrees(theta)),
        "alignment_shift_m": float(fm.hypot(t[0], t[1])),
    }
