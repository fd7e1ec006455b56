"""``swarmslam bench --compare REV``: an older revision's bench beside this one's, in one invocation.

Only figures measured together compare (the host's speed varies about twofold from day to day), so
the older revision is exported from git (``git archive``) into a cache folder, given a ``swarmslam``
package of its own (links to its ``common`` and ``services``), and benched in a child process with
the same options; then this revision's bench runs the same way, and the cases both ran are printed
with the ratios new/old. The exported tree keeps its numba cache, so a second comparison with the
same revision does not compile again. Revisions from the layout with ``common/cli/main.py`` on
can be compared.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "swarmslam" / "revisions"

_CHILD = (
    "import sys; sys.path.insert(0, sys.argv[1]); from swarmslam.common.cli.main import main; "
    "sys.exit(main(sys.argv[2:]))"
)


def resolve(rev: str, repo: Path = REPO) -> str:
    """The full commit hash of ``rev``; ValueError, saying what to do, when git cannot find it."""
    try:
        out = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "--verify", f"{rev}^{{commit}}"],
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError) as exc:
        raise ValueError(
            f"--compare {rev}: not a revision of the git checkout at {repo} (bench --compare needs the "
            "source in a git checkout; give a commit, tag or branch it knows)"
        ) from exc
    return out.stdout.strip()


def export_revision(commit: str, repo: Path = REPO, cache: Path = CACHE) -> Path:
    """A folder holding ``swarmslam/common`` and ``swarmslam/services`` of ``commit`` (exported once)."""
    root = cache / commit
    pkgs = root / "pkgs"
    if (pkgs / "swarmslam" / "common" / "cli" / "main.py").is_file():
        return pkgs
    tree = root / "tree"
    tree.mkdir(parents=True, exist_ok=True)
    data = subprocess.run(["git", "-C", str(repo), "archive", commit], capture_output=True, check=True).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(tree, filter="data")
    if not (tree / "common" / "cli" / "main.py").is_file():
        raise ValueError(f"revision {commit[:10]} predates common/cli/main.py: bench --compare cannot run it")
    (pkgs / "swarmslam").mkdir(parents=True, exist_ok=True)
    for name in ("common", "services"):
        link = pkgs / "swarmslam" / name
        if not link.exists():
            link.symlink_to(tree / name, target_is_directory=True)
    return pkgs


def child_env(pkgs: Path | None) -> dict[str, str]:
    """The bench child's environment: with ``pkgs`` first on PYTHONPATH, so that the processes it
    starts (the pipeline's services, ``python -m swarmslam...``) import that revision too, not the
    installed one."""
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    if pkgs is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pkgs), *filter(None, [os.environ.get("PYTHONPATH")])])
    return env


def run_bench(pkgs: Path | None, argv: list[str], label: str) -> dict[str, Any]:
    """Run ``swarmslam bench argv`` in a child (``pkgs``: an exported revision; None: this one);
    return its JSON report. Its table goes to this process's output, headed by ``label``."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        if pkgs is None:
            cmd = [sys.executable, "-m", "swarmslam.common.cli.main"]
        else:
            cmd = [sys.executable, "-c", _CHILD, str(pkgs)]
        print(f"\n=== {label} ===", flush=True)
        p = subprocess.run([*cmd, "bench", *argv, "--json", str(out)], env=child_env(pkgs))
        if not out.exists():
            raise RuntimeError(f"the bench of {label} wrote no report (exit {p.returncode})")
        return json.loads(out.read_text())


def _figures(case: dict[str, Any]) -> dict[str, float]:
    keys = ["wall_s", "per_scan_ms", "peak_rss_mb"]
    if case.get("kind") == "pipeline":
        keys += ["service_p99_ms", "latency_p99_ms"]
    return {k: case[k] for k in keys if isinstance(case.get(k), int | float)}


def compare_table(old: dict[str, Any], new: dict[str, Any], old_label: str, new_label: str) -> str:
    """The cases both reports ran ok, each figure old, new and new/old."""
    olds = {c["case"]: c for c in old["cases"] if c["status"] == "ok"}
    head = f"{'case':26s} {'figure':16s} {old_label:>12s} {new_label:>12s} {'new/old':>8s}"
    lines = [head, "-" * len(head)]
    for c in new["cases"]:
        o = olds.get(c["case"])
        if c["status"] != "ok" or o is None:
            continue
        fo, fn = _figures(o), _figures(c)
        for k in fn:
            if k in fo:
                ratio = fn[k] / fo[k] if fo[k] else float("nan")
                lines.append(f"{c['case']:26s} {k:16s} {fo[k]:12.4g} {fn[k]:12.4g} {ratio:8.2f}")
    return "\n".join(lines)


def bench_argv(argv: list[str]) -> list[str]:
    """The bench options of a command line, without ``--compare`` and ``--json`` (and their values)."""
    out: list[str] = []
    skip = False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--compare", "--json"):
            skip = True
            continue
        if a.startswith(("--compare=", "--json=")):
            continue
        out.append(a)
    return out
