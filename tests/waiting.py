"""Waiting on a run's progress in tests: by the data it has recorded, not by a loaded clock. Every
wait that times out fails loudly."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path


def wait_until(condition: Callable[[], object], timeout: float, what: str, every: float = 0.02) -> None:
    """Until ``condition()`` is true; raise TimeoutError naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(every)


def wait_for_data(out: Path, size: int, timeout: float = 60.0) -> None:
    """Until the run folder's recording holds ``size`` bytes; TimeoutError after ``timeout`` seconds."""
    mcap = out / "run.mcap"
    wait_until(lambda: mcap.exists() and mcap.stat().st_size > size, timeout, f"{size} bytes in {mcap}")
