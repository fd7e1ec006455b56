"""Resuming a pose filter or mapper from its last keyframe, with the run's history after it.

Keyframes
---------
Every K-th scan (``RunConfig.keyframe_every``, default 50; 0 = none) the pose filter and the mapper
publish ``keyframe/<service>``: the node's whole state right after that scan, nothing of its input
buffers (their contents depend on arrival timing). A keyframe is an output like any other: the
recorder records it, replay and reprocess recompute it byte for byte. Because every random stream
is drawn per step or scan (``common.rng.step_rng``) and the state right after a scan holds no
generator (the pose filter makes one per interval between scans), the keyframe plus the input
messages after it determine every later output exactly.

A keyframe names its point by sequence numbers: ``inputs`` maps each input topic to the sequence
number of the last message of that topic the state has consumed (topics are consumed in sequence
order); topics it does not name (``world``, and the mapper's ``end``) are replayed whole. ``sent``
counts the node's outputs before the keyframe, so the resumed transport stamps on from there.

History
-------
A restarted service needs its last keyframe and every input message after it, and the upstream
services have moved on: the recording has them. :func:`read_history` extracts them from an MCAP
file, the recorder's own or any copy (``swarmslam mapper --resume FILE.mcap``); over the bus the
recorder answers a query on ``recorder/history`` (:class:`RecorderHistory`, works across hosts:
``--resume`` without a file) by running :func:`read_history` on its file after writing out every
message it has received. With no keyframe yet the history is every input from the start.

The history also says how many messages of each of the service's own output topics (and of its
status topic) are recorded. The resumed node recomputes the outputs between its keyframe and its
death; those the recording has are not published again (downstream consumers reject repeats,
and they are the same bytes), the rest are, and everything after continues live. Live messages
that arrive while the history is replayed are deduplicated by sequence number; a gap between the
history and the first live message (a message the recorder had not written when asked) is filled
by asking again for that topic alone. A killed publisher's last messages may have reached the
recorder and not some other subscriber, or the reverse: once a peer's liveliness token comes back,
every lossless consumer drops repeats silently and fills gaps from the recorder the same way
(``service.Service.watch_peers``), so nobody sees a hole or a rejected repeat.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from swarmslam.common import codec, messages
from swarmslam.common.node import Output, SequenceTracker, Stamper
from swarmslam.common.recording import RecordedMessage, read_recording

HISTORY_KEY = "recorder/history"  # the recorder's queryable, under swarmslam/<run>/
REPLY_BATCH_BYTES = 4 * 1024 * 1024  # messages per reply part, so no reply nears the codec's 64 MiB limit
QUERY_TIMEOUT_S = 60.0
QUERY_WAIT_S = 5.0  # how long a resumed service asks again while no recorder answers
QUERY_RETRY_S = 0.05


@dataclass
class History:
    """What a resumed service needs: its last keyframe, the inputs after it, and its recorded outputs.

    ``keyframe_data`` is the recorded keyframe's bytes (None: resume from the start); ``messages``
    the input messages after it, in recorded order; ``recorded`` per output topic (status included)
    how many messages the recording holds, i.e. the first sequence number not yet recorded.
    """

    service: str
    keyframe_data: bytes | None
    messages: list[RecordedMessage] = field(default_factory=list)
    recorded: dict[str, int] = field(default_factory=dict)
    source: str = ""

    @property
    def keyframe(self) -> dict[str, Any] | None:
        return None if self.keyframe_data is None else messages.decode("keyframe", self.keyframe_data)


def service_topics(service: str, inputs: Iterable[str], outputs: Iterable[str]) -> tuple[list[str], list[str]]:
    """A node's input topics and the topics whose recorded counts it needs (outputs and status)."""
    outs = [*outputs, f"status/{service}"]
    return list(inputs), list(dict.fromkeys(outs))


def read_history(
    path: str | Path,
    service: str,
    inputs: Iterable[str],
    outputs: Iterable[str],
    after: dict[str, int] | None = None,
) -> History:
    """The history of ``service`` in the recording at ``path`` (complete or being written).

    With ``after`` None: the last keyframe on ``keyframe/<service>`` and the input messages after
    its ``inputs`` sequence numbers (all of them when there is no keyframe). With ``after`` given
    (topic -> last sequence number already had): no keyframe, the messages on ``inputs`` after
    those numbers (a topic not named: all). Two linear passes over the file; a file cut short is
    read up to its last complete chunk.
    """
    ins, outs = service_topics(service, inputs, outputs)
    kf_topic = messages.keyframe_topic(service)
    kf_data = None
    if after is None:
        rec = read_recording(path, topics=[kf_topic], warn=False)
        kfs = rec.by_topic(kf_topic)
        kf_data = kfs[-1].data if kfs else None
        after = {} if kf_data is None else messages.decode("keyframe", kf_data)["inputs"]
    cut = {t: int(after.get(t, -1)) for t in ins}
    out_set = set(outs)
    last: dict[str, int] = {}

    def select(topic: str, seq: int) -> bool:
        if topic in out_set:  # only counted: a resumed service needs to know what is recorded
            last[topic] = max(last.get(topic, -1), seq)
            return False
        return seq > cut[topic]

    rec = read_recording(path, topics=[*ins, *outs], warn=False, select=select)
    recorded = {t: s + 1 for t, s in last.items()}
    return History(service, kf_data, rec.messages, recorded, source=str(path))


# -- over the bus -------------------------------------------------------------------------------


def history_request(service: str, inputs: Iterable[str], outputs: Iterable[str], after: dict[str, int] | None) -> bytes:
    """The payload of a history query: which service, its topics, and ``after`` (see read_history)."""
    return codec.pack({"service": service, "inputs": list(inputs), "outputs": list(outputs), "after": after})


def answer_history_request(payload: bytes, path: str | Path) -> list[bytes]:
    """The recorder's answer to a history query: reply parts (header first) from its recording."""
    req = codec.unpack(payload)
    if not isinstance(req, dict) or not isinstance(req.get("service"), str):
        raise ValueError("a history request names a service")
    inputs, outputs, after = req.get("inputs") or [], req.get("outputs") or [], req.get("after")
    if not all(isinstance(t, str) for t in [*inputs, *outputs]) or not (after is None or isinstance(after, dict)):
        raise ValueError("a history request lists topics as strings and 'after' as a map")
    return encode_history(read_history(path, req["service"], inputs, outputs, after))


def encode_history(h: History) -> list[bytes]:
    """A History as reply parts: a header (keyframe, recorded counts, part count), then message batches."""
    batches: list[list[list[Any]]] = [[]]
    size = 0
    for m in h.messages:
        if size > REPLY_BATCH_BYTES:
            batches.append([])
            size = 0
        batches[-1].append([m.topic, m.sequence, m.log_time, m.data])
        size += len(m.data)
    head = {"part": 0, "parts": len(batches) + 1, "service": h.service, "keyframe": h.keyframe_data}
    head.update(recorded=h.recorded, source=h.source)
    return [codec.pack(head)] + [codec.pack({"part": i + 1, "messages": b}) for i, b in enumerate(batches)]


def decode_history(parts: list[bytes]) -> History:
    """The History from a query's reply parts (any order); ValueError when parts are missing."""
    decoded = sorted((codec.unpack(p) for p in parts), key=lambda d: d["part"])
    if not decoded or decoded[0]["part"] != 0 or len(decoded) != decoded[0]["parts"]:
        raise ValueError(f"history reply incomplete: {len(decoded)} parts")
    head = decoded[0]
    msgs = [RecordedMessage(t, s, lt, d) for part in decoded[1:] for t, s, lt, d in part["messages"]]
    return History(head["service"], head["keyframe"], msgs, dict(head["recorded"]), head["source"])


class HistorySource(Protocol):
    """Where a resumed service gets its history (see :func:`read_history` for ``after``)."""

    description: str

    def fetch(self, after: dict[str, int] | None = None, topics: Iterable[str] | None = None) -> History: ...


class FileHistory:
    """History read from an MCAP file on disk (``--resume FILE.mcap``)."""

    def __init__(self, path: str | Path, service: str, inputs: Iterable[str], outputs: Iterable[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such recording to resume from")
        self.service, self.inputs, self.outputs = service, tuple(inputs), tuple(outputs)
        self.description = str(self.path)

    def fetch(self, after: dict[str, int] | None = None, topics: Iterable[str] | None = None) -> History:
        ins = self.inputs if topics is None else tuple(topics)
        return read_history(self.path, self.service, ins, self.outputs, after)


class RecorderHistory:
    """History asked of the run's recorder over the bus (``--resume``)."""

    def __init__(self, bus: Any, service: str, inputs: Iterable[str], outputs: Iterable[str]) -> None:
        self.bus = bus
        self.service, self.inputs, self.outputs = service, tuple(inputs), tuple(outputs)
        self.description = "the recorder"

    def fetch(self, after: dict[str, int] | None = None, topics: Iterable[str] | None = None) -> History:
        ins = self.inputs if topics is None else tuple(topics)
        req = history_request(self.service, ins, self.outputs, after)
        # A session opened just now may not yet have the recorder's queryable routed to it: a query
        # then ends at once with no reply. Ask again until one answers or the time is up.
        deadline = time.monotonic() + QUERY_WAIT_S
        while True:
            parts = self.bus.query(HISTORY_KEY, req, timeout=QUERY_TIMEOUT_S)
            if parts or time.monotonic() >= deadline:
                break
            time.sleep(QUERY_RETRY_S)
        if not parts:
            raise RuntimeError(
                f"no recorder answered the history query within {QUERY_WAIT_S:.0f} s: --resume needs the run's recorder"
            )
        return decode_history(parts)


# -- restoring a node ---------------------------------------------------------------------------


@dataclass
class Restored:
    """A node restored from a History: its output counts, input sequence numbers, what is left to feed."""

    keyframe_scan: int | None
    sent: dict[str, int]
    next_inputs: dict[str, int]
    remaining: list[RecordedMessage]


def restore_node(node: Any, history: History) -> Restored:
    """Give ``node`` (fresh) the world message(s) and the history's keyframe, if it has one.

    Without a keyframe nothing is done: every recorded input is left to feed from the start.
    The world is consumed before any keyframe, so the outputs of handling it (none, for the
    pose filter and the mapper) are not outputs of the resumed run.
    """
    kf = history.keyframe
    if kf is None:
        return Restored(None, {}, {}, list(history.messages))
    if kf["service"] != node.name:
        raise ValueError(f"keyframe of {kf['service']} cannot resume {node.name}")
    worlds = [m for m in history.messages if m.topic == "world"]
    if not worlds:
        raise ValueError("the history holds no world message: cannot resume")
    for m in worlds:
        node.handle("world", messages.decode("world", m.data))
    sent = node.restore(kf)
    nxt = {t: s + 1 for t, s in kf["inputs"].items()}
    nxt["world"] = max(m.sequence for m in worlds) + 1
    rest = [m for m in history.messages if m.topic != "world"]
    return Restored(kf["scan"], sent, nxt, rest)


def run_resumed(node: Any, history: History) -> list[Output]:
    """Resume ``node`` from ``history`` without a bus; return the stamped outputs not yet recorded.

    The offline counterpart of a resumed service (``service.serve_node`` with a history source),
    for tests: restore, feed the remaining recorded inputs in order, stamp, and keep the outputs
    whose sequence numbers the history does not hold.
    """
    r = restore_node(node, history)
    stamper, tracker = Stamper(), SequenceTracker()
    stamper.sent.update(r.sent)
    tracker.next.update(r.next_inputs)
    out: list[Output] = []
    for m in r.remaining:
        msg = messages.decode(m.topic, m.data)
        if msg["seq"] < tracker.next.get(m.topic, 0):
            continue
        tracker.commit(m.topic, msg["seq"])
        for t, payload in node.handle(m.topic, msg):
            stamped = stamper.stamp(t, payload)
            if stamped["seq"] >= history.recorded.get(t, 0):
                out.append((t, stamped))
    return out


def wait_for_gap(
    source: HistorySource, topic: str, have: int, want: int, attempts: int = 15, pause: float = 0.2
) -> list[RecordedMessage]:
    """Messages ``have`` .. ``want - 1`` of ``topic`` from ``source``, asked again until they are there.

    A live message ``want`` arrived but the history ended before ``have``: the recorder had not
    written the ones between when it was asked. Returns what it has after ``attempts`` tries.
    """
    got: list[RecordedMessage] = []
    for i in range(attempts):
        got = [m for m in source.fetch(after={topic: have - 1}, topics=[topic]).messages if m.sequence < want]
        if len(got) >= want - have:
            break
        if i + 1 < attempts:
            time.sleep(pause)
    return got
