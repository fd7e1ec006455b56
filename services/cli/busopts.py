"""Zenoh endpoint options shared by every command that joins the bus."""

from __future__ import annotations

import argparse

from swarmslam.common.bus import Bus


def add_bus_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Zenoh")
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on; default tcp/127.0.0.1:0 (loopback only, any port)",
    )
    g.add_argument(
        "--mode", choices=["peer", "client", "router"], default="peer", help="Zenoh session mode (default peer)"
    )
    g.add_argument(
        "--lease-ms",
        type=int,
        metavar="MS",
        help="link lease: a peer that vanishes silently (a cut link) is declared gone after this long "
        "(Zenoh's default 10000)",
    )


def open_bus(args: argparse.Namespace, run_id: str, service: str, lossy: bool = False) -> Bus:
    extra = {"transport/link/tx/lease": args.lease_ms} if getattr(args, "lease_ms", None) else None
    return Bus(run_id, service, connect=args.connect, listen=args.listen, mode=args.mode, lossy=lossy, extra=extra)
