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


def open_bus(args: argparse.Namespace, run_id: str, service: str, lossy: bool = False) -> Bus:
    return Bus(run_id, service, connect=args.connect, listen=args.listen, mode=args.mode, lossy=lossy)
