"""``swarmslam import``: convert a real dataset into a recording the filters run on unchanged.

The library functions are ``common.tools.importers.utias.import_utias`` and
``common.tools.importers.table.import_table``; this module parses the options and prints what was
kept and dropped. Victoria Park: ``common.tools.importers.victoria_park.import_victoria_park``.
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
    register_victoria_park(formats)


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


def register_victoria_park(formats: Any) -> None:
    """The ``victoria-park`` subcommand (``common/tools/importers/victoria_park.py``)."""
    from swarmslam.common.tools.importers import victoria_park as vp

    v = formats.add_parser(
        "victoria-park",
        help="the Victoria Park dataset (Guivant and Nebot): a car among trees, a laser, GPS; no landmark ids",
        description="Convert the Victoria Park .mat file (ut/timeUt: encoder speed and steering every 25 ms; "
        "zt/timeZt: tree detections per laser scan; gps/timeGps) into a recording. Controls become steps of the "
        "'ackermann' model (pose at the rear axle, encoder 0.76 m left of it, wheelbase 2.83 m), split at scan "
        "times; each scan keeps all its detections, bearing turned to the vehicle frame (minus pi/2), ids -1 "
        "(unknown association); the trunk diameter is not carried. GPS, with its outliers removed by a Hampel "
        "filter, is the truth: valid only at the step nearest each fix, of the laser point (the antenna sits at "
        "the laser), without heading. The filter starts with the laser at the first fix after the car starts "
        "moving, heading along the first metres of the GPS track. The recording's configuration: FastSLAM 1.0, "
        "100 particles, unknown association (ml), scenario victoria-park. See "
        "swarmslam.common.tools.importers.victoria_park for the details.",
    )
    v.add_argument("file", metavar="FILE.mat", help="the dataset, e.g. <data folder>/victoria_park/VictoriaPark.mat")
    v.add_argument("--out", required=True, metavar="FILE.mcap", help="the recording to write (its folder is created)")
    v.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="import only the first S seconds after the first control record (default: all, 1548.6 s)",
    )
    rule = vp.OutlierRule()
    v.add_argument(
        "--outlier-window",
        type=int,
        default=rule.half_window,
        metavar="N",
        help="GPS outlier rule: the Hampel window holds N fixes on each side of a fix, within its segment "
        f"(default {rule.half_window})",
    )
    v.add_argument(
        "--outlier-sigmas",
        type=float,
        default=rule.sigmas,
        metavar="K",
        help="GPS outlier rule: a fix whose x or y is more than K robust standard deviations (1.4826 x the "
        f"window's median absolute deviation) from the window's median is removed (default {rule.sigmas})",
    )
    v.add_argument(
        "--outlier-floor",
        type=float,
        default=rule.floor,
        metavar="M",
        help="GPS outlier rule: but never for a distance under M metres; a fix alone in a dropout is removed "
        "when it lies more than M metres beyond the laser's path length from its neighbouring fixes "
        f"(default {rule.floor}; standing still the fixes scatter about 0.06 m)",
    )
    v.add_argument(
        "--outlier-gap",
        type=float,
        default=rule.gap,
        metavar="S",
        help="GPS outlier rule: fixes more than S seconds apart lie in different segments, and no Hampel "
        f"window spans a dropout (default {rule.gap}; GPS runs at 5 Hz)",
    )
    v.add_argument(
        "--heading-distance",
        type=float,
        default=vp.DEFAULT_HEADING_DISTANCE,
        metavar="M",
        help="start rule: the start heading is the direction of the GPS track over its first M metres from the "
        f"start fix (default {vp.DEFAULT_HEADING_DISTANCE})",
    )
    v.add_argument(
        "--scenario",
        default=vp.SCENARIO,
        metavar="NAME",
        help=f"noise preset recorded as the filter's configuration (default {vp.SCENARIO}; see 'swarmslam scenarios')",
    )
    v.add_argument(
        "--gate",
        type=gate_type,
        default=GATE_OFF,
        metavar="P|off",
        help="chi-square measurement gate recorded in the configuration (default off: the ml association's "
        "new-landmark threshold decides)",
    )
    v.set_defaults(func=run_victoria_park)


def run_victoria_park(args: argparse.Namespace) -> int:
    from swarmslam.common.tools.importers.victoria_park import OutlierRule, import_victoria_park

    if args.heading_distance <= 0:
        raise ValueError("--heading-distance must be positive")
    s = import_victoria_park(
        args.file,
        args.out,
        duration=args.duration,
        outlier_rule=OutlierRule(args.outlier_window, args.outlier_sigmas, args.outlier_floor, args.outlier_gap),
        heading_distance=args.heading_distance,
        scenario=args.scenario,
        gate_probability=None if args.gate == GATE_OFF else args.gate,
    )
    print(f"swarmslam import victoria-park: {s.duration_s:.1f} s -> {args.out}")
    rows = [
        ("control records", s.control_records),
        ("control steps", s.control_steps),
        ("  of them split at scan times", s.split_steps),
        ("scans in the file", s.scans_in_file),
        ("  dropped: outside the controls", s.scans_outside),
        ("  used", s.scans),
        ("  of them empty", s.empty_scans),
        ("detections", s.detections),
        ("  dropped: outside the controls", s.detections_outside),
        ("  used", s.detections_used),
        ("GPS fixes", s.gps_fixes),
        ("  alone in a dropout (reach test)", s.gps_isolated),
        ("  removed as outliers", s.gps_outliers),
        ("steps with a GPS fix (valid truth)", s.steps_with_truth),
    ]
    for label, value in rows:
        print(f"  {label:36s} {value:>8d}")
    print(
        f"  start: laser at the fix of {s.start_fix_t:.3f} s ({s.start_fix[0]:.2f}, {s.start_fix[1]:.2f}), heading "
        f"{s.start_heading_deg:.2f} deg from {s.heading_fixes} fixes up to {s.heading_fix_t:.3f} s"
    )
    print("  the truth is GPS at the laser, without heading: no heading figures; the filter runs with ml association")
    return 0
