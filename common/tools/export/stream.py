"""A recording read one message at a time, so that an export's memory stays bounded on long runs.

``common.recording.read_recording`` loads every message; :func:`stream_recording` yields them in
file order instead, decoding only the topics asked for. Like ``read_recording`` it salvages a
file cut short (up to its last complete chunk, with a :class:`SalvageWarning`). A message that
fails its topic's schema (a recording of another version, with a field this one does not know)
is passed on undecoded-but-unpacked when it is at least a msgpack map, and counted; exporters
read such messages defensively and skip what they cannot use.
"""

from __future__ import annotations

import json
import struct
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from swarmslam.common import codec, messages
from swarmslam.common.recording import _DAMAGE_ERRORS, MAGIC, METADATA_NAME, NotMcapError, SalvageWarning


@dataclass
class StreamStats:
    """What a streamed read saw: messages per topic, those decoded leniently or not at all, completeness."""

    counts: dict[str, int] = field(default_factory=dict)
    unvalidated: int = 0  # failed their schema but were still a map: passed on as unpacked
    undecodable: int = 0  # not even a msgpack map: dropped
    complete: bool = True
    reason: str = ""


def _open_checked(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    f = open(path, "rb")  # noqa: SIM115 - closed by the caller
    head = f.read(len(MAGIC))
    if head != MAGIC:
        f.close()
        if not head:
            raise NotMcapError(f"{path} is empty")
        raise NotMcapError(f"{path} is not an MCAP file (it does not start with the MCAP magic bytes)")
    f.seek(0)
    return f


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The recording's ``swarmslam`` metadata (configuration, provenance), read up to the first message."""
    path = Path(path)
    with _open_checked(path) as f:
        try:
            for r in StreamReader(f, skip_magic=False).records:
                if isinstance(r, Metadata) and r.name == METADATA_NAME:
                    return {k: json.loads(v) for k, v in r.metadata.items()}
                if isinstance(r, Message):
                    break
        except _DAMAGE_ERRORS:
            pass
    return {}


def decode(topic: str, data: bytes, stats: StreamStats) -> dict[str, Any] | None:
    """A message decoded and validated, else unpacked when it is a map (counted), else None (counted)."""
    try:
        return messages.decode(messages.schema_of(topic), data)
    except messages.MessageError:
        pass
    try:
        msg = codec.unpack(bytes(data))
    except codec.DecodeError:
        msg = None
    if isinstance(msg, dict):
        stats.unvalidated += 1
        return msg
    stats.undecodable += 1
    return None


def stream_recording(
    path: str | Path, topics: Iterable[str] | None = None, stats: StreamStats | None = None, warn: bool = True
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, message)`` in file order for the ``topics`` given (default all).

    ``status/<service>`` and ``keyframe/<service>`` match the names ``status`` and ``keyframe`` in
    ``topics``. ``stats`` (optional) is filled in as the read goes on.
    """
    path = Path(path)
    stats = stats if stats is not None else StreamStats()
    keep = None if topics is None else frozenset(topics)
    with _open_checked(path) as f:
        channels: dict[int, str] = {}
        try:
            for r in StreamReader(f, skip_magic=False).records:
                if isinstance(r, Channel):
                    channels[r.id] = r.topic
                elif isinstance(r, Message):
                    topic = channels[r.channel_id]
                    stats.counts[topic] = stats.counts.get(topic, 0) + 1
                    if keep is not None and topic not in keep and messages.schema_of(topic) not in keep:
                        continue
                    msg = decode(topic, r.data, stats)
                    if msg is not None:
                        yield topic, r.log_time, msg
        except _DAMAGE_ERRORS as exc:
            stats.complete = False
            cut = isinstance(exc, EOFError | struct.error | EndOfFile)
            stats.reason = "it ends inside a record" if cut else f"{type(exc).__name__}: {exc}"
    if not stats.complete and warn:
        warnings.warn(
            f"{path} is truncated or damaged ({stats.reason}); exported the {sum(stats.counts.values())} messages "
            "of its complete chunks",
            SalvageWarning,
            stacklevel=2,
        )
