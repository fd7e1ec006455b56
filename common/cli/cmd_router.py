"""``swarmslam router``: a Zenoh router (router mode of the Zenoh library) for hosts without zenohd."""

from __future__ import annotations

import argparse
import signal
import threading
from typing import Any

from swarmslam.common.bus import make_config
from swarmslam.common.cli.busopts import add_tls_options, bus_extra


def register(sub: Any) -> None:
    p = sub.add_parser(
        "router",
        help="run a Zenoh router that joins services on several hosts",
        description="Run a Zenoh router in this process until SIGINT/SIGTERM. Services on other hosts connect to it "
        "with --mode client --connect tcp/<this host's address>:<port>. It listens on loopback only unless --listen "
        "names another address.",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable); default tcp/127.0.0.1:7447",
    )
    p.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="another router to join (repeatable)"
    )
    p.add_argument(
        "--lease-ms",
        type=int,
        metavar="MS",
        help="link lease: a host that vanishes silently is declared gone after this long (Zenoh default 10000)",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh JSON5 configuration to start from, e.g. with an access_control section; the options "
        "above are applied on top",
    )
    add_tls_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import zenoh

    base = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else None
    conf = make_config(
        args.connect, args.listen or ["tcp/127.0.0.1:7447"], mode="router", extra=bus_extra(args), base=base
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf):
        print(f"swarmslam router listening on {', '.join(args.listen or ['tcp/127.0.0.1:7447'])}", flush=True)
        stop.wait()
    return 0
