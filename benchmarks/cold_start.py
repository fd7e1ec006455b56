"""A fresh install's first run on a busy machine: ``swarmslam run`` with an empty compile cache
beside N CPU-bound jobs, then the same command warm.

Each trial points ``NUMBA_CACHE_DIR`` at an empty folder, starts ``--jobs`` busy-looping processes,
runs the README's first command (``swarmslam run``, the default world and filter) and records its
exit code, wall time, the compile time it reported and the messages lost; then runs it again on
the now warm cache. The jobs are stopped after each trial.

    python3 benchmarks/cold_start.py --jobs 8 --trials 1 --out /tmp/cold
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path


def _burn() -> None:
    while True:
        pass


def run(out: Path, cache: Path) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    cmd = [sys.executable, "-m", "swarmslam.common.cli.main", "run", "--out", str(out)]
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.monotonic() - t0
    text = p.stdout + p.stderr
    compiled = re.search(r"compiled (\d+) kernels in (\d+) s", text)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    return {
        "code": p.returncode,
        "wall_s": round(wall, 1),
        "compile_s": int(compiled.group(2)) if compiled else 0,
        "kernels": int(compiled.group(1)) if compiled else 0,
        "lost": summary.get("messages_lost"),
        "last_line": text.strip().splitlines()[-1] if text.strip() else "",
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=8, help="CPU-bound jobs running beside the run (default 8)")
    ap.add_argument("--trials", type=int, default=1, help="cold-then-warm trials (default 1)")
    ap.add_argument("--out", default="/tmp/swarmslam-cold", help="folder for the runs and caches")
    args = ap.parse_args()
    root = Path(args.out)
    rows = []
    for k in range(args.trials):
        cache = root / f"cache{k}"
        shutil.rmtree(cache, ignore_errors=True)
        jobs = [mp.Process(target=_burn, daemon=True) for _ in range(args.jobs)]
        for j in jobs:
            j.start()
        try:
            cold = run(root / f"cold{k}", cache)
            warm = run(root / f"warm{k}", cache)
        finally:
            for j in jobs:
                j.terminate()
        rows.append({"trial": k, "jobs": args.jobs, "cold": cold, "warm": warm})
        print(json.dumps(rows[-1]), flush=True)
    ok = all(r["cold"]["code"] == 0 and r["warm"]["code"] == 0 for r in rows)
    print(f"{sum(r['cold']['code'] == 0 for r in rows)}/{len(rows)} cold runs succeeded beside {args.jobs} jobs")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
