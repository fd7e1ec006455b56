"""MCAP recordings: one channel per topic, msgpack payloads, sim time as log time (DESIGN.md §4).

``RecordingWriter`` writes chunked zstd with a flush at least every ``flush_interval`` seconds of
wall time, so a killed writer leaves a file that ``read_recording`` salvages up to its last
complete chunk. Run metadata (configuration, seed, versions, git revision) goes in an MCAP
metadata record named ``swarmslam``, with values JSON-encoded.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

MESSAGE_ENCODING = "msgpack"
METADATA_NAME = "swarmslam"
CHUNK_SIZE = 128 * 1024
MAGIC = b"\x89MCAP0\r\n"


class NotMcapError(ValueError):
    """The file is not an MCAP recording."""


class RecordingWriter:
    """Append messages to an MCAP file, a channel per topic, flushing chunks periodically."""

    def __init__(self, path: str | Path, metadata: dict[str, Any], flush_interval: float = 0.1) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[bytes] = open(self.path, "wb")
        self._w = Writer(self._f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="swarmslam")
        self._w.add_metadata(METADATA_NAME, {k: json.dumps(v, sort_keys=True) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._flush_interval = flush_interval
        self._last_flush = time.monotonic()
        self.count = 0
        self.finished = False

    def write(self, topic: str, data: bytes, log_time_ns: int, sequence: int) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._w.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=0)
            self._channels[topic] = cid
        self._w.add_message(cid, log_time=log_time_ns, data=data, publish_time=log_time_ns, sequence=sequence % 2**32)
        self.count += 1
        now = time.monotonic()
        if now - self._last_flush >= self._flush_interval:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to disk."""
        self._w.flush()
        self._f.flush()
        self._last_flush = time.monotonic()

    def finish(self) -> None:
        if not self.finished:
            self._w.finish()
            self._f.close()
            self.finished = True


@dataclass
class RecordedMessage:
    topic: str
    sequence: int
    log_time: int
    data: bytes


@dataclass
class Recording:
    """What ``read_recording`` found: metadata, messages in file order, and whether it was salvaged."""

    path: Path
    metadata: dict[str, Any]
    messages: list[RecordedMessage] = field(default_factory=list)
    complete: bool = True
    salvaged_bytes: int = 0
    total_bytes: int = 0

    def topics(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for m in self.messages:
            counts[m.topic] = counts.get(m.topic, 0) + 1
        return counts

    def by_topic(self, topic: str) -> list[RecordedMessage]:
        return [m for m in self.messages if m.topic == topic]


def read_recording(path: str | Path, warn: bool = True) -> Recording:
    """Read every message linearly (works on a truncated file: stops at the last complete record).

    Raises NotMcapError for a file that does not start with the MCAP magic.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such recording")
    total = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            raise NotMcapError(f"{path} is not an MCAP file (it does not start with the MCAP magic bytes)")
        f.seek(0)
        rec = Recording(path, {}, total_bytes=total)
        channels: dict[int, str] = {}
        reader = StreamReader(f, skip_magic=False)
        try:
            for r in reader.records:
                if isinstance(r, Channel):
                    channels[r.id] = r.topic
                elif isinstance(r, Message):
                    rec.messages.append(RecordedMessage(channels[r.channel_id], r.sequence, r.log_time, bytes(r.data)))
                elif isinstance(r, Metadata) and r.name == METADATA_NAME:
                    rec.metadata = {k: json.loads(v) for k, v in r.metadata.items()}
        except (McapError, EOFError, ValueError, KeyError) as exc:
            rec.complete = False
            if warn:
                warnings.warn(
                    f"{path} is truncated or damaged ({type(exc).__name__}); salvaged {len(rec.messages)} messages "
                    f"from its complete chunks",
                    stacklevel=2,
                )
        else:
            rec.complete = True
        rec.salvaged_bytes = f.tell()
    return rec


def iter_inputs(rec: Recording, topics: tuple[str, ...]) -> Iterator[RecordedMessage]:
    """The recorded messages on ``topics``, in file (= publication) order."""
    wanted = set(topics)
    for m in rec.messages:
        if m.topic in wanted:
            yield m
