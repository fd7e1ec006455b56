"""Offline replay: reprocess an MCAP recording through the filter nodes, and compare recordings.

docs/architecture.md, "Offline engine and live pipeline": the recorded simulator streams (``messages.INPUT_TOPICS``) are decoded in file order
and fed to the same nodes the live services run (``services.offline.run_offline``), in one process
and without a bus. For the recorded configuration every output message must equal the recording's
byte for byte; :func:`diff_recordings` checks that and, on a mismatch, names the first differing
message and field.

Also here, for the live replay command to share: the run's provenance for a recording's metadata
(``common.provenance``'s format) and the check that warns when it differs from this installation;
a salvaging reader for recordings cut short (a killed recorder leaves a file without its summary
section: it is read linearly up to its last complete chunk, and a :class:`SalvageWarning` says how
many messages and bytes were kept); and per-channel counts and sequence gaps for ``info``.

File names inside an output folder: :data:`RECORDING_NAME` and :data:`SUMMARY_NAME`.
"""

from __future__ import annotations

import json
import math
import struct
import time
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common import codec
from swarmslam.common import provenance as common_provenance
from swarmslam.common.config import RunConfig
from swarmslam.common.messages import INPUT_TOPICS, RECOMPUTED_TOPICS, decode, sim_time
from swarmslam.common.recording import (  # noqa: F401 - load_recording and SalvageWarning are re-exported
    NotMcapError,
    RecordedMessage,
    Recording,
    RecordingWriter,
    SalvageWarning,
)
from swarmslam.common.recording import read_recording as load_recording
from swarmslam.common.tools.offline import filter_nodes, run_offline, sim_source

RECORDING_NAME = "run.mcap"  # as ``swarmslam run`` names it
SUMMARY_NAME = "summary.json"
SOURCE_SERVICE = "sim"  # the service name input messages carry inside run_offline
_PROGRESS_BATCH = 512  # input messages per progress-bar update: keeps tqdm off the hot path


class VersionWarning(UserWarning):
    """The recording was made with other package versions or source: replayed bytes may differ."""


# ---------------------------------------------------------------------------------------------
# Provenance


def provenance(config: RunConfig, created_by: str = "swarmslam") -> dict[str, Any]:
    """The metadata a recording needs to be replayed (``common.provenance``'s format, shared with
    the live recorder so that either side's recordings compare).

    Keys: ``config`` (RunConfig.to_dict(), which holds the seed and variant), ``versions``
    (package -> version, and ``python``), ``git_revision`` (with ``+dirty`` for uncommitted
    changes, or 'unknown') and ``created_by``. Every value is JSON-serialisable.
    """
    return common_provenance.provenance(config.to_dict(), created_by)


REPROCESS_TOPICS = (*INPUT_TOPICS, "smoother_pose")
"""What reprocess loads of a recording: the inputs, and the smoother's per-scan topic, whose presence
says that the run had the smoother (``swarmslam run --smoother``), so that reprocess runs it too."""


def recorded_smoother(rec: Recording) -> bool:
    """Whether the recording's run had the smoother (loaded with ``REPROCESS_TOPICS``)."""
    return any(m.topic == "smoother_pose" for m in rec.messages)


def recorded_config(rec: Recording) -> RunConfig:
    """The run configuration stored in a recording's metadata; ValueError when it has none."""
    d = rec.metadata.get("config")
    if not isinstance(d, dict):
        raise ValueError(f"{rec.path} holds no run configuration in its metadata: pass one with --config")
    return RunConfig.from_dict(d)


def version_differences(recorded: dict[str, Any], current: dict[str, Any] | None = None) -> list[str]:
    """What differs between a recording's provenance and ``current`` (default: this installation).

    Compares package versions (Python's among them) and the git revision; a revision of
    'unknown' on either side is not a difference, since there is nothing to compare.
    """
    cur = (
        current
        if current is not None
        else {"versions": common_provenance.versions(), "git_revision": common_provenance.git_revision()}
    )
    out: list[str] = []
    rv, cv = recorded.get("versions") or {}, cur.get("versions") or {}
    for name in sorted(set(rv) | set(cv)):
        if rv.get(name) != cv.get(name):
            out.append(f"{name} {rv.get(name)} (recorded) vs {cv.get(name)} (here)")
    rg, cg = str(recorded.get("git_revision", "unknown")), str(cur.get("git_revision", "unknown"))
    if "unknown" not in (rg, cg) and rg != cg:
        out.append(f"git revision {rg} (recorded) vs {cg} (here)")
    return out


def warn_if_versions_differ(rec: Recording, current: dict[str, Any] | None = None) -> list[str]:
    """Issue a VersionWarning naming every difference from the recording's provenance; return them."""
    diffs = version_differences(rec.metadata, current)
    if diffs:
        warnings.warn(
            f"{rec.path} was recorded with other versions ({'; '.join(diffs)}): replayed bytes may differ",
            VersionWarning,
            stacklevel=2,
        )
    return diffs


# ---------------------------------------------------------------------------------------------
# Reading (salvaging) and writing recordings


def log_time_ns(msg: dict[str, Any], last_ns: int) -> int:
    """A message's MCAP log time as the live recorder sets it: the latest sim time seen, in ns.

    That is the message's own ``t`` unless an earlier message was later (or it has no ``t``), so
    log times never decrease and log-time order is file order.
    """
    t = sim_time(msg)
    return max(last_ns, int(round(t * 1e9))) if t is not None else last_ns


class OfflineRecorder:
    """A run_offline sink that writes every message to an MCAP file as the live recorder would.

    Input messages (from the source, service ``sim``) are written as given by :meth:`copy` when
    their recorded bytes are at hand, else packed; outputs are packed with ``codec.pack``. Chunks
    close by size only (no wall-clock flush), so the file's layout does not depend on timing.
    With ``path`` None it only counts the messages (a parameter study that needs the summary).
    """

    def __init__(self, path: str | Path | None, metadata: dict[str, Any]) -> None:
        self.writer = None if path is None else RecordingWriter(path, metadata, flush_interval=math.inf)
        self.path = None if self.writer is None else self.writer.path
        self.counts: dict[str, int] = {}
        self.copy_inputs = False
        self._last_ns = 0

    def copy(self, m: RecordedMessage) -> None:
        """Write a recorded message's bytes, log time and sequence unchanged."""
        if self.writer is not None:
            self.writer.write(m.topic, m.data, m.log_time, m.sequence)
            self._last_ns = max(self._last_ns, m.log_time)
        self.counts[m.topic] = self.counts.get(m.topic, 0) + 1

    def __call__(self, service: str, topic: str, msg: dict[str, Any]) -> None:
        if self.copy_inputs and service == SOURCE_SERVICE:
            return  # already written by copy()
        if self.writer is not None:
            self._last_ns = log_time_ns(msg, self._last_ns)
            self.writer.write(topic, codec.pack(msg), self._last_ns, msg["seq"])
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def finish(self) -> None:
        if self.writer is not None:
            self.writer.finish()

    def __enter__(self) -> OfflineRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()


def write_offline_recording(
    path: str | Path,
    cfg: RunConfig,
    messages: Iterable[tuple[str, dict[str, Any]]],
    metadata: dict[str, Any] | None = None,
) -> int:
    """Write stamped ``(topic, message)`` pairs to ``path`` with ``provenance(cfg)`` as metadata.

    ``metadata`` entries are added to (or replace) the provenance's. Returns the message count.
    """
    meta = {**provenance(cfg, created_by="swarmslam offline"), **(metadata or {})}
    with OfflineRecorder(path, meta) as rec:
        for topic, msg in messages:
            rec("", topic, msg)
    return sum(rec.counts.values())


def _write_summary(out_dir: Path, summary: dict[str, Any]) -> None:
    def default(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(f"cannot write {type(o).__name__} to JSON")

    (out_dir / SUMMARY_NAME).write_text(json.dumps(summary, indent=2, sort_keys=True, default=default) + "\n")


def _run_summary(
    summary: dict[str, Any], cfg: RunConfig, rec: OfflineRecorder, wall: float, mode: str
) -> dict[str, Any]:
    """The evaluator's summary plus what ``swarmslam run`` adds that applies without a bus."""
    sim_t = float(summary.get("sim_time_s") or 0.0)
    return {
        **summary,
        "wall_s": wall,
        "realtime_factor": sim_t / wall if wall > 0 else None,
        "run_id": cfg.run_id,
        "recording": None if rec.path is None else str(rec.path),
        "messages": dict(sorted(rec.counts.items())),
        "mode": mode,
    }


def record_offline_run(cfg: RunConfig, out_dir: str | Path, smoother: bool = False) -> Path:
    """Simulate and filter ``cfg`` in one process, recording every message like a live run
    (``smoother``: with the smoother beside the filter).

    Writes ``out_dir/run.mcap`` and ``out_dir/summary.json``; returns the recording's path.
    For tests, and for ``reprocess`` users who have no live recording.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with OfflineRecorder(out / RECORDING_NAME, provenance(cfg, created_by="swarmslam offline")) as rec:
        summary = run_offline(cfg, source=sim_source(cfg), sink=rec, smoother=smoother)
    _write_summary(out, _run_summary(summary, cfg, rec, time.perf_counter() - t0, "offline"))
    return out / RECORDING_NAME


# ---------------------------------------------------------------------------------------------
# Reprocessing


def reprocess(
    source: str | Path | Recording,
    out_dir: str | Path,
    config: RunConfig | None = None,
    *,
    progress: bool = False,
    record: bool = True,
    smoother: bool | None = None,
) -> dict[str, Any]:
    """Run the recorded inputs through the filter nodes again; write a new recording and summary.

    ``source`` is a path or an already loaded Recording (with at least the input topics, and
    ``smoother_pose`` for the smoother to be found: ``REPROCESS_TOPICS``).
    ``config`` defaults to the recording's own; with it, every output message reproduces the
    recording's bytes (a VersionWarning says when package versions or source differ from the
    recording's). Input messages are decoded with ``messages.decode`` in file order and keep their
    recorded ``seq``; in ``out_dir/run.mcap`` their recorded bytes are copied, the outputs
    freshly encoded. A truncated recording is reprocessed up to its last complete chunk (warned
    by load_recording); when the inputs end before the run's end, the outputs stop there too and
    the summary says ``inputs_complete: false``. ``record=False`` writes only the summary (faster:
    for parameter studies that need the figures, not the messages). ``smoother`` runs the smoother
    beside the filter; None (default) when the recording's run had it (``recorded_smoother``).

    Returns what is written to ``out_dir/summary.json``: the evaluator's summary (absent when the
    inputs were incomplete) plus ``wall_s``, ``realtime_factor``, ``run_id``, ``recording``,
    ``messages`` (count per topic written), ``mode``, ``inputs_complete``, ``source_recording``
    and ``source_complete``.
    """
    t0 = time.perf_counter()
    rec = source if isinstance(source, Recording) else load_recording(source, topics=REPROCESS_TOPICS)
    cfg = config if config is not None else recorded_config(rec)
    meta = {**provenance(cfg, created_by="swarmslam reprocess"), "source_recording": str(rec.path)}
    smoother = recorded_smoother(rec) if smoother is None else smoother
    if rec.metadata:
        warn_if_versions_differ(rec, meta)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    out_path = out / RECORDING_NAME
    if out_path.exists() and out_path.resolve() == rec.path.resolve():
        raise ValueError(f"--out {out} would overwrite the recording being reprocessed: choose another folder")
    inputs = [m for m in rec.messages if m.topic in INPUT_TOPICS]
    with OfflineRecorder(out_path if record else None, meta) as writer:
        writer.copy_inputs = True
        feed = _InputFeed(inputs, writer, progress)
        nodes = filter_nodes(cfg, smoother)
        try:
            summary = run_offline(cfg, source=feed, sink=writer, nodes=nodes)
        except RuntimeError:
            if not feed.exhausted or all(n.finished for n in nodes):
                raise
            unfinished = [n.name for n in nodes if not n.finished]
            last_step = feed.last_step
            warnings.warn(
                f"{rec.path}: the recorded inputs end at step {last_step}, before the run's end "
                f"({', '.join(unfinished)} unfinished): outputs cover only what the inputs allow",
                SalvageWarning,
                stacklevel=2,
            )
            summary = {}
        finally:
            feed.close()
    result = _run_summary(summary, cfg, writer, time.perf_counter() - t0, "reprocess")
    result.update(inputs_complete=bool(summary), source_recording=str(rec.path), source_complete=rec.complete)
    _write_summary(out, result)
    return result


class _InputFeed:
    """The run_offline source for reprocess: decodes recorded inputs and copies their bytes out.

    Each message is copied to the new recording just before run_offline sees it, so the new
    file keeps the recording's interleaving of inputs and the outputs they cause.
    """

    def __init__(self, inputs: list[RecordedMessage], writer: OfflineRecorder, progress: bool) -> None:
        self.inputs = inputs
        self.writer = writer
        self.exhausted = False
        self.last_step = 0
        self._bar = None
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=len(inputs), unit="msg", desc="reprocess", mininterval=0.5)

    def __iter__(self) -> Iterator[tuple[str, str, dict[str, Any]]]:
        copy, bar = self.writer.copy, self._bar
        for i, m in enumerate(self.inputs):
            msg = decode(m.topic, m.data)
            copy(m)
            if bar is not None and i % _PROGRESS_BATCH == _PROGRESS_BATCH - 1:
                bar.update(_PROGRESS_BATCH)
            self.last_step = msg.get("step", self.last_step)
            yield SOURCE_SERVICE, m.topic, msg
        self.exhausted = True

    def close(self) -> None:
        if self._bar is not None:
            self._bar.update(self._bar.total - self._bar.n)
            self._bar.close()


# ---------------------------------------------------------------------------------------------
# Comparing recordings


@dataclass
class FieldDifference:
    """The first field in which two decoded messages differ.

    ``path`` is dotted for maps (``stats.pso_iterations``); for arrays ``index`` is the first
    differing element (None when dtype or shape differ), ``a`` and ``b`` the values there.
    """

    path: str
    a: Any
    b: Any
    index: tuple[int, ...] | None = None
    detail: str = ""

    def describe(self) -> str:
        where = self.path or "(message)"
        if self.index is not None:
            where += "[" + ", ".join(map(str, self.index)) + "]"
        text = f"{where}: {self.a!r} != {self.b!r}"
        return f"{text} ({self.detail})" if self.detail else text


@dataclass
class MessageDifference:
    """The first message of a channel that differs: position, sequence numbers and field."""

    topic: str
    index: int  # position within the channel, from 0
    sequence_a: int | None
    sequence_b: int | None
    log_time_a: int | None
    log_time_b: int | None
    reason: str  # "bytes differ", "missing in B", "missing in A"
    field: FieldDifference | None = None
    file_position: int = 0  # the message's position in its file, to find the earliest difference

    def describe(self) -> str:
        seq = self.sequence_a if self.sequence_a is not None else self.sequence_b
        t = self.log_time_a if self.log_time_a is not None else self.log_time_b
        head = f"{self.topic} message {self.index} (seq {seq}, t = {(t or 0) / 1e9:.3f} s): {self.reason}"
        return f"{head}; first differing field {self.field.describe()}" if self.field else head


@dataclass
class ChannelDiff:
    """One channel's comparison: message counts, how many differ, and the first difference."""

    topic: str
    count_a: int
    count_b: int
    differing: int = 0  # messages present in both files whose bytes differ
    first: MessageDifference | None = None
    last_bits: int = 0  # of the differing messages, those that differ only in floats' last bits

    @property
    def identical(self) -> bool:
        return self.count_a == self.count_b and self.differing == 0

    @property
    def last_bits_only(self) -> bool:
        """Same counts, and every differing message differs only in floats within LAST_BITS_ULPS."""
        return self.count_a == self.count_b and self.differing == self.last_bits


@dataclass
class DiffResult:
    """The comparison of two recordings channel by channel; ``first`` is the earliest difference in A."""

    path_a: Path
    path_b: Path
    channels: dict[str, ChannelDiff] = field(default_factory=dict)
    complete_a: bool = True
    complete_b: bool = True

    @property
    def identical(self) -> bool:
        return all(c.identical for c in self.channels.values())

    @property
    def last_bits_only(self) -> bool:
        """True when the recordings differ (if at all) only in floats' last bits: the kind of
        difference another CPU's rounding makes, not a change of behaviour (docs/architecture.md)."""
        return all(c.last_bits_only for c in self.channels.values())

    @property
    def first(self) -> MessageDifference | None:
        found = [c.first for c in self.channels.values() if c.first is not None]
        return min(found, key=lambda d: d.file_position) if found else None

    def describe(self) -> str:
        """A table of channels and, when they differ, the first differing message."""
        lines = [f"{'topic':16s} {'A':>8s} {'B':>8s} {'differing':>10s} {'last bits':>10s}"]
        for c in self.channels.values():
            mark = "" if c.identical else "  <- last bits" if c.last_bits_only else "  <- differs"
            lines.append(f"{c.topic:16s} {c.count_a:8d} {c.count_b:8d} {c.differing:10d} {c.last_bits:10d}{mark}")
        for label, complete, p in (("A", self.complete_a, self.path_a), ("B", self.complete_b, self.path_b)):
            if not complete:
                lines.append(f"note: {label} ({p}) is truncated: only its salvaged part was compared")
        first = self.first
        if first is None:
            n = sum(c.count_a for c in self.channels.values())
            lines.append(f"identical: {n} messages on {len(self.channels)} channels")
        else:
            lines.append(f"first difference: {first.describe()}")
            if self.last_bits_only:
                lines.append(
                    f"last bits only: every difference is a float within {LAST_BITS_ULPS} ulp, as another CPU's "
                    "rounding makes (not a change of behaviour)"
                )
        return "\n".join(lines)


LAST_BITS_ULPS = 64
"""Floats at most this many units in the last place apart (about 2^-46 relative) count as a
last-bit difference: what a different summation order or libm makes, not a change of behaviour."""


def _ordered(x: np.ndarray) -> np.ndarray:
    """float64 bits as int64 ordered like the floats (adjacent floats differ by 1)."""
    i = np.ascontiguousarray(x, dtype=np.float64).view(np.int64)
    return np.where(i < 0, np.int64(-(2**63)) - i, i)


def max_ulps(a: Any, b: Any) -> float | None:
    """The largest distance in ulps between corresponding floats of two decoded values.

    0 when they are equal bit for bit; None when they differ in anything but float values (types,
    keys, lengths, integers, strings, NaN against a number).
    """
    if type(a) is not type(b):
        return None
    if isinstance(a, dict):
        if list(a) != list(b):
            return None
        worst = 0.0
        for k in a:
            d = max_ulps(a[k], b[k])
            if d is None:
                return None
            worst = max(worst, d)
        return worst
    if isinstance(a, list | tuple):
        if len(a) != len(b):
            return None
        worst = 0.0
        for x, y in zip(a, b, strict=True):
            d = max_ulps(x, y)
            if d is None:
                return None
            worst = max(worst, d)
        return worst
    if isinstance(a, np.ndarray):
        if a.dtype != b.dtype or a.shape != b.shape:
            return None
        if a.dtype.kind != "f":
            return 0.0 if np.array_equal(a, b) else None
        return _array_ulps(a.astype(np.float64), b.astype(np.float64))
    if isinstance(a, float):
        return _array_ulps(np.array([a]), np.array([b]))
    return 0.0 if a == b else None


def _array_ulps(a: np.ndarray, b: np.ndarray) -> float | None:
    if a.size == 0:
        return 0.0
    na, nb = np.isnan(a), np.isnan(b)
    if not np.array_equal(na, nb):
        return None
    ia, ib = _ordered(np.where(na, 0.0, a)), _ordered(np.where(nb, 0.0, b))
    same_sign = (ia < 0) == (ib < 0)
    exact = np.abs(np.where(same_sign, ia - ib, 0)).astype(np.float64)  # no overflow within one sign
    apart = np.abs(ia.astype(np.float64) - ib.astype(np.float64))  # across zero: exact when small
    return float(np.max(np.where(same_sign, exact, apart)))


def _last_bits(ma: RecordedMessage, mb: RecordedMessage) -> bool:
    try:
        d = max_ulps(codec.unpack(ma.data), codec.unpack(mb.data))
    except codec.DecodeError:
        return False
    return d is not None and d <= LAST_BITS_ULPS


def _float_bits(x: float) -> bytes:
    return struct.pack("<d", x)


def first_field_difference(a: Any, b: Any, path: str = "") -> FieldDifference | None:
    """The first place where two decoded values differ bit for bit, or None when they are equal.

    Maps are walked in A's key order, then B's extra keys; floats and arrays compare by their
    bits, so -0.0 differs from 0.0 and NaN equals the same NaN.
    """
    if type(a) is not type(b):
        return FieldDifference(path, a, b, detail=f"type {type(a).__name__} vs {type(b).__name__}")
    if isinstance(a, dict):
        for k in a:
            sub = f"{path}.{k}" if path else str(k)
            if k not in b:
                return FieldDifference(sub, a[k], None, detail="missing in B")
            d = first_field_difference(a[k], b[k], sub)
            if d is not None:
                return d
        for k in b:
            if k not in a:
                return FieldDifference(f"{path}.{k}" if path else str(k), None, b[k], detail="missing in A")
        return None
    if isinstance(a, list | tuple):
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            d = first_field_difference(x, y, f"{path}[{i}]")
            if d is not None:
                return d
        if len(a) != len(b):
            return FieldDifference(path, len(a), len(b), detail="list lengths differ")
        return None
    if isinstance(a, np.ndarray):
        return _array_difference(a, b, path)
    if isinstance(a, float):
        return None if _float_bits(a) == _float_bits(b) else FieldDifference(path, a, b)
    return None if a == b else FieldDifference(path, a, b)


def _array_difference(a: np.ndarray, b: np.ndarray, path: str) -> FieldDifference | None:
    if a.dtype != b.dtype:
        return FieldDifference(path, str(a.dtype), str(b.dtype), detail="dtypes differ")
    if a.shape != b.shape:
        return FieldDifference(path, a.shape, b.shape, detail="shapes differ")
    if a.size == 0:
        return None
    size = a.dtype.itemsize
    ba = np.ascontiguousarray(a).view(np.uint8).reshape(a.shape + (size,))
    bb = np.ascontiguousarray(b).view(np.uint8).reshape(b.shape + (size,))
    neq = (ba != bb).any(axis=-1)
    if not neq.any():
        return None
    idx = tuple(int(i) for i in np.argwhere(neq)[0])
    detail = f"{int(neq.sum())} of {a.size} elements differ"
    return FieldDifference(path, a[idx].item(), b[idx].item(), index=idx, detail=detail)


def _message_difference(
    topic: str, index: int, ma: RecordedMessage, mb: RecordedMessage, pos: int
) -> MessageDifference:
    try:
        da, db = codec.unpack(ma.data), codec.unpack(mb.data)
    except codec.DecodeError as exc:
        fd = FieldDifference("", len(ma.data), len(mb.data), detail=f"cannot decode: {exc}")
    else:
        fd = first_field_difference(da, db) or FieldDifference(
            "", len(ma.data), len(mb.data), detail="same decoded values, different encoding (byte lengths shown)"
        )
    return MessageDifference(topic, index, ma.sequence, mb.sequence, ma.log_time, mb.log_time, "bytes differ", fd, pos)


def _by_topic(rec: Recording, topics: Iterable[str]) -> dict[str, list[tuple[int, RecordedMessage]]]:
    out: dict[str, list[tuple[int, RecordedMessage]]] = {t: [] for t in topics}
    for i, m in enumerate(rec.messages):
        lst = out.get(m.topic)
        if lst is not None:
            lst.append((i, m))
    return out


def diff_recordings(
    a: str | Path | Recording, b: str | Path | Recording, topics: Iterable[str] | None = None
) -> DiffResult:
    """Compare two recordings channel by channel, message by message, on their bytes.

    ``topics`` defaults to the recomputed topics (``RECOMPUTED_TOPICS``: the outputs and the state
    keyframes) present in either file;
    a topic asked for by name that is in neither file is a ValueError (a typo would otherwise
    pass as "identical"). Per channel: both counts, how many messages present in both differ,
    and the first difference, decoded to its first differing field. Truncated files are compared
    as far as they were salvaged (and a SalvageWarning is issued when they are loaded here).
    """
    wanted = tuple(dict.fromkeys(topics)) if topics is not None else RECOMPUTED_TOPICS
    ra = a if isinstance(a, Recording) else load_recording(a, topics=wanted)
    rb = b if isinstance(b, Recording) else load_recording(b, topics=wanted)
    ga, gb = _by_topic(ra, wanted), _by_topic(rb, wanted)
    if topics is None:
        wanted = tuple(t for t in wanted if ga[t] or gb[t])
    else:
        absent = [t for t in wanted if not ga[t] and not gb[t]]
        if absent:
            raise ValueError(f"topic(s) {', '.join(absent)} are in neither recording")
    result = DiffResult(ra.path, rb.path, complete_a=ra.complete, complete_b=rb.complete)
    for t in wanted:
        la, lb = ga[t], gb[t]
        ch = ChannelDiff(t, len(la), len(lb))
        for k, ((pa, ma), (_, mb)) in enumerate(zip(la, lb, strict=False)):
            if ma.data != mb.data:
                ch.differing += 1
                ch.last_bits += _last_bits(ma, mb)
                if ch.first is None:
                    ch.first = _message_difference(t, k, ma, mb, pa)
        if ch.first is None and len(la) != len(lb):
            n = min(len(la), len(lb))
            if len(la) > n:
                pa, ma = la[n]
                ch.first = MessageDifference(t, n, ma.sequence, None, ma.log_time, None, "missing in B", None, pa)
            else:
                pb, mb = lb[n]
                ch.first = MessageDifference(t, n, None, mb.sequence, None, mb.log_time, "missing in A", None, pb)
        result.channels[t] = ch
    return result


# ---------------------------------------------------------------------------------------------
# Inspecting


@dataclass
class ChannelInfo:
    """One channel of a recording: message count, log-time span, and sequence-number gaps."""

    topic: str
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    gaps: int = 0  # messages whose sequence is not the previous one's + 1 (the first must be 0)


def channel_infos(rec: Recording) -> dict[str, ChannelInfo]:
    """Per-topic counts, log-time spans and sequence gaps, topics in order of first appearance."""
    out: dict[str, ChannelInfo] = {}
    expected: dict[str, int] = {}
    for m in rec.messages:
        ci = out.get(m.topic)
        if ci is None:
            ci = out[m.topic] = ChannelInfo(m.topic, first_ns=m.log_time)
        if m.sequence != expected.get(m.topic, 0):
            ci.gaps += 1
        expected[m.topic] = m.sequence + 1
        ci.count += 1
        ci.last_ns = max(ci.last_ns, m.log_time)
    return out
