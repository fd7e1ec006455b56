"""Per-step streams carried one scan interval per message: ``control``, ``truth`` and ``pose``.

Format 2 frames the 40 Hz streams by scan interval: one message holds every control step from the
one after the previous message's last up to the step a scan follows (or the run's last step), its
per-step fields stacked along a first axis of size T (docs/architecture.md, "Message format and
encoding"). ``split_steps`` gives a message's steps back as one dict each, in format 1's shape, and
``join_steps`` builds a message from such dicts; ``interval_stream`` frames an imported run.
Pure: no I/O.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

STEP_TOPICS = ("control", "truth", "pose")
# per topic: the per-step fields stacked into arrays (name, dtype), and the flags that only the
# message's last step can carry
_STACKED: dict[str, tuple[tuple[str, str], ...]] = {
    "control": (("t", "f8"), ("dt", "f8"), ("u", "f8")),
    "truth": (("t", "f8"), ("pose", "f8"), ("valid", "?")),
    "pose": (("t", "f8"), ("mean", "f8"), ("cov", "f8"), ("best", "f8"), ("neff", "f8"), ("scans", "i8")),
}
_LAST_FLAGS = {"control": ("scan_follows", "last"), "truth": (), "pose": ("last",)}
_OPTIONAL = {"valid"}  # absent in every step, or present in every step


def steps_in(msg: dict[str, Any]) -> int:
    """How many control steps a format-2 ``control``, ``truth`` or ``pose`` message holds."""
    return len(msg["t"])


def last_step(msg: dict[str, Any]) -> int:
    """The number of a batched message's last step."""
    return int(msg["step"]) + len(msg["t"]) - 1


def split_steps(topic: str, msg: dict[str, Any]) -> list[dict[str, Any]]:
    """A batched message's steps, one dict each with format 1's fields (no ``seq``): scalars as
    Python numbers, the flags of ``_LAST_FLAGS`` True at most on the last step."""
    n, first = len(msg["t"]), int(msg["step"])
    out: list[dict[str, Any]] = []
    stacked = [(name, msg[name]) for name, _ in _STACKED[topic] if msg.get(name) is not None]
    for i in range(n):
        d: dict[str, Any] = {"step": first + i}
        for name, values in stacked:
            v = values[i]
            d[name] = v.item() if values.ndim == 1 else v
        out.append(d)
    for flag in _LAST_FLAGS[topic]:
        for d in out:
            d[flag] = False
        out[-1][flag] = bool(msg[flag])
    return out


def join_steps(topic: str, steps: list[dict[str, Any]]) -> dict[str, Any]:
    """The batched message (no ``seq``) of consecutive per-step dicts in format 1's shape.

    Raises ValueError for an empty list, steps out of order, a flag of ``_LAST_FLAGS`` set before
    the last step, or an optional field present in some steps only.
    """
    if not steps:
        raise ValueError(f"{topic}: a batch holds at least one step")
    first = int(steps[0]["step"])
    for i, d in enumerate(steps):
        if int(d["step"]) != first + i:
            raise ValueError(f"{topic}: step {d['step']} follows step {first + i - 1}; a batch holds consecutive steps")
    msg: dict[str, Any] = {"step": first}
    for name, dtype in _STACKED[topic]:
        have = [d.get(name) is not None for d in steps]
        if name in _OPTIONAL and not any(have):
            continue
        if not all(have):
            raise ValueError(f"{topic}: field {name!r} is in some steps of the batch only")
        msg[name] = np.array([d[name] for d in steps], dtype=dtype)
    for flag in _LAST_FLAGS[topic]:
        if any(d[flag] for d in steps[:-1]):
            raise ValueError(f"{topic}: {flag!r} is set before the batch's last step")
        msg[flag] = bool(steps[-1][flag])
    return msg


def interval_stream(
    world: dict[str, Any],
    step_t: np.ndarray,
    dt: np.ndarray,
    u: np.ndarray,
    truth: np.ndarray,
    valid: np.ndarray,
    scan_step: np.ndarray,
    scan_ids: list[np.ndarray],
    scan_z: list[np.ndarray],
) -> Iterator[tuple[str, dict[str, Any]]]:
    """An imported run's messages in publication order, as the simulator gives them: the world,
    then per scan interval its truth, controls and scan, and ``end`` after the last step (no
    ``seq`` yet). Steps are 1-based: step i+1 has ``step_t[i]``, ``dt[i]``, ``u[i]``, ``truth[i]``
    and ``valid[i]``; scan k follows step ``scan_step[k]`` (increasing)."""
    yield "world", world
    n = len(dt)
    ends = [int(s) for s in scan_step]
    if any(b <= a for a, b in zip(ends, ends[1:], strict=False)) or (ends and not 1 <= ends[0] <= ends[-1] <= n):
        raise ValueError("scan steps must increase, within the run's steps")
    bounds = ends if ends and ends[-1] == n else [*ends, n]
    a = 0
    for k, b in enumerate(bounds):
        scan = k < len(ends)
        yield "truth", {"step": a + 1, "t": step_t[a:b].copy(), "pose": truth[a:b].copy(), "valid": valid[a:b].copy()}
        yield (
            "control",
            {
                "step": a + 1,
                "t": step_t[a:b].copy(),
                "dt": dt[a:b].copy(),
                "u": u[a:b].copy(),
                "scan_follows": scan,
                "last": b == n,
            },
        )
        if scan:
            yield "scan", {"scan": k, "step": b, "t": float(step_t[b - 1]), "ids": scan_ids[k], "z": scan_z[k]}
        a = b
    yield "end", {"step": n, "scans": len(ends), "t": float(step_t[-1])}
