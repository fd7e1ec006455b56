"""What a recording must carry to be replayed: configuration, package versions, git revision."""

from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

from swarmslam.common.recording import FORMAT_VERSION

PACKAGES = ("swarmslam", "numpy", "scipy", "numba", "llvmlite", "msgpack", "mcap", "eclipse-zenoh")


def versions() -> dict[str, str]:
    libc, libc_version = platform.libc_ver()
    out = {"python": platform.python_version(), "libc": f"{libc} {libc_version}".strip() or "unknown"}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_revision() -> str:
    """The source tree's commit (with '+dirty' for uncommitted changes), or 'unknown'."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "--no-optional-locks", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(config: dict[str, Any], created_by: str) -> dict[str, Any]:
    """The metadata record of a recording."""
    return {
        "config": config,
        "format_version": FORMAT_VERSION,
        "versions": versions(),
        "git_revision": git_revision(),
        "created_by": created_by,
    }
