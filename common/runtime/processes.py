"""Finding a run's service processes by their command line (for tests, benchmarks and tools that
kill or freeze one on purpose)."""

from __future__ import annotations

import time

import psutil

SUBCOMMANDS = {
    "sim": "sim",
    "replay-source": "replay-source",
    "pose_filter": "pose-filter",
    "mapper": "mapper",
    "evaluator": "evaluator",
    "recorder": "record",
    "monitor": "monitor",
}
"""The ``swarmslam`` subcommand that runs each service."""


def service_of(proc: psutil.Process) -> str | None:
    """The service a launched process runs (``swarmslam <subcommand> ...``), or None."""
    try:
        argv = proc.cmdline()
    except psutil.Error:
        return None
    if len(argv) < 4 or not argv[2].startswith("swarmslam."):
        return None
    return next((name for name, sub in SUBCOMMANDS.items() if sub == argv[3]), None)


def find_service(parent: int, service: str, *, exclude: int | None = None, timeout: float = 60.0) -> psutil.Process:
    """The process of ``service`` among the descendants of ``parent`` (a pid), waiting up to
    ``timeout`` seconds for it to start; ``exclude`` skips one pid (a killed predecessor).

    Raises TimeoutError naming the service when it does not appear: a wait never ends in silence.
    """
    if service not in SUBCOMMANDS:
        raise ValueError(f"unknown service {service!r}: use one of {', '.join(SUBCOMMANDS)}")
    deadline = time.monotonic() + timeout
    while True:
        try:
            children = psutil.Process(parent).children(recursive=True)
        except psutil.NoSuchProcess as exc:
            raise TimeoutError(f"{service}: its parent process {parent} is gone") from exc
        for c in children:
            if c.pid != exclude and service_of(c) == service:
                return c
        if time.monotonic() > deadline:
            raise TimeoutError(f"{service} process not found under pid {parent} within {timeout:g} s")
        time.sleep(0.05)
