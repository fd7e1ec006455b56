"""Measurement-noise adaptation rules, looked up by name in ``ADAPTERS``.

Every rule is a class built from ``(r0, cfg)`` with one method::

    update(upd: EkfUpdate, w: ndarray (M,)) -> (R (2, 2), stats dict)

called once per scan with the scan's EKF updates of re-observed landmarks (innovations, their
covariance S = G Σ Gᵀ + R and the map part G Σ Gᵀ, each (M, K, ...)) and the particle weights.
``static`` keeps R fixed (classic FastSLAM); ``anfis`` and ``covmatch`` adapt it (paper §3.2).
``state()`` returns everything the rule carries from scan to scan (arrays and plain values) and
``load_state(state)`` puts it back, so a mapper resumed from a keyframe adapts exactly as the
uninterrupted one (common/runtime/resume.py).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from swarmslam.common import state as saved
from swarmslam.common.config import FilterConfig
from swarmslam.services.mapper.ekf import EkfUpdate


class RAdapter(Protocol):
    r: np.ndarray

    def update(self, upd: EkfUpdate, w: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]: ...

    def state(self) -> dict[str, Any]: ...

    def load_state(self, state: dict[str, Any]) -> None: ...


class StaticR:
    """R fixed at its initial value."""

    def __init__(self, r0: np.ndarray, cfg: FilterConfig) -> None:
        self.r = np.array(r0, dtype=np.float64)

    def update(self, upd: EkfUpdate, w: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        return self.r, {}

    def state(self) -> dict[str, Any]:
        return {"r": self.r.copy()}

    def load_state(self, state: dict[str, Any]) -> None:
        self.r = saved.array(state, "r", "f8", 2, 2)


ADAPTERS: dict[str, type] = {"static": StaticR}


def make_adapter(name: str, r0: np.ndarray, cfg: FilterConfig) -> RAdapter:
    """The adaptation rule called ``name`` (static, anfis or covmatch), starting from ``r0``."""
    if name in ("anfis", "covmatch") and name not in ADAPTERS:
        from swarmslam.services.mapper import anfis_r

        ADAPTERS.update(anfis_r.ADAPTERS)
    if name not in ADAPTERS:
        raise ValueError(f"unknown R adaptation {name!r}: use static, anfis or covmatch")
    return ADAPTERS[name](r0, cfg)
