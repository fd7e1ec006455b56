"""Per-step random generators, so one step's draws can never shift another's (docs/architecture.md, "Determinism").

``step_rng(seed, stream, step)`` depends only on its three numbers: the simulator's noise depends
on the seed alone, never on the filter variant or the particle count, and a resumed service draws
exactly what an uninterrupted one would have.
"""

from __future__ import annotations

import numpy as np

SIM_CONTROL = 1
SIM_SCAN = 2
POSE_PREDICT = 3
POSE_SCAN = 4
POSE_RESAMPLE = 5
MAPPER = 6
SIM_DETECTION = 7  # missed detections and clutter (scenarios that have them)


def step_rng(seed: int, stream: int, step: int) -> np.random.Generator:
    """A fresh generator for (seed, stream, step)."""
    return np.random.default_rng([int(seed), int(stream), int(step)])
