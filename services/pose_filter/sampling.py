"""The sampler interface shared by every pose sampler: its result, its signature, pose differences."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarmslam.common.config import FilterConfig
from swarmslam.common.models import wrap
from swarmslam.services.pose_filter.likelihood import ScanObservation


@dataclass
class SampleResult:
    """What a sampler returns: new poses (M, 3), log-weight increments (M,), the covariance left
    for the next interval (M, 3, 3), and per-scan statistics for the particles message."""

    poses: np.ndarray
    dlogw: np.ndarray
    pv: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)


Sampler = Callable[[np.ndarray, np.ndarray, ScanObservation, FilterConfig, np.random.Generator], SampleResult]


def delta_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b with the heading difference wrapped."""
    d = a - b
    d[..., 2] = wrap(d[..., 2])
    return d
