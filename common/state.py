"""Checked reads of a node's saved state: the ``state`` map of a keyframe (common/runtime/resume.py).

A keyframe comes from a recording or over the bus, so a node restoring one checks every field
(presence, type, dtype, shape, finiteness) and raises :class:`StateError` naming it, instead of
resuming from garbage. Pure numpy, no I/O: the filter math modules use it for their own state.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class StateError(ValueError):
    """A saved state that is missing a field or holds one of the wrong type or shape."""


def field(state: Any, name: str) -> Any:
    """``state[name]``; StateError if ``state`` is not a map or lacks it."""
    if not isinstance(state, dict) or name not in state:
        raise StateError(f"saved state has no field {name!r}")
    return state[name]


def array(
    state: Any,
    name: str,
    dtype: str,
    *shape: int | str,
    sizes: dict[str, int] | None = None,
    finite: bool = True,
) -> np.ndarray:
    """A writable copy of array ``name`` with dtype 'f8' or 'i8' and ``shape`` (ints, or letters
    that must agree across the calls sharing ``sizes``); float arrays must be finite unless
    ``finite`` is False (NaN as a marker)."""
    v = field(state, name)
    if not isinstance(v, np.ndarray) or v.dtype != np.dtype("<" + dtype) or v.ndim != len(shape):
        raise StateError(f"saved state field {name!r} must be a {len(shape)}-d {dtype} array")
    known = {} if sizes is None else sizes
    for dim, want in zip(v.shape, shape, strict=True):
        if (isinstance(want, int) and dim != want) or (isinstance(want, str) and known.setdefault(want, dim) != dim):
            raise StateError(f"saved state field {name!r} has shape {v.shape}, expected {shape}")
    if finite and dtype == "f8" and not np.isfinite(v).all():
        raise StateError(f"saved state field {name!r} holds NaN or inf")
    return v.copy()


def integer(state: Any, name: str, minimum: int = 0) -> int:
    """Integer ``name``, at least ``minimum``."""
    v = field(state, name)
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise StateError(f"saved state field {name!r} must be an integer >= {minimum}")
    return v


def optional_number(state: Any, name: str) -> float | None:
    """Finite number ``name``, or None where the state does not hold it (written before it was kept)."""
    if not isinstance(state, dict):
        raise StateError(f"saved state has no field {name!r}")
    v = state.get(name)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise StateError(f"saved state field {name!r} must be a finite number or absent")
    return float(v)


def flag(state: Any, name: str) -> bool:
    """Boolean ``name``."""
    v = field(state, name)
    if not isinstance(v, bool):
        raise StateError(f"saved state field {name!r} must be true or false")
    return v
