"""Where a service's start-up goes: the interpreter, the imports, the Zenoh session, the kernel load.

Each piece is timed in fresh processes (``--repeat`` times, the median is printed): a bare
``python3 -c pass``; importing each consuming service's node module; opening a Zenoh session
(``Bus``) after those imports; ``kernels.warm_up()`` (loading the cached kernels) after them. Then
``swarmslam bench``'s pipeline case gives the whole run's start-up to the first scan and the time
from the last map to the return, with ``--pipeline`` (default on).

    python3 benchmarks/startup_split.py --repeat 3
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

MODULES = {
    "pose_filter": "swarmslam.services.pose_filter.node",
    "mapper": "swarmslam.services.mapper.node",
    "evaluator": "swarmslam.services.evaluator.node",
}

PIECE = """
import sys, time, json
t0 = time.perf_counter()
import {module}
t1 = time.perf_counter()
from swarmslam.common.bus import Bus
bus = Bus("startup", "probe")
t2 = time.perf_counter()
from swarmslam.common import kernels
kernels.warm_up()
t3 = time.perf_counter()
bus.close()
print(json.dumps({{"import_s": t1 - t0, "session_s": t2 - t1, "kernels_s": t3 - t2}}))
"""


def _time(cmd: list[str]) -> float:
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import subprocess, sys, time; t = time.perf_counter(); "
            "subprocess.run(sys.argv[1:], check=True); print(time.perf_counter() - t)",
            *cmd,
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    return float(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="fresh processes per piece (default 3; the median)")
    ap.add_argument("--no-pipeline", action="store_true", help="skip the whole-run measurement (bench's pipeline case)")
    args = ap.parse_args()
    bare = statistics.median(_time([sys.executable, "-c", "pass"]) for _ in range(args.repeat))
    print(f"interpreter start and exit: {bare:.3f} s")
    rows = {}
    for name, module in MODULES.items():
        runs = []
        for _ in range(args.repeat):
            p = subprocess.run([sys.executable, "-c", PIECE.format(module=module)], capture_output=True, text=True)
            if p.returncode != 0:
                raise SystemExit(f"{name}: {p.stderr.strip().splitlines()[-1]}")
            runs.append(json.loads(p.stdout.strip().splitlines()[-1]))
        rows[name] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        r = rows[name]
        print(
            f"{name:12s} import {r['import_s']:.3f} s, Zenoh session {r['session_s']:.3f} s, kernel load {r['kernels_s']:.3f} s"
        )
    if not args.no_pipeline:
        from swarmslam.common.studies import bench as B
        from swarmslam.common.world import bailey_map

        c = B.bench_pipeline(str(bailey_map()), progress=False).as_dict()
        print(
            f"pipeline (100 particles, --rate max): start-up to the first scan {c['startup_s']:.2f} s, "
            f"streaming {c['stream_s']:.2f} s, last map to the return {c['shutdown_s']:.2f} s, wall {c['wall_s']:.2f} s"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
