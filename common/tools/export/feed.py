"""The loop every export shares: stream a recording's messages into an exporter, count what it skipped.

An exporter is a callable ``handle(topic, message)``. A message it cannot use (a field missing
or malformed in a recording of another version) raises; the message is then skipped and counted,
the first few are logged, and the export goes on: one bad message must not lose the rest.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmslam.common.tools.export.stream import StreamStats, stream_recording

log = logging.getLogger("swarmslam.export")

Handler = Callable[[str, dict[str, Any]], None]
LOGGED_SKIPS = 5


@dataclass
class ExportResult:
    """What an export read and wrote."""

    source: Path
    out: Path
    read: int = 0  # messages handed to the exporter
    skipped: int = 0  # of them, those it could not use
    unvalidated: int = 0  # failed their schema, used as far as possible
    undecodable: int = 0
    complete: bool = True  # False: the recording was truncated; its complete chunks were exported
    seconds: float = 0.0
    files: list[Path] = field(default_factory=list)
    figures: dict[str, float] = field(default_factory=dict)  # e.g. the TUM export's fitted path RMS


def feed(
    source: str | Path, out: str | Path, handle: Handler, topics: Iterable[str], progress: bool = False
) -> ExportResult:
    """Stream ``source``'s ``topics`` into ``handle``; the result's counts say what happened."""
    t0 = time.monotonic()
    res = ExportResult(Path(source), Path(out))
    stats = StreamStats()
    items: Any = stream_recording(source, topics, stats)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="export", unit="msg", mininterval=0.5)
    try:
        for topic, _, msg in items:
            res.read += 1
            if bar is not None and res.read % 512 == 0:
                bar.update(512)
            try:
                handle(topic, msg)
            except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
                res.skipped += 1
                if res.skipped <= LOGGED_SKIPS:
                    log.warning(
                        "export: skipped a %s message (seq %s): %s: %s", topic, msg.get("seq"), type(exc).__name__, exc
                    )
    finally:
        if bar is not None:
            bar.close()
    res.unvalidated, res.undecodable, res.complete = stats.unvalidated, stats.undecodable, stats.complete
    res.seconds = time.monotonic() - t0
    return res


def prepare_output(source: Path, out: Path, force: bool, own_files: Iterable[str] = ()) -> None:
    """Refuse to overwrite ``out`` unless ``force``, or ever to touch ``source``.

    With ``force`` a file is replaced; a folder is removed only when it holds nothing but
    ``own_files`` (what an earlier export of the same kind wrote), so that a mistyped folder
    loses nothing.
    """
    src, dst = source.resolve(), out.resolve()
    if dst == src or dst in src.parents:
        raise ValueError(f"{out} would overwrite the recording being exported: choose another output")
    if out.exists() or out.is_symlink():
        if not force:
            raise FileExistsError(f"{out} exists: choose another name, or pass --force to replace it")
        if out.is_dir() and not out.is_symlink():
            others = sorted(p.name for p in out.iterdir() if p.name not in set(own_files) or not p.is_file())
            if others:
                raise FileExistsError(f"{out} holds files no export wrote ({', '.join(others[:5])}): not replacing it")
            shutil.rmtree(out)
        else:
            out.unlink()
    out.parent.mkdir(parents=True, exist_ok=True)
