"""``swarmslam``: one console script, a subcommand per task; each lives in its own module here.

A command module defines ``register(subparsers)``, which adds its parser and sets ``func`` to a
function taking the parsed arguments and returning an exit code. Known errors become a one-line
message and exit code 1 (STYLE.md §12).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMANDS = [
    "run",
    "services",
    "scenarios",
    "replay",
    "reprocess",
    "diff",
    "info",
    "monitor",
    "router",
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarmslam",
        description="Neuro-Fuzzy Multi Swarm FastSLAM: a distributed Zenoh pipeline with MCAP record and replay.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"swarmslam.services.cli.cmd_{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"swarmslam.services.cli.cmd_{name}":
                raise
            continue
        mod.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as exc:
        print(f"swarmslam {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
