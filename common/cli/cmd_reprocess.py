"""``swarmslam reprocess``: rerun a recording's simulator streams through the filter, offline.

The library function is ``services.replay_offline.reprocess``; this module only turns the
options into a configuration (the recording's own, with the named options on top) and prints.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from swarmslam.common.cli.cmd_run import TABLE, print_table, r_floor_warning
from swarmslam.common.cli.options import add_run_options, config_from_args, warnings_to_stderr
from swarmslam.common.tools.replay import (
    RECORDING_NAME,
    REPROCESS_TOPICS,
    SUMMARY_NAME,
    diff_recordings,
    load_recording,
    recorded_config,
    reprocess,
)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "reprocess",
        help="rerun a recording's simulator streams through the filter in one process (no Zenoh)",
        description="Read the recorded simulator streams (world, control, truth, scan, end) of FILE.mcap and run "
        "the pose filter, mapper and evaluator on them in one process, without a bus; write the new recording "
        f"({RECORDING_NAME}: the inputs copied, the outputs recomputed) and {SUMMARY_NAME} into --out. The "
        "configuration is the one stored in the recording; the run options below change only what they name "
        "(their defaults are the recording's, not those shown), and with none of them every output message "
        "equals the recording's byte for byte; --config replaces the recording's configuration as the base, and "
        "--world and --loops are refused (they would change the recorded streams, not the filter). A truncated "
        "recording is reprocessed up to its last complete chunk.",
    )
    p.add_argument("file", metavar="FILE.mcap", help="the recording to reprocess (a live run's or an offline one's)")
    p.add_argument(
        "--out",
        metavar="DIR",
        required=True,
        help=f"folder for the new {RECORDING_NAME} and {SUMMARY_NAME} (created if missing)",
    )
    p.add_argument("--progress", action="store_true", help="show a progress bar over the recorded input messages")
    p.add_argument(
        "--no-recording",
        dest="record",
        action="store_false",
        help=f"write only {SUMMARY_NAME}, not the new recording (faster, for parameter studies)",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="afterwards compare the new outputs with the recording's and exit 1 on any difference "
        "(expected to differ when run options change the configuration)",
    )
    add_run_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.world or args.loops is not None:
        raise ValueError(
            "the simulator's streams are recorded: --world and --loops cannot change them "
            "(record a new run with 'swarmslam run' instead)"
        )
    with warnings_to_stderr("reprocess"):
        rec = load_recording(args.file, topics=REPROCESS_TOPICS)
        base = None if args.config else recorded_config(rec)
        cfg = config_from_args(args, base=base)
        if args.scenario and base is not None:  # a preset's loop count must not hide the recorded one
            cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, loops=base.scenario.loops))
        if args.check and not args.record:
            raise ValueError("--check compares the new recording with the old: it cannot go with --no-recording")
        summary = reprocess(rec, args.out, cfg, progress=args.progress, record=args.record)
    print_summary(summary)
    warning = r_floor_warning(summary, cfg.filter.r_floor_sigma)
    if warning:
        print(f"  {warning}")
    out = Path(args.out)
    if args.record:
        print(f"  recording: {out / RECORDING_NAME}")
    print(f"  summary:   {out / SUMMARY_NAME}")
    if not summary["inputs_complete"]:
        print("  the recorded inputs end before the run's end: no final summary")
    if args.check:
        with warnings_to_stderr("reprocess"):
            result = diff_recordings(args.file, out / RECORDING_NAME)
        print(result.describe())
        return 0 if result.identical else 1
    return 0


def print_summary(s: dict[str, Any]) -> None:
    """The headline figures of a reprocessed run, one per line."""
    print(
        f"swarmslam reprocess {s.get('source_recording')}: {s.get('variant', '?')} with "
        f"{s.get('particles', '?') or 'no'} particles, seed {s.get('seed', '?')}"
    )
    print_table(s, [row for row in TABLE if not row[0].startswith("messages_")])
