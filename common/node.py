"""What every service's pure core looks like to the transports that drive it.

A node consumes decoded messages (``handle``) and returns the messages it produces as
``(topic, payload)`` pairs, without ``seq``: the transport stamps sequence numbers. Nodes
buffer their inputs by step or scan number, so arrival order across topics never changes their
outputs (docs/architecture.md, "Determinism"). The same nodes run over Zenoh (``swarmslam.common.bus``) and in one
process offline (``swarmslam.common.tools.offline``).

A node that can be resumed (:class:`Resumable`: the pose filter and the mapper) also outputs
state keyframes and restores one (common/runtime/resume.py).
"""

from __future__ import annotations

from typing import Any, Protocol

from swarmslam.common.messages import keyframe_topic

Output = tuple[str, dict[str, Any]]


class Node(Protocol):
    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    @property
    def finished(self) -> bool: ...

    def handle(self, topic: str, msg: dict[str, Any]) -> list[Output]: ...


class InputError(ValueError):
    """An input that is well formed but inconsistent with the run (wrong size, unknown id, stale)."""


class SequenceError(ValueError):
    """A duplicated or out-of-order sequence number (rejected) or a gap (messages lost)."""


class SequenceTracker:
    """Per-topic sequence checks: accepts seq == next, rejects repeats, counts gaps as losses."""

    def __init__(self) -> None:
        self.next: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.lost: dict[str, int] = {}

    def peek(self, topic: str, seq: int) -> None:
        """Raise SequenceError if ``seq`` repeats or precedes an accepted message."""
        want = self.next.get(topic, 0)
        if seq < want:
            raise SequenceError(f"sequence {seq} repeated or out of order (expected {want})")

    def commit(self, topic: str, seq: int) -> None:
        """Accept ``seq``: a gap before it counts as lost messages."""
        want = self.next.get(topic, 0)
        if seq > want:
            self.lost[topic] = self.lost.get(topic, 0) + seq - want
        self.next[topic] = seq + 1
        self.received[topic] = self.received.get(topic, 0) + 1

    def check(self, topic: str, seq: int) -> None:
        """``peek`` then ``commit``."""
        self.peek(topic, seq)
        self.commit(topic, seq)


class Stamper:
    """Assigns each output topic's sequence numbers, from 0, in publication order."""

    def __init__(self) -> None:
        self.sent: dict[str, int] = {}

    def stamp(self, topic: str, payload: dict[str, Any]) -> dict[str, Any]:
        seq = self.sent.get(topic, 0)
        self.sent[topic] = seq + 1
        return {"seq": seq, **payload}


class Resumable(Node, Protocol):
    """A node that publishes keyframes on ``keyframe/<name>`` and can continue from one.

    ``restore(keyframe)`` is called on a fresh node after it has handled the world message; it
    returns the output counts (topic -> messages produced so far) its transport stamps on from.
    """

    def restore(self, keyframe: dict[str, Any]) -> dict[str, int]: ...


def count_outputs(sent: dict[str, int], outs: list[Output]) -> list[Output]:
    """Add ``outs`` to the per-topic counts ``sent`` (in place); return ``outs``.

    Nodes count their own outputs so that a keyframe can say how many messages came before it:
    the transport's sequence numbers of a resumed node continue from there.
    """
    for topic, _ in outs:
        sent[topic] = sent.get(topic, 0) + 1
    return outs


def sent_with(sent: dict[str, int], outs: list[Output]) -> dict[str, int]:
    """A copy of the counts ``sent`` with ``outs`` added: the counts at a point inside a handle call."""
    total = dict(sent)
    count_outputs(total, outs)
    return total


def counts(keyframe: dict[str, Any], name: str, topics: tuple[str, ...]) -> dict[str, int]:
    """A keyframe's ``inputs`` or ``sent`` map, checked: only ``topics``, non-negative integers."""
    raw = keyframe[name]
    out: dict[str, int] = {}
    for k, v in raw.items():
        if k not in topics or isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise InputError(f"keyframe field {name!r} names {k!r}: {v!r}, not a count for one of {topics}")
        out[k] = v
    return out


def resumed_counts(keyframe: dict[str, Any], node: Any) -> tuple[dict[str, int], dict[str, int]]:
    """The input and output counts a node restored from ``keyframe`` goes on with: the keyframe's,
    checked, with the keyframe itself counted among the outputs."""
    consumed = counts(keyframe, "inputs", node.inputs)
    sent = counts(keyframe, "sent", node.outputs)
    topic = keyframe_topic(node.name)
    sent[topic] = sent.get(topic, 0) + 1
    return consumed, sent
