"""``swarmslam info``: what a recording holds: topics, counts, duration, configuration, provenance."""

from __future__ import annotations

import argparse
import json
from typing import Any

from swarmslam.common.recording import FORMAT_VERSION, Recording
from swarmslam.common.tools.replay import channel_infos, load_recording

CONFIG_SHOWN = [
    ("run id", ("run_id",)),
    ("seed", ("seed",)),
    ("world", ("world",)),
    ("scenario", ("scenario", "name")),
    ("loops", ("scenario", "loops")),
    ("variant", ("filter", "variant")),
    ("particles", ("filter", "particles")),
    ("sampler", ("filter", "sampler")),
    ("weighting", ("filter", "weighting")),
    ("swarms", ("filter", "swarms")),
    ("adapt R", ("filter", "adapt_r")),
    ("known map", ("filter", "known_map")),
]


def register(sub: Any) -> None:
    p = sub.add_parser(
        "info",
        help="print a recording's topics, message counts, duration and configuration",
        description="Print what an MCAP recording holds: each topic with its message count, sim-time span and "
        "sequence gaps (messages lost before recording), the run's duration in sim time, its configuration, "
        "the package versions and git revision it was made with, and whether the file is complete or was "
        "salvaged from a truncated one (and how much of it).",
    )
    p.add_argument("file", metavar="FILE.mcap", help="the recording to describe")
    p.add_argument("--full-config", action="store_true", help="also print the whole stored configuration as JSON")
    p.set_defaults(func=run)


def _get(d: dict[str, Any], path: tuple[str, ...]) -> Any:
    """A nested value of the stored configuration, None when absent (older or foreign recordings)."""
    cur: Any = d
    for k in path:
        if not isinstance(cur, dict):
            return None
        cur = cur.get(k)
    return cur


def describe(rec: Recording, full_config: bool = False) -> str:
    """The text ``info`` prints for a loaded recording."""
    lines = [f"recording   {rec.path} ({rec.total_bytes} bytes)"]
    if rec.complete:
        lines.append("status      complete")
    else:
        lines.append(
            f"status      truncated or damaged: salvaged {len(rec.messages)} messages from the first "
            f"{rec.salvaged_bytes} of {rec.total_bytes} bytes (up to its last complete chunk)"
        )
    meta = rec.metadata
    infos = channel_infos(rec)
    if infos:
        t0 = min(c.first_ns for c in infos.values()) / 1e9
        t1 = max(c.last_ns for c in infos.values()) / 1e9
        lines.append(f"duration    {t1 - t0:.3f} s of sim time ({t0:.3f} to {t1:.3f} s)")
    lines.append(f"messages    {len(rec.messages)} on {len(infos)} topics")
    lines.append(f"  {'topic':24s} {'messages':>9s} {'first t':>10s} {'last t':>10s} {'gaps':>5s}")
    for c in infos.values():
        lines.append(f"  {c.topic:24s} {c.count:9d} {c.first_ns / 1e9:10.3f} {c.last_ns / 1e9:10.3f} {c.gaps:5d}")
    if not meta:
        lines.append("metadata    none (no 'swarmslam' metadata record: reprocess needs --config)")
        return "\n".join(lines)
    cfg = meta.get("config") or {}
    lines.append("configuration")
    for label, path in CONFIG_SHOWN:
        lines.append(f"  {label:12s} {_get(cfg, path)}")
    fmt = meta.get("format_version")
    lines.append(
        f"format      {fmt if fmt is not None else '1 (unversioned: written before format versions)'}"
        f" (this swarmslam reads {FORMAT_VERSION})"
    )
    lines.append(f"created by  {meta.get('created_by', 'unknown')}")
    lines.append(f"git         {meta.get('git_revision', 'unknown')}")
    versions = meta.get("versions") or {}
    lines.append("versions    " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items())))
    for k in sorted(set(meta) - {"config", "created_by", "format_version", "git_revision", "versions"}):
        lines.append(f"{k:11s} {meta[k]}")
    if full_config:
        lines.append(json.dumps(cfg, indent=2, sort_keys=True))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    rec = load_recording(args.file, warn=False, upgrade=False)  # the status line reports the salvage
    print(describe(rec, args.full_config))
    return 0
