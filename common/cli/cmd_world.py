"""``swarmslam world generate``: families of random worlds as JSON files (``common/studies/worlds.py``)."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: Any) -> None:
    from swarmslam.common.studies.worlds import FAMILIES, MIN_TURN_RADIUS_M, WAYPOINT_SPACING_M

    p = sub.add_parser(
        "world",
        help="generate families of random worlds (closed loops with landmarks) as JSON files",
        description="Worlds for studies over many maps. 'generate' writes the worlds of a family as JSON files "
        "that --world reads (and that 'swarmslam experiment --worlds FAMILY:N' generates itself).",
    )
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    families = "; ".join(f"{f.name}: {f.description}" for f in FAMILIES.values())
    g = verbs.add_parser(
        "generate",
        help="write N worlds of a family, deterministically from a seed",
        description="Write worlds 0 .. N-1 of FAMILY as DIR/<family>-s<seed>-<index>.json: a closed loop that starts "
        "at the origin heading +x (the simulator's start pose), runs counter-clockwise and turns no tighter than "
        f"{MIN_TURN_RADIUS_M:g} m, with waypoints every {WAYPOINT_SPACING_M:g} m, landmarks along it and optionally "
        "clutter landmarks away from it. The same family, seed and index give the same bytes. Each file also "
        f"holds the shape, the drawn parameters and the loop's features. Families: {families}.",
    )
    g.add_argument("family", choices=sorted(FAMILIES), metavar="FAMILY", help=f"one of {', '.join(FAMILIES)}")
    g.add_argument("--seed", type=int, default=1, metavar="S", help="the family's seed (default 1)")
    g.add_argument("--count", type=int, default=10, metavar="N", help="how many worlds (default 10)")
    g.add_argument("--out", required=True, metavar="DIR", help="folder to write the JSON files to (created)")
    g.add_argument("--quiet", action="store_true", help="no progress bar, no listing")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from swarmslam.common.studies.worlds import write_family

    if args.count < 1:
        print("swarmslam world generate: --count must be at least 1")
        return 2
    paths = write_family(args.family, args.seed, args.count, args.out, progress=not args.quiet)
    if not args.quiet:
        import json

        for path in paths:
            w = json.loads(path.read_text())
            f = w["features"]
            print(
                f"  {path}  {w['shape']:<17} loop {f['loop_length_m']:7.1f} m  "
                f"{f['path_landmarks']:3d} path + {f['clutter_landmarks']:3d} clutter landmarks"
            )
    print(f"swarmslam world generate: {len(paths)} worlds of {args.family} (seed {args.seed}) in {args.out}")
    return 0
