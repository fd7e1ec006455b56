"""``swarmslam export``: a recording for other tools (Foxglove, ROS 2, evo); parses and prints only.

The library functions are in ``swarmslam.common.tools.export`` (``foxglove``, ``ros2``, ``tum``).
"""

from __future__ import annotations

import argparse
from typing import Any

FORMATS = ("foxglove", "ros2", "tum")

DESCRIPTION = """\
Convert a recording (simulated, reprocessed or imported) for tools outside this project. The
recording is streamed, so memory stays bounded however long the run; a truncated recording is
exported up to its last complete chunk; messages of topics or fields this version does not know
are skipped and counted.

  --to foxglove OUT.mcap  an MCAP file of Foxglove's well-known schemas: a 3-D scene (true and
                          estimated landmarks with 2-sigma ellipses, scan rays, paths), particles,
                          estimated and true poses and transforms, and plottable metrics
  --to ros2 DIR           a rosbag2 folder with MCAP storage (ROS 2 Jazzy message types):
                          Odometry, Path, PoseArray, MarkerArray and TFMessage topics
  --to tum DIR            DIR/est.txt and DIR/true.txt in TUM format (timestamp x y z qx qy qz qw),
                          one line per step with valid truth, for evo; prints the RMS position error
                          plain and after a rigid fit of the path onto the true path
"""

EPILOG = """\
examples:
  swarmslam export recordings/reference/run.mcap --to foxglove /tmp/run-foxglove.mcap
  swarmslam export run.mcap --to ros2 /tmp/run-bag          # then: ros2 bag info /tmp/run-bag
  swarmslam export run.mcap --to tum /tmp/run-tum           # then: evo_ape tum true.txt est.txt -a
details: docs/usage.md, "Foxglove, ROS 2 and evo"
"""


def register(sub: Any) -> None:
    p = sub.add_parser(
        "export",
        help="convert a recording for Foxglove (MCAP), ROS 2 (rosbag2) or evo (TUM trajectories)",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", metavar="FILE.mcap", help="the recording to export")
    p.add_argument("--to", dest="format", required=True, choices=FORMATS, help="the output format (see above)")
    p.add_argument("out", metavar="OUT", help="the output: an .mcap file for foxglove, a folder for ros2 and tum")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace OUT if it exists (a folder only when it holds nothing but an earlier export's files)",
    )
    p.add_argument(
        "--truth-heading",
        choices=("auto", "yes", "no"),
        default="auto",
        help="tum: whether true.txt carries the truth's heading; 'no' writes the identity orientation "
        "(a GPS reference has none: compare translation only). auto (default): what the recording's "
        "metadata says, else yes",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    progress = not args.quiet
    if args.format == "foxglove":
        from swarmslam.common.tools.export.foxglove import export_foxglove

        res = export_foxglove(args.file, args.out, force=args.force, progress=progress)
        hint = "open it in Foxglove (Open local file)"
    elif args.format == "ros2":
        from swarmslam.common.tools.export.ros2 import export_ros2

        res = export_ros2(args.file, args.out, force=args.force, progress=progress)
        hint = f"inspect it with: ros2 bag info {args.out}"
    else:
        from swarmslam.common.tools.export.tum import export_tum

        heading = {"auto": None, "yes": True, "no": False}[args.truth_heading]
        res = export_tum(args.file, args.out, truth_heading=heading, force=args.force, progress=progress)
        hint = f"compare with: evo_ape tum {args.out}/true.txt {args.out}/est.txt -a"
    what = f"{res.read} messages read in {res.seconds:.1f} s"
    if res.skipped:
        what += f", {res.skipped} skipped (see the warnings)"
    if res.unvalidated:
        what += f", {res.unvalidated} not matching this version's schemas"
    if not res.complete:
        what += ", recording truncated: exported its complete chunks"
    print(f"swarmslam export --to {args.format}: wrote {', '.join(str(f) for f in res.files)} ({what})")
    if args.format == "tum":
        _print_tum(res.figures)
    print(hint)
    return 0


def _print_tum(fig: dict[str, float]) -> None:
    print(f"  {'poses (steps with valid truth)':38s} {int(fig.get('poses', 0)):>10d}")
    if not fig.get("truth_heading", 1.0):
        print("  true.txt has no heading (identity orientation): compare translation only")
    for label, key, unit in (
        ("RMS position error", "rmse_position_m", "m"),
        ("RMS after a rigid fit of the path", "path_fit_rmse_m", "m"),
        ("  the fit's rotation", "path_fit_rotation_deg", "deg"),
        ("  the fit's shift", "path_fit_shift_m", "m"),
    ):
        if key in fig:
            print(f"  {label:38s} {fig[key]:>10.4f} {unit}")
