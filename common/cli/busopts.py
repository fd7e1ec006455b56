"""Zenoh endpoint options shared by every command that joins the bus."""

from __future__ import annotations

import argparse
import json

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
        "(Zenoh's default 10000; the monitor, a best-effort consumer, always announces an hour)",
    )
    g.add_argument(
        "--zenoh",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="one Zenoh configuration entry, VALUE as JSON (repeatable), e.g. transport/link/tcp/so_sndbuf=65536",
    )

    add_tls_options(g)


def add_tls_options(g) -> None:
    g.add_argument(
        "--tls-ca", metavar="PEM", help="CA certificate that signs every peer's certificate (use tls/ endpoints)"
    )
    g.add_argument("--tls-cert", metavar="PEM", help="this service's certificate, for mutual TLS")
    g.add_argument(
        "--tls-key", metavar="PEM", help="this service's private key, for mutual TLS (never logged or recorded)"
    )


def bus_extra(args: argparse.Namespace) -> dict:
    """Zenoh config entries from the lease and TLS options (paths only: key material stays in files)."""
    extra: dict = zenoh_entries(getattr(args, "zenoh", None) or [])
    if getattr(args, "lease_ms", None):
        extra["transport/link/tx/lease"] = args.lease_ms
    if getattr(args, "tls_ca", None):
        extra["transport/link/tls/root_ca_certificate"] = args.tls_ca
    if getattr(args, "tls_cert", None) or getattr(args, "tls_key", None):
        if not (args.tls_cert and args.tls_key and args.tls_ca):
            raise ValueError("mutual TLS needs --tls-ca, --tls-cert and --tls-key together")
        extra.update(
            {
                "transport/link/tls/enable_mtls": True,
                "transport/link/tls/listen_certificate": args.tls_cert,
                "transport/link/tls/listen_private_key": args.tls_key,
                "transport/link/tls/connect_certificate": args.tls_cert,
                "transport/link/tls/connect_private_key": args.tls_key,
            }
        )
    return extra


def zenoh_entries(items: list[str]) -> dict:
    """``KEY=VALUE`` strings as Zenoh config entries: VALUE parsed as JSON, else taken as a string."""
    out: dict = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise ValueError(f"--zenoh {item!r}: give KEY=VALUE, e.g. transport/link/tx/lease=3000")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def open_bus(args: argparse.Namespace, run_id: str, service: str, lossy: bool = False) -> Bus:
    """The service's bus from its Zenoh options; ``lossy`` for a best-effort consumer (the monitor)."""
    extra = bus_extra(args) or None
    return Bus(run_id, service, connect=args.connect, listen=args.listen, mode=args.mode, lossy=lossy, extra=extra)
