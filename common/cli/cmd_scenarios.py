"""``swarmslam scenarios``: list the shipped noise and sensor presets."""

from __future__ import annotations

import argparse
import dataclasses

from swarmslam.common.config import list_scenarios, load_scenario


def register(sub) -> None:
    p = sub.add_parser(
        "scenarios", help="list the scenario presets", description="List the scenario presets shipped with swarmslam."
    )
    p.add_argument("--show", metavar="NAME", help="print every parameter of one preset")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.show:
        for k, v in dataclasses.asdict(load_scenario(args.show)).items():
            print(f"{k:24s} {v}")
        return 0
    for name, desc in list_scenarios().items():
        print(f"{name:16s} {desc}")
    return 0
