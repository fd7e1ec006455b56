"""MCAP recordings: one channel per topic, msgpack payloads, sim time as log time (docs/architecture.md, "Recording format").

``RecordingWriter`` writes chunked zstd with a flush at least every ``flush_interval`` seconds of
wall time, so a killed writer leaves a file that ``read_recording`` salvages up to its last
complete chunk. Run metadata (configuration, seed, versions, git revision) goes in an MCAP
metadata record named ``swarmslam``, with values JSON-encoded.
"""

from __future__ import annotations

import json
import struct
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from swarmslam.common.migrations import batch_intervals

MESSAGE_ENCODING = "msgpack"
METADATA_NAME = "swarmslam"
CHUNK_SIZE = 128 * 1024
MAGIC = b"\x89MCAP0\r\n"


class NotMcapError(ValueError):
    """The file is not an MCAP recording."""


class SalvageWarning(UserWarning):
    """A recording was cut short or damaged; only its complete leading part was read."""


# What a damaged MCAP can raise while being parsed: short reads (struct.error, EndOfFile, an
# McapError), a chunk cut inside its compressed data (zstandard.ZstdError), garbage lengths or
# strings (ValueError, UnicodeDecodeError), a message on a channel whose record was lost (KeyError).
_DAMAGE_ERRORS = (McapError, EOFError, struct.error, ValueError, KeyError, zstandard.ZstdError)


class RecordingWriter:
    """Append messages to an MCAP file, a channel per topic, flushing chunks periodically.

    The metadata names this code's ``FORMAT_VERSION`` unless it names one; ``format_version``
    None writes none (what swarmslam wrote before the field: format 1).
    """

    def __init__(self, path: str | Path, metadata: dict[str, Any], flush_interval: float = 0.1) -> None:
        metadata = {"format_version": FORMAT_VERSION, **metadata}
        if metadata["format_version"] is None:
            del metadata["format_version"]
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed by finish()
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


FORMAT_VERSION = 2
"""The message format this code writes and reads: the metadata's ``format_version``
(docs/formats.md, "Format versions"). A recording without one predates the field; its streams are
format 1's. Format 2 carries ``control``, ``truth`` and ``pose`` one scan interval per message."""


class FormatError(ValueError):
    """A recording in a message format this installation cannot read (newer, or no migration)."""


def recording_format(metadata: dict[str, Any]) -> int:
    """The format version a recording's metadata names (1 when it names none)."""
    v = metadata.get("format_version", 1)
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise FormatError(f"format_version {v!r} in the metadata is not a positive integer")
    return v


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


MIGRATIONS: dict[int, Callable[[Recording], Recording]] = {1: batch_intervals}
"""``MIGRATIONS[k]`` rewrites a format-k recording's messages as format k+1 (in memory): a format
change adds one, so older recordings still reprocess."""


def upgrade_format(rec: Recording) -> Recording:
    """``rec`` in ``FORMAT_VERSION``, through ``MIGRATIONS``; FormatError, saying which version wrote
    it and what to do, when it is newer than this code or a migration is missing."""
    v = recording_format(rec.metadata)
    if v > FORMAT_VERSION:
        raise FormatError(
            f"{rec.path} is in message format {v}, newer than this swarmslam reads ({FORMAT_VERSION}): "
            f"upgrade swarmslam (the recording was written by git revision {rec.metadata.get('git_revision', '?')})"
        )
    while v < FORMAT_VERSION:
        if v not in MIGRATIONS:
            raise FormatError(
                f"{rec.path} is in message format {v}; this swarmslam reads format {FORMAT_VERSION} and "
                f"has no migration from {v}: reprocess it with the revision that wrote it "
                f"({rec.metadata.get('git_revision', '?')}), or record it again"
            )
        rec = MIGRATIONS[v](rec)
        v += 1
        rec.metadata = {**rec.metadata, "format_version": v}
    return rec


def read_recording(
    path: str | Path,
    topics: Iterable[str] | None = None,
    warn: bool = True,
    select: Callable[[str, int], bool] | None = None,
    upgrade: bool = True,
) -> Recording:
    """Read a recording linearly; a truncated or damaged file is read up to its last complete chunk.

    ``topics`` keeps only those channels' messages (the rest are parsed and dropped, which saves
    memory when only the inputs are needed); ``select(topic, sequence)``, if given, keeps only the
    messages it returns True for, among those (a resume needs only the messages after a keyframe,
    common/runtime/resume.py). ``salvaged_bytes`` is where the last complete record
    ends, ``complete`` is False when the read stopped before the footer; then a SalvageWarning
    says how many messages and bytes were kept. Raises NotMcapError (a ValueError) for a file that
    is not MCAP, including an empty one, and FileNotFoundError for a missing one. ``upgrade``
    (default) reads an older message format through its migrations, and raises FormatError for
    one it cannot read (``upgrade_format``); ``swarmslam info`` reads as is.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    total = path.stat().st_size
    keep = None if topics is None else frozenset(topics)
    rec = Recording(path, {}, total_bytes=total)
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
        if not head:
            raise NotMcapError(f"{path} is empty (a recorder killed before its first flush leaves an empty file)")
        if head != MAGIC:
            if MAGIC.startswith(head):
                raise NotMcapError(f"{path} ends inside the MCAP magic bytes ({total} bytes): nothing to salvage")
            raise NotMcapError(f"{path} is not an MCAP file (it does not start with the MCAP magic bytes)")
        f.seek(0)
        reader = StreamReader(f, skip_magic=False)
        channels: dict[int, str] = {}
        out = rec.messages
        good = len(MAGIC)
        seen = 0  # messages read, kept or not
        reason = ""
        try:
            for r in reader.records:
                if isinstance(r, Message):
                    topic = channels[r.channel_id]
                    seen += 1
                    if (keep is None or topic in keep) and (select is None or select(topic, r.sequence)):
                        out.append(RecordedMessage(topic, r.sequence, r.log_time, bytes(r.data)))
                elif isinstance(r, Channel):
                    channels[r.id] = r.topic
                elif isinstance(r, Metadata) and r.name == METADATA_NAME:
                    rec.metadata = {k: json.loads(v) for k, v in r.metadata.items()}
                # A chunk's records are yielded after the whole chunk was read: the file position
                # is then the end of the last complete record.
                good = f.tell()
        except _DAMAGE_ERRORS as exc:
            rec.complete = False
            cut = isinstance(exc, EOFError | struct.error | EndOfFile)
            reason = "it ends inside a record" if cut else f"{type(exc).__name__}: {exc}"
        rec.salvaged_bytes = good if not rec.complete else total
    if not rec.complete and warn:
        warnings.warn(
            f"{path} is truncated or damaged ({reason}); salvaged {seen} messages from the first "
            f"{rec.salvaged_bytes} of {total} bytes (up to its last complete chunk)",
            SalvageWarning,
            stacklevel=2,
        )
    if not upgrade:
        return rec
    if recording_format(rec.metadata) < FORMAT_VERSION and (keep is not None or select is not None):
        # a migration may need the streams left out (intervals are told by the controls): migrate
        # the whole file, then keep what was asked for
        rec = upgrade_format(read_recording(path, warn=False, upgrade=False))
        rec.messages = [
            m
            for m in rec.messages
            if (keep is None or m.topic in keep) and (select is None or select(m.topic, m.sequence))
        ]
        return rec
    return upgrade_format(rec)


def iter_inputs(rec: Recording, topics: tuple[str, ...]) -> Iterator[RecordedMessage]:
    """The recorded messages on ``topics``, in file (= publication) order."""
    wanted = set(topics)
    for m in rec.messages:
        if m.topic in wanted:
            yield m
