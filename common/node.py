"""What every service's pure core looks like to the transports that drive it.

A node consumes decoded messages (``handle``) and returns the messages it produces as
``(topic, payload)`` pairs, without ``seq``: the transport stamps sequence numbers. Nodes
buffer their inputs by step or scan number, so arrival order across topics never changes their
outputs (DESIGN.md §3). The same nodes run over Zenoh (``swarmslam.common.bus``) and in one
process offline (``swarmslam.services.offline``).
"""

from __future__ import annotations

from typing import Any, Protocol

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
