"""Compiling the kernels once, before a run's services start, and saying so.

numba compiles a kernel the first time a process calls it and keeps the machine code on disk
(``NUMBA_CACHE_DIR``, else ``__pycache__`` beside the module). On a fresh install every filter
service would compile the same kernels at once, on a busy machine for over a minute, before it can
say it is ready. ``swarmslam run`` calls ``ensure_compiled`` first: when no stamp says this
configuration's kernels are cached, a child process (``common/tools/compile_kernels.py``) compiles
them by running the configuration on the small world for a few scans, reporting each kernel as
numba starts it; this module then writes the stamp.
The services then load warm kernels (docs/operations.md, "First run").
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

from swarmslam.common.config import RunConfig

_KERNEL_SOURCES = ("kernels.py", "fmath.py", "rng.py")
_COMMON = Path(__file__).resolve().parents[1]


def cache_root() -> Path:
    """Where numba keeps this installation's cached kernels (and where the stamps go)."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    return Path(env) if env else _COMMON / "__pycache__"


def stamp_path(cfg: RunConfig) -> Path:
    """The stamp of ``cfg``'s kernels: a digest of the kernel sources, numba's version, Python's,
    and what selects kernels and their signatures (variant, association, motion model)."""
    h = hashlib.sha256()
    for name in _KERNEL_SOURCES:
        h.update((_COMMON / name).read_bytes())
    f = cfg.filter
    key = [metadata.version("numba"), sys.version, f.variant, f.association, cfg.scenario.motion_model]
    h.update(json.dumps(key).encode())
    return cache_root() / f"swarmslam-compiled-{h.hexdigest()[:16]}.json"


def is_compiled(cfg: RunConfig) -> bool:
    return stamp_path(cfg).exists()


def ensure_compiled(cfg: RunConfig, report: Callable[[str], None] | None = None, timeout: float = 1800) -> float:
    """Compile ``cfg``'s kernels in a child process unless a stamp says they are cached; return the
    seconds it took (0 when warm). ``report`` gets one line per kernel as it starts compiling.
    Raises RuntimeError with the child's last error lines if compiling fails."""
    if is_compiled(cfg):
        return 0.0
    t0 = time.monotonic()
    cmd = [sys.executable, "-m", "swarmslam.common.tools.compile_kernels", json.dumps(cfg.to_dict())]
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert child.stdout is not None
    for line in child.stdout:
        if report is not None:
            report(line.rstrip("\n"))
    try:
        _, err = child.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        child.kill()
        raise RuntimeError(f"compiling the kernels took over {timeout:.0f} s") from None
    if child.returncode != 0:
        tail = "\n".join(err.strip().splitlines()[-5:])
        raise RuntimeError(f"compiling the kernels failed (exit {child.returncode}):\n{tail}")
    took = time.monotonic() - t0
    path = stamp_path(cfg)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"variant": cfg.filter.variant, "seconds": round(took, 1)}))
    except OSError:  # an unwritable cache: numba falls back to its user-wide one, and so do we next time
        pass
    return took
