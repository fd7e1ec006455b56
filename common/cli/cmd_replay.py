"""``swarmslam replay``: publish a recording's simulator streams on the bus for live services.

By default it starts pose filter, mapper, evaluator and recorder itself (as ``run`` does) and
replaces the simulator by a source process that publishes the recorded messages' bytes unchanged,
in recorded order, with the same flow control; ``--no-services`` only publishes, for services
that are already running on the bus.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from swarmslam.common import messages
from swarmslam.common.cli.busopts import add_bus_options, open_bus
from swarmslam.common.cli.cmd_run import add_launch_options, launch
from swarmslam.common.cli.cmd_services import add_restart_options
from swarmslam.common.cli.options import add_run_options, config_from_args, rate_type, warnings_to_stderr
from swarmslam.common.topology import PIPELINE

CONSUMERS = ",".join(PIPELINE)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "replay",
        help="publish a recording's simulator streams on the bus and let live services recompute",
        description="Publish the recorded simulator streams of FILE.mcap (world, control, truth, scan, end) onto the "
        "bus in recorded order. By default the pose filter, mapper, evaluator and recorder are started too and the "
        "new recording and summary.json go to --out; with the recording's configuration (the default: it is read "
        "from the MCAP metadata) every output message equals the original's byte for byte. Run options change "
        "only what they name; --world and --loops are refused (the streams are recorded). There is no --loop: a "
        "filter cannot restart in the middle of its own stream.",
    )
    p.add_argument("file", metavar="FILE.mcap", help="the recording to replay")
    p.add_argument(
        "--topics",
        default=",".join(messages.INPUT_TOPICS),
        metavar="LIST",
        help=f"comma-separated recorded topics to publish (default {','.join(messages.INPUT_TOPICS)}); "
        "leaving one out starves the services that need it",
    )
    p.add_argument(
        "--out", metavar="DIR", help="folder for the new run.mcap and summary.json (default recordings/<run id>-replay)"
    )
    p.add_argument(
        "--no-services",
        action="store_true",
        help="only publish: services are already running on the bus (use --connect)",
    )
    p.add_argument(
        "--expect",
        default=None,
        metavar="LIST",
        help=f"with --no-services: services to wait for before publishing (default {CONSUMERS})",
    )
    add_launch_options(p)
    add_run_options(p)
    add_bus_options(p)
    p.set_defaults(func=run)

    src = sub.add_parser("replay-source", help=argparse.SUPPRESS, description="internal: the publishing half of replay")
    src.add_argument("file")
    src.add_argument("--rate", type=rate_type, default=0.0)
    src.add_argument("--topics", default=",".join(messages.INPUT_TOPICS))
    src.add_argument("--expect", default=CONSUMERS)
    add_restart_options(src)
    add_run_options(src)
    add_bus_options(src)
    src.set_defaults(func=run_source)


def recorded_batches(path: str, topics: list[str]) -> Iterator[list[tuple[str, bytes, dict[str, Any]]]]:
    """The recorded input messages as one-message batches, bytes unchanged."""
    from swarmslam.common.tools.replay import load_recording

    unknown = set(topics) - set(messages.INPUT_TOPICS)
    if unknown:
        raise ValueError(
            f"--topics: {sorted(unknown)} are not simulator streams; choose from {', '.join(messages.INPUT_TOPICS)}"
        )
    rec = load_recording(path, topics=topics)
    for m in rec.messages:
        yield [(m.topic, m.data, messages.decode(m.topic, m.data))]


def _config(args: argparse.Namespace):
    from swarmslam.common.tools.replay import load_recording, recorded_config, warn_if_versions_differ

    if args.world or args.loops is not None:
        raise ValueError("the simulator's streams are recorded: --world and --loops cannot change them")
    rec = load_recording(args.file, topics=("world",))
    base = None if args.config else recorded_config(rec)
    warn_if_versions_differ(rec)
    cfg = config_from_args(args, base=base)
    if args.scenario and base is not None:
        cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, loops=base.scenario.loops))
    return cfg


def run(args: argparse.Namespace) -> int:
    with warnings_to_stderr("replay"):
        cfg = _config(args)
    rate = "max" if args.rate == 0 else str(args.rate)
    if args.no_services:
        from swarmslam.common.runtime import service_loop as service

        expect = [s for s in (args.expect or CONSUMERS).split(",") if s]
        bus = open_bus(args, cfg.run_id, "sim")
        try:
            svc = service.Service(bus, "sim")
            return service.serve_source(
                svc, recorded_batches(args.file, args.topics.split(",")), expect, rate=args.rate
            )
        finally:
            bus.close()
    out = Path(args.out) if args.out else Path("recordings") / f"{cfg.run_id}-replay"
    source = [
        "replay-source",
        str(Path(args.file).resolve()),
        "--rate",
        rate,
        "--topics",
        args.topics,
    ]
    return launch(cfg, out, source, args)


def run_source(args: argparse.Namespace) -> int:
    from swarmslam.common.runtime import service_loop as service

    cfg = config_from_args(args)
    bus = open_bus(args, cfg.run_id, "sim")
    try:
        svc = service.Service(bus, "sim")
        expect = [s for s in args.expect.split(",") if s]
        return service.serve_source(
            svc,
            recorded_batches(args.file, args.topics.split(",")),
            expect,
            rate=args.rate,
            restartable=[s for s in args.allow_restart.split(",") if s],
            restart_grace=args.restart_grace,
        )
    finally:
        bus.close()
