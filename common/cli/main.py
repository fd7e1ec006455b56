"""``swarmslam``: one console script, a subcommand per task; each lives in its own module here.

A command module defines ``register(subparsers)``, which adds its parser and sets ``func`` to a
function taking the parsed arguments and returning an exit code. Known errors become a one-line
message and exit code 1.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

COMMANDS = [
    "run",
    "services",
    "scenarios",
    "replay",
    "reprocess",
    "diff",
    "info",
    "export",
    "import",
    "monitor",
    "router",
    "experiment",
    "world",
    "report",
    "bench",
]


# Subcommands registered by a module whose name differs from the command's.
OWNER = {
    "sim": "services",
    "pose-filter": "services",
    "mapper": "services",
    "evaluator": "services",
    "record": "services",
    "smoother": "services",
    "replay-source": "replay",
}


def _modules_for(argv: list[str] | None) -> list[str]:
    """Only the module that owns the command named in ``argv`` (fast service start-up); all for help."""
    args = sys.argv[1:] if argv is None else argv
    command = next((a for a in args if not a.startswith("-")), None)
    if command is None:
        return COMMANDS
    owner = OWNER.get(command, command)
    return [owner] if owner in COMMANDS else COMMANDS


def build_parser(argv: list[str] | None = None, all_commands: bool = True) -> argparse.ArgumentParser:
    """The CLI parser; with ``all_commands=False`` only the command named in ``argv`` is imported."""
    p = argparse.ArgumentParser(
        prog="swarmslam",
        description="Neuro-Fuzzy Multi Swarm FastSLAM: a distributed Zenoh pipeline with MCAP record and replay.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS if all_commands else _modules_for(argv):
        try:
            mod = importlib.import_module(f"swarmslam.common.cli.cmd_{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"swarmslam.common.cli.cmd_{name}":
                raise
            continue
        mod.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser(argv, all_commands=False).parse_args(argv)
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
    except Exception as exc:
        if type(exc).__name__ != "ZError":  # zenoh's own errors (bad config, unreachable endpoint)
            raise
        print(f"swarmslam {args.command}: zenoh error: {exc}", file=sys.stderr)
        return 1


def _exit_fast(code: int) -> None:
    """Leave without the interpreter's slow teardown of Zenoh and numpy threads.

    Used when the launcher runs a service (``python -m swarmslam.common.cli.main``): every
    service closes its session and files itself before returning, and a quick exit lets the
    launcher stop a run within its deadline after a failure.
    """
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    _exit_fast(main())
