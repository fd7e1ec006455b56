"""Log-weights as a value: normalisation and effective sample size without underflow.

Bailey's code multiplies raw likelihoods and underflows to zero at the first loop closure;
here weights stay in log space and are normalised with log-sum-exp.
"""

from __future__ import annotations

import math

import numpy as np

from swarmslam.common import fmath as fm


def normalise(logw: np.ndarray) -> np.ndarray:
    """Log-weights shifted so that the weights sum to one; never NaN, never all zero."""
    logw = np.where(np.isnan(logw), -np.inf, logw)
    top = np.max(logw)
    if not np.isfinite(top):
        return np.full_like(logw, -math.log(len(logw)))
    shifted = logw - top
    return shifted - math.log(float(np.sum(fm.exp(shifted))))


def weights(logw_normalised: np.ndarray) -> np.ndarray:
    """Normalised weights from normalised log-weights."""
    return fm.exp(logw_normalised)


def neff(logw_normalised: np.ndarray) -> float:
    """Effective sample size 1 / sum w² (paper eq. 23, with w normalised)."""
    w = fm.exp(logw_normalised)
    return float(1.0 / np.sum(w * w))
