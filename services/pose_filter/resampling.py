"""Resampling schemes, looked up by name in ``RESAMPLERS``.

Every scheme takes normalised weights (M,) and a ``numpy.random.Generator`` and returns ancestor
indices (M,) int64, sorted ascending, whose offspring counts average M·w (unbiased).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def _from_points(w: np.ndarray, u: np.ndarray) -> np.ndarray:
    cum = np.cumsum(w)
    cum[-1] = 1.0  # guard against round-off: every point lands on a particle
    return np.searchsorted(cum, u, side="right").astype(np.int64)


def systematic(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniform offset shared by M evenly spaced points."""
    m = len(w)
    return _from_points(w, (rng.random() + np.arange(m)) / m)


def stratified(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniform point in each of M equal strata (Bailey's stratified_resample)."""
    m = len(w)
    return _from_points(w, (rng.random(m) + np.arange(m)) / m)


def multinomial(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """M independent draws, sorted."""
    return _from_points(w, np.sort(rng.random(len(w))))


RESAMPLERS: dict[str, Callable[[np.ndarray, np.random.Generator], np.ndarray]] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
}
