"""Waiting on a run's progress in tests: by the data it has recorded, not by a loaded clock."""

from __future__ import annotations

import time
from pathlib import Path


def wait_for_data(out: Path, size: int, timeout: float = 60.0) -> None:
    """Until the run folder's recording holds ``size`` bytes (or ``timeout`` seconds pass)."""
    mcap = out / "run.mcap"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not (mcap.exists() and mcap.stat().st_size > size):
        time.sleep(0.05)
