"""The offline engine beside Tim Bailey's FastSLAM 1.0 in plain C, in one sitting.

The C side is FasterSLAM's base build (github.com/RomeoV/FasterSLAM, built by you in a scratch
folder outside this repository: ``cmake -DCMAKE_BUILD_TYPE=Release .. && make FasterSlamExe``),
run as ``FasterSlamExe MAP 0 N`` on its text copy of Bailey's map (2 loops, its simulation
included). This side is ``swarmslam bench``'s offline fastslam1 case at N particles on Bailey's
map (the simulator's messages generated first, the filter timed). Both take the best of
``--repeat`` runs, alternating C and Python per particle count, so that load drifts hit both.

    python3 benchmarks/c_parity.py --exe /tmp/fs/build/fastslam1/FasterSlamExe \\
        --map /tmp/fs/src/input_data/example_webmap.mat --particles 100,1000,10000 --repeat 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def time_c(exe: str, map_file: str, n: int) -> float:
    t0 = time.perf_counter()
    subprocess.run([exe, map_file, "0", str(n)], check=True, capture_output=True)
    return time.perf_counter() - t0


def time_python(n: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        cmd = [sys.executable, "-m", "swarmslam.common.cli.main", "bench", "--skip-pipeline", "--skip-map-scaling"]
        cmd += ["--variants", "fastslam1", "--particles", str(n), "--repeat", "1", "--quiet", "--max-seconds", "600"]
        subprocess.run([*cmd, "--json", str(out)], check=True, capture_output=True)
        report = json.loads(out.read_text())
    case = next(c for c in report["cases"] if c["case"] == f"offline/fastslam1/{n}")
    if case["status"] != "ok":
        raise RuntimeError(f"bench case {case['case']}: {case['status']} {case['note']}")
    return float(case["wall_s"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exe", required=True, help="FasterSLAM's FasterSlamExe, built Release")
    ap.add_argument("--map", required=True, help="its text copy of Bailey's map (input_data/example_webmap.mat)")
    ap.add_argument("--particles", default="100,1000,10000", help="comma-separated particle counts")
    ap.add_argument("--repeat", type=int, default=3, help="runs per side and count; the best is kept (default 3)")
    args = ap.parse_args()
    print(f"load average before: {os.getloadavg()}")
    rows = []
    for n in [int(x) for x in args.particles.split(",")]:
        c_times, py_times = [], []
        for _ in range(args.repeat):
            c_times.append(time_c(args.exe, args.map, n))
            py_times.append(time_python(n))
        c, py = min(c_times), min(py_times)
        rows.append(
            {"particles": n, "c_s": c, "swarmslam_s": py, "ratio": py / c, "c_all": c_times, "py_all": py_times}
        )
        print(f"{n:>7d} particles: swarmslam {py:8.3f} s, plain C {c:8.3f} s, ratio {py / c:5.2f}", flush=True)
    print(f"load average after: {os.getloadavg()}")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
