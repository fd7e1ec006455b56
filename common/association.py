"""Unknown data association: the constants and rules the pose filter, mapper and evaluator share.

With ``--association ml`` each particle decides which of its landmarks an observation belongs to
(docs/architecture.md, "Unknown data association"). The pose filter decides and publishes the
decision per particle and observation in ``particles.assoc``; the mapper applies exactly that.
A landmark is named by a label, unique in the run: the scan, particle and observation that created
it (:func:`new_label`). Resampling copies a particle's landmarks with their labels, so particles of
one lineage share labels and those of different lineages never do.
"""

from __future__ import annotations

import math

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common.models import rotate_bearings

KNOWN, ML = "known", "ml"
ASSOCIATIONS = (KNOWN, ML)

NEW = -1
"""``assoc`` entry: the observation starts a new landmark (no candidate above p0)."""
REJECTED = -2
"""``assoc`` entry: the observation's candidates were all taken by better pairs (mutual exclusion)."""
MAX_OBSERVATIONS = 4096
"""Observations per scan that labels leave room for."""


def new_label(scan: int | np.ndarray, particle: int | np.ndarray, obs: int | np.ndarray, particles: int):
    """The label of the landmark that observation ``obs`` of scan ``scan`` creates in particle
    ``particle`` (of ``particles``): unique in the run, the same in every service."""
    return (np.asarray(scan, dtype=np.int64) * particles + particle) * MAX_OBSERVATIONS + obs


def log_p0(r: np.ndarray, probability: float) -> float:
    """The new-landmark log-likelihood p0: the density of N(0, R) at the χ²₂ quantile of ``probability``.

    An observation whose likelihood under every landmark is below p0 starts a new landmark; its
    weight factor is p0. With S = R (a well-known landmark) the threshold sits at squared
    Mahalanobis distance -2 ln(1 - p); a landmark with a wider S is accepted farther out.
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"association probability must be in (0, 1), got {probability}")
    det = float(r[0, 0] * r[1, 1] - r[0, 1] * r[1, 0])
    if not det > 0.0:
        raise ValueError("association needs a positive definite R")
    gamma = -2.0 * math.log1p(-probability)
    return -0.5 * gamma - math.log(2.0 * math.pi) - 0.5 * math.log(det)


def in_view(poses: np.ndarray, means: np.ndarray, max_range: float, fov_deg: float, margin: float = 0.0) -> np.ndarray:
    """Which landmarks (..., K, 2) lie inside the sensor's field at poses (..., 3), ``margin`` metres
    (and the matching angle) inside its edges: where a landmark that exists should have been seen."""
    dx = means[..., 0] - poses[..., None, 0]
    dy = means[..., 1] - poses[..., None, 1]
    d2 = dx * dx + dy * dy
    reach = max(max_range - margin, 0.0)
    ok = d2 <= reach * reach
    if fov_deg < 360.0:
        c, s = fm.cos(poses[..., None, 2]), fm.sin(poses[..., None, 2])
        ahead = c * dx + s * dy
        side = -s * dx + c * dy
        half = math.radians(fov_deg) / 2.0
        if fov_deg == 180.0:
            ok &= ahead > margin
        else:
            ok &= np.abs(fm.arctan2(side, ahead)) < half - margin / max(max_range, 1e-9)
    return ok


def known_only(scan: dict) -> dict:
    """A scan without its observations of unknown id (-1: clutter, or a source without ids), which
    known association cannot use; the scan itself when it has none."""
    ids = scan["ids"]
    if not len(ids) or ids.min() >= 0:
        return scan
    keep = ids >= 0
    return {**scan, "ids": ids[keep], "z": scan["z"][keep]}


def filter_scan(scan: dict, association: str, sensor_yaw_deg: float) -> dict:
    """A scan as every filter service takes it (pose filter, mapper and smoother alike, so that
    they work on the same numbers): without its unknown ids under known association, and with its
    bearings turned into the vehicle's orientation for a sensor mounted with a yaw."""
    return rotate_bearings(scan if association == ML else known_only(scan), sensor_yaw_deg)
