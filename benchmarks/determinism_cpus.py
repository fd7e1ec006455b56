"""Determinism across CPU code paths: the reference recording under other BLAS kernels and NumPy dispatch.

A recording must replay to the same bytes on any x86-64-v3 CPU (docs/architecture.md,
"Determinism"). One machine cannot be another CPU, but it can run the code paths another CPU
would take where they are chosen at run time: OpenBLAS's kernel family (``OPENBLAS_CORETYPE``)
and NumPy's SIMD dispatch (``NPY_DISABLE_CPU_FEATURES``), and it can compile the kernels for an
older CPU than its own (``NUMBA_CPU_NAME``, with a cache folder of their own): narrower vectors and
no FMA instructions. For each setting this reprocesses the
committed reference recording with several variants and simulates its world again, and compares
the bytes with those of the default setting (fastslam1 with the recording itself). These
variables are set here only, per child process, never in tests or CI.

    python3 benchmarks/determinism_cpus.py --out /tmp/determinism
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "recordings" / "reference" / "run.mcap"
SETTINGS = {
    "default": {},
    "openblas Sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "openblas Nehalem": {"OPENBLAS_CORETYPE": "Nehalem"},
    "openblas Prescott": {"OPENBLAS_CORETYPE": "Prescott"},
    "numpy without X86_V3": {"NPY_DISABLE_CPU_FEATURES": "X86_V3"},
    "Prescott + numpy baseline": {"OPENBLAS_CORETYPE": "Prescott", "NPY_DISABLE_CPU_FEATURES": "X86_V3"},
    # numba takes the host's features unless told: name the CPU and give a feature to keep
    "numba code for x86-64 (SSE2)": {"NUMBA_CPU_NAME": "x86-64", "NUMBA_CPU_FEATURES": "+sse2"},
    "numba code for x86-64-v2": {"NUMBA_CPU_NAME": "x86-64-v2", "NUMBA_CPU_FEATURES": "+sse4.2"},
    "numba code for haswell, no FMA": {"NUMBA_CPU_NAME": "haswell", "NUMBA_CPU_FEATURES": "-fma"},
}
VARIANTS = ["fastslam1", "fastslam2", "nf-pso", "covmatch"]
SIMULATE = (
    "import sys; from pathlib import Path; "
    "from swarmslam.common.tools.replay import load_recording, recorded_config, record_offline_run; "
    "record_offline_run(recorded_config(load_recording(Path(sys.argv[1]), topics=('world',))), Path(sys.argv[2]))"
)


def swarmslam(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "swarmslam.common.cli.main", *args], env=env, capture_output=True, text=True
    )


def verdict(proc: subprocess.CompletedProcess) -> str:
    last = [line for line in proc.stdout.splitlines() if line.strip()]
    if proc.returncode == 0:
        return "identical"
    if any(line.startswith("last bits only") for line in last):
        return "last bits"
    return "DIFFERS"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="scratch folder for the reprocessed recordings")
    args = ap.parse_args()
    rows = []
    for name, extra in SETTINGS.items():
        env = {**os.environ, **extra}
        if "NUMBA_CPU_NAME" in extra:  # compiled afresh for that CPU, not loaded from this one's cache
            env["NUMBA_CACHE_DIR"] = str(args.out / name.replace(" ", "_") / "numba-cache")
        row = [name]
        for variant in VARIANTS:
            out = args.out / name.replace(" ", "_") / variant
            proc = swarmslam("reprocess", str(REFERENCE), "--variant", variant, "--out", str(out), env=env)
            if proc.returncode != 0:
                row.append(f"failed: {proc.stderr.strip().splitlines()[-1:]}")
                continue
            base = REFERENCE if variant == "fastslam1" else args.out / "default" / variant / "run.mcap"
            row.append(verdict(swarmslam("diff", str(base), str(out / "run.mcap"), env=env)))
        sim_out = args.out / name.replace(" ", "_") / "sim"
        subprocess.run([sys.executable, "-c", SIMULATE, str(REFERENCE), str(sim_out)], env=env, check=True)
        topics = ["world", "control", "truth", "scan", "end"]
        row.append(verdict(swarmslam("diff", str(REFERENCE), str(sim_out / "run.mcap"), "--topics", *topics, env=env)))
        rows.append(row)
        print(" | ".join(row), flush=True)
    header = ["setting", *VARIANTS, "simulator"]
    print()
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(row) + " |")
    return 0 if all(cell == "identical" for row in rows for cell in row[1:]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
