"""Rewrites of older recordings' messages into the current format (docs/formats.md, "Format versions").

Each function takes a ``Recording`` of format k (``common/recording.py``) and returns it in format
k+1, in memory; ``recording.MIGRATIONS`` lists them. Pure: bytes in, bytes out, no I/O.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from swarmslam.common import codec
from swarmslam.common.intervals import join_steps

_STEPPED = ("control", "truth", "pose")


def batch_intervals(rec: Any) -> Any:
    """Format 1 → 2: a scan interval's per-step ``control``, ``truth`` and ``pose`` messages become
    one message each, where the interval's last one was, with its log time; sequence numbers count
    the new messages. The pose filter's keyframes are renumbered to match: the last control they
    consumed and the poses sent before them count intervals. Everything else keeps its bytes."""
    decoded = {i: codec.unpack(m.data) for i, m in enumerate(rec.messages) if m.topic in _STEPPED}
    ends: set[int] = set()  # steps that end an interval
    batch_of_control: dict[int, int] = {}  # format-1 control seq -> its interval's number
    n_batches = 0
    for i, m in enumerate(rec.messages):
        if m.topic == "control":
            c = decoded[i]
            batch_of_control[c["seq"]] = n_batches
            if c["scan_follows"] or c["last"]:
                ends.add(c["step"])
                n_batches += 1
    held: dict[str, list[dict[str, Any]]] = {t: [] for t in _STEPPED}
    seqs = dict.fromkeys(_STEPPED, 0)
    out = []
    for i, m in enumerate(rec.messages):
        if m.topic in _STEPPED:
            msg = decoded[i]
            held[m.topic].append({k: v for k, v in msg.items() if k != "seq"})
            if msg["step"] in ends:
                out.append(_joined(m, held[m.topic], seqs))
                held[m.topic] = []
            continue
        if m.topic == "keyframe/pose_filter":
            m = _renumbered(m, batch_of_control, ends)
        out.append(m)
    leftovers = [t for t, h in held.items() if h]
    if leftovers:  # a salvaged file cut inside an interval: keep what it has, as a shorter batch
        last = {t: max(i for i, m in enumerate(rec.messages) if m.topic == t) for t in leftovers}
        for t in leftovers:
            out.append(_joined(rec.messages[last[t]], held[t], seqs))
    rec.messages = out
    return rec


def _joined(m: Any, steps: list[dict[str, Any]], seqs: dict[str, int]) -> Any:
    """The batched message of ``steps`` on ``m``'s topic, at ``m``'s place and log time."""
    msg = {"seq": seqs[m.topic], **join_steps(m.topic, steps)}
    seqs[m.topic] += 1
    return dataclasses.replace(m, sequence=msg["seq"], data=codec.pack(msg))


def _renumbered(m: Any, batch_of_control: dict[int, int], ends: set[int]) -> Any:
    """A pose filter keyframe with its control input and pose count in intervals."""
    kf = codec.unpack(m.data)
    inputs, sent = kf["inputs"], kf["sent"]
    if "control" in inputs:
        inputs["control"] = batch_of_control[inputs["control"]]
    if "pose" in sent:
        # a keyframe follows its scan's poses: every interval up to the keyframe's step is sent.
        # In format 2 an interval's poses come after its particles, so the counts name particles first.
        poses = sum(1 for s in ends if s <= kf["step"])
        order = [k for k in sent if k != "pose"]
        order.insert(order.index("particles") + 1 if "particles" in order else 0, "pose")
        kf["sent"] = {k: poses if k == "pose" else sent[k] for k in order}
    return dataclasses.replace(m, data=codec.pack(kf))
