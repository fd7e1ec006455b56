"""Load and soak: many consecutive full runs with zero loss, and a long run with bounded memory.

Two parts, each optional:

* ``--runs N``: N consecutive ``swarmslam run`` at ``--rate max`` (default 20 runs, 1,000 particles,
  Bailey's map, 2 loops, seeds 1..N); the table gives wall time, real-time factor, messages lost
  and rejected per run. Any loss is a failure (exit 1).
* ``--soak-loops L``: one run of L laps (default 20, 100 particles) while every service's resident
  memory is sampled every 0.5 s (psutil). Memory is "bounded" when the peak over the second half
  of the run exceeds the peak of the first tenth (the warm-up, two laps of twenty: imports,
  compiled kernels, the whole map seen) by no more than ``--margin`` (default 10 %). The samples are written as
  JSON, and a PNG of memory against time beside it.

    python3 benchmarks/soak.py --runs 20 --particles 1000 --soak-loops 20 --out /tmp/soak
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import psutil

from swarmslam.common.runtime.processes import service_of
from swarmslam.common.studies.experiment import resolve_world


def run_once(
    args: argparse.Namespace, seed: int, loops: int, particles: int, out: Path, sample: bool
) -> dict[str, Any]:
    """One ``swarmslam run``; with ``sample``, every service's RSS over time."""
    cmd = [
        sys.executable,
        "-m",
        "swarmslam.common.cli.main",
        "run",
        "--world",
        args.world,
        "--particles",
        str(particles),
        "--seed",
        str(seed),
        "--loops",
        str(loops),
        "--rate",
        "max",
        "--quiet",
        "--out",
        str(out),
    ]
    t0 = time.monotonic()
    launcher = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    samples: dict[str, list[tuple[float, float]]] = {}
    while launcher.poll() is None:
        if sample:
            try:
                children = psutil.Process(launcher.pid).children(recursive=True)
            except psutil.Error:
                children = []
            now = time.monotonic() - t0
            for c in children:
                name = service_of(c)
                if name is None:
                    continue
                with contextlib.suppress(psutil.Error):
                    samples.setdefault(name, []).append((now, c.memory_info().rss / 2**20))
        time.sleep(0.5)
    stderr = launcher.stderr.read() if launcher.stderr else ""
    summary_path = out / "summary.json"
    if launcher.returncode != 0 or not summary_path.exists():
        return {"seed": seed, "ok": False, "error": stderr.strip()[-2000:], "exit": launcher.returncode}
    s = json.loads(summary_path.read_text())
    return {
        "seed": seed,
        "ok": True,
        "wall_s": s.get("wall_s"),
        "rtf": s.get("realtime_factor"),
        "lost": s.get("messages_lost"),
        "rejected": s.get("messages_rejected"),
        "rmse_position_m": s.get("rmse_position_m"),
        "memory_mb": samples,
    }


def memory_verdict(samples: dict[str, list[tuple[float, float]]], margin: float) -> dict[str, dict[str, float]]:
    """Per service: peak RSS in the warm-up (the first tenth of the run), peak in the second half, growth."""
    out: dict[str, dict[str, float]] = {}
    for name, pts in samples.items():
        if len(pts) < 10:
            continue
        t_end = pts[-1][0]
        warm = max(m for t, m in pts if t <= 0.1 * t_end)
        late = max(m for t, m in pts if t >= 0.5 * t_end)
        growth = late / warm - 1.0
        out[name] = {"warm_mb": warm, "late_peak_mb": late, "growth": growth, "bounded": float(growth <= margin)}
    return out


def plot_memory(samples: dict[str, list[tuple[float, float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for name, pts in sorted(samples.items()):
        ax.plot([t for t, _ in pts], [m for _, m in pts], label=name)
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel("resident memory (MiB)")
    ax.set_title("memory of each service over a long run")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20, help="consecutive full runs (0: skip); default 20")
    ap.add_argument("--particles", type=int, default=1000, help="particles of the consecutive runs; default 1000")
    ap.add_argument("--loops", type=int, default=2, help="laps of each consecutive run; default 2")
    ap.add_argument("--soak-loops", type=int, default=20, help="laps of the memory soak run (0: skip); default 20")
    ap.add_argument("--soak-particles", type=int, default=100, help="particles of the soak run; default 100")
    ap.add_argument("--margin", type=float, default=0.10, help="allowed memory growth after warm-up; default 0.10")
    ap.add_argument(
        "--world",
        help="world: Bailey's .mat, a JSON world or a shipped one (e.g. small); default Bailey's map in the data "
        "folder ($SWARMSLAM_DATA)",
    )
    ap.add_argument("--out", type=Path, required=True, help="folder for the runs, soak.json and soak_memory.png")
    args = ap.parse_args()
    try:
        args.world, _ = resolve_world(args.world)
    except FileNotFoundError as exc:
        print(exc)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"runs": [], "soak": None}
    failed = False
    if args.runs:
        print(f"{'run':>4} {'seed':>4} {'wall s':>8} {'RT x':>7} {'lost':>5} {'rejected':>8} {'rmse m':>7}")
        for i in range(args.runs):
            r = run_once(args, i + 1, args.loops, args.particles, args.out / f"run-{i + 1}", sample=False)
            r.pop("memory_mb", None)
            report["runs"].append(r)
            if not r["ok"]:
                failed = True
                print(f"{i + 1:>4} {r['seed']:>4} FAILED (exit {r['exit']}): {r['error'][-300:]}")
                continue
            failed |= bool(r["lost"]) or bool(r["rejected"])
            print(
                f"{i + 1:>4} {r['seed']:>4} {r['wall_s']:8.2f} {r['rtf']:7.1f} {r['lost']:5d} {r['rejected']:8d} "
                f"{r['rmse_position_m']:7.2f}",
                flush=True,
            )
        lost = sum(r.get("lost") or 0 for r in report["runs"])
        print(f"{args.runs} runs at {args.particles} particles: {lost} messages lost in total")
    if args.soak_loops:
        r = run_once(args, 1, args.soak_loops, args.soak_particles, args.out / "soak", sample=True)
        report["soak"] = r
        if not r["ok"]:
            failed = True
            print(f"soak run FAILED (exit {r['exit']}): {r['error'][-300:]}")
        else:
            verdict = memory_verdict(r["memory_mb"], args.margin)
            r["verdict"] = verdict
            plot_memory(r["memory_mb"], args.out / "soak_memory.png")
            print(
                f"soak: {args.soak_loops} loops, {args.soak_particles} particles, wall {r['wall_s']:.1f} s, "
                f"lost {r['lost']}, rejected {r['rejected']}"
            )
            print(f"{'service':>12} {'warm MiB':>9} {'late peak':>9} {'growth':>7}")
            for name, v in sorted(verdict.items()):
                print(f"{name:>12} {v['warm_mb']:9.1f} {v['late_peak_mb']:9.1f} {100 * v['growth']:6.1f}%")
                failed |= not v["bounded"]
            failed |= bool(r["lost"])
    (args.out / "soak.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out / 'soak.json'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
