"""``swarmslam import``: convert a real dataset into a recording the filters run on unchanged.

The library functions are ``common.tools.importers.utias.import_utias`` and
``common.tools.importers.table.import_table``; this module parses the options and prints what was
kept and dropped.
"""

from __future__ import annotations

import argparse
from typing import Any

from swarmslam.common.cli.options import GATE_OFF, gate_type
from swarmslam.common.tools.importers.table import DEFAULT_MAX_TRUTH_GAP as TABLE_MAX_TRUTH_GAP
from swarmslam.common.tools.importers.table import import_table
from swarmslam.common.tools.importers.utias import (
    DEFAULT_GATE,
    DEFAULT_MAX_TRUTH_GAP,
    DEFAULT_ODOMETRY_DELAY,
    ImportStats,
    import_utias,
)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "import",
        help="convert a real dataset (UTIAS MRCLAM, or your own CSV tables) into a recording for reprocess, replay, "
        "monitor and export",
        description="Convert a real dataset into an MCAP recording with the input topics of a simulated run "
        "(world, control, truth, scan, end), so that 'swarmslam reprocess', 'replay' and 'monitor' run on it "
        "unchanged. The recording carries a run configuration (FastSLAM 1.0, 100 particles, the chosen scenario "
        "and gate) that reprocess and replay start from; their run options change it.",
    )
    formats = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    u = formats.add_parser(
        "utias",
        help="one robot of a UTIAS MRCLAM dataset (Leung et al., IJRR 2011)",
        description="Convert robot N of a UTIAS Multi-Robot Cooperative Localization and Mapping dataset folder "
        "(RobotN_Odometry.dat, RobotN_Measurement.dat, RobotN_Groundtruth.dat, Landmark_Groundtruth.dat, "
        "Barcodes.dat; any of Datasets 1-9). Odometry commands become control steps at their own times; the "
        "measurements of one timestamp become one scan, placed after a control step that ends at that time "
        "(an odometry interval that contains scan times is split there); measurements of robots and of unknown "
        "barcodes are dropped and counted; ground truth is the Vicon pose interpolated at every step, flagged "
        "invalid in gaps longer than --max-truth-gap; the world is the landmark ground truth, ids = subject "
        "numbers. See swarmslam.common.tools.importers.utias for the details.",
    )
    u.add_argument("dir", metavar="DIR", help="the dataset folder, e.g. .../MRCLAM_Dataset6")
    u.add_argument("--robot", type=int, required=True, metavar="N", help="which robot (1-5)")
    u.add_argument("--out", required=True, metavar="FILE.mcap", help="the recording to write (its folder is created)")
    u.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="import only the first S seconds after the first odometry record (default: all)",
    )
    u.add_argument(
        "--max-truth-gap",
        type=float,
        default=DEFAULT_MAX_TRUTH_GAP,
        metavar="S",
        help=f"a step inside a Vicon gap longer than S seconds has no valid truth and is not scored "
        f"(default {DEFAULT_MAX_TRUTH_GAP})",
    )
    u.add_argument(
        "--odometry-delay",
        type=float,
        default=DEFAULT_ODOMETRY_DELAY,
        metavar="S",
        help="shift every odometry time S seconds later: the logged commands lead the Vicon motion by about "
        f"0.2 s (default {DEFAULT_ODOMETRY_DELAY}; 0 keeps the recorded times)",
    )
    u.add_argument(
        "--scenario",
        default="utias",
        metavar="NAME",
        help="noise preset recorded as the filter's configuration (default utias; see 'swarmslam scenarios')",
    )
    u.add_argument(
        "--gate",
        type=gate_type,
        default=DEFAULT_GATE,
        metavar="P|off",
        help=f"chi-square measurement gate recorded in the configuration (default {DEFAULT_GATE}; 'off': none)",
    )
    u.set_defaults(func=run_utias)
    t = formats.add_parser(
        "table",
        help="your own robot's data as CSV files and a robot.yaml (docs/formats.md)",
        description="Convert a folder in the table format (docs/formats.md): robot.yaml (or robot.json: motion "
        "model, wheelbase, sensor noise, max range, field of view, filter settings), odometry.csv (t,v,turn_rate "
        "for the unicycle model or t,v,steer for the bicycle), detections.csv (t,range,bearing[,id]: rows "
        "sharing a time are one scan; without ids the filter runs with unknown data association), and "
        "optionally truth.csv (t,x,y[,heading]) and landmarks.csv (id,x,y). Times in seconds, angles in "
        "radians. As the UTIAS import: a command holds until the next odometry row, a scan follows a control "
        "step ending at its time, the truth is interpolated at every step and invalid in longer gaps.",
    )
    t.add_argument("dir", metavar="DIR", help="the folder holding robot.yaml and the CSV files")
    t.add_argument("--out", required=True, metavar="FILE.mcap", help="the recording to write (its folder is created)")
    t.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="import only the first S seconds after the first odometry row (default: all)",
    )
    t.add_argument(
        "--max-truth-gap",
        type=float,
        default=TABLE_MAX_TRUTH_GAP,
        metavar="S",
        help=f"a step between truth rows more than S seconds apart has no valid truth and is not scored "
        f"(default {TABLE_MAX_TRUTH_GAP})",
    )
    t.set_defaults(func=run_table)


def run_utias(args: argparse.Namespace) -> int:
    if args.max_truth_gap <= 0:
        raise ValueError("--max-truth-gap must be positive")
    gate = None if args.gate == GATE_OFF else args.gate
    stats = import_utias(
        args.dir,
        args.robot,
        args.out,
        duration=args.duration,
        max_truth_gap=args.max_truth_gap,
        odometry_delay=args.odometry_delay,
        scenario=args.scenario,
        gate_probability=gate,
    )
    print_stats(stats, args.out)
    return 0


def run_table(args: argparse.Namespace) -> int:
    s = import_table(args.dir, args.out, duration=args.duration, max_truth_gap=args.max_truth_gap)
    print(f"swarmslam import table {s.name}: {s.duration_s:.1f} s -> {args.out}")
    rows = [
        ("odometry rows", s.odometry_rows),
        ("  duplicate timestamps merged", s.duplicate_odometry),
        ("control steps", s.control_steps),
        ("  of them split at scan times", s.split_steps),
        ("detections", s.detections),
        ("  dropped: outside the odometry", s.detections_outside),
        ("  dropped: repeats in a scan", s.dropped_repeat),
        ("  used", s.detections_used),
        ("scans", s.scans),
        ("truth rows", s.truth_rows),
        ("steps without valid truth", s.steps_without_truth),
        ("true landmarks", s.landmarks),
    ]
    for label, value in rows:
        print(f"  {label:34s} {value:>8d}")
    if not s.with_ids:
        print("  detections have no ids: the recording's filter runs with unknown data association (ml)")
    if s.truth_rows and not s.truth_heading:
        print("  the truth has no heading: heading errors are meaningless; compare translation only")
    return 0


def print_stats(s: ImportStats, out: str) -> None:
    """What the import kept and dropped, one figure per line."""
    print(f"swarmslam import utias {s.dataset} robot {s.robot}: {s.duration_s:.1f} s -> {out}")
    rows = [
        ("odometry records", s.odometry_records),
        ("  duplicate timestamps merged", s.duplicate_odometry),
        ("control steps", s.control_steps),
        ("  of them split at scan times", s.split_steps),
        ("measurements", s.measurements),
        ("  dropped: robots", s.dropped_robot),
        ("  dropped: unknown barcodes", s.dropped_unknown),
        ("  dropped: repeats in a scan", s.dropped_repeat),
        ("  dropped: outside the odometry", s.measurements_outside),
        ("  used", s.measurements_used),
        ("scans", s.scans),
        ("steps without valid truth", s.steps_without_truth),
        ("landmarks", s.landmarks),
    ]
    for label, value in rows:
        print(f"  {label:34s} {value:>8d}")
