"""Fault matrix: SIGKILL or SIGSTOP each service of a live run at a random, checked mid-run point.

For every service (sim, pose_filter, mapper, evaluator, recorder, monitor) and fault (``kill``;
``stop-short``: SIGSTOP for 4 s, below Zenoh's 10 s lease; ``stop-long``: SIGSTOP for 15 s, past
it) the benchmark starts ``swarmslam run`` (Bailey's map, 100 particles, 2 loops when the data is
there, else the small world with more loops; ``--rate max``, the monitor saving an .rrd in every
run), waits until the run is under way, waits a random 0.5-8 s more, checks that the simulator is
still running, applies the fault, and records what the run came to: exit code, the services named
failed, messages lost, whether every output message equals the offline engine's (runs that
complete), the simulator's longest stall, how much of the recording survived. Each cell is
compared with its expected outcome (docs/operations.md, "Faults"):

- monitor, any fault: the run completes, nothing lost, every output byte as offline;
- another service killed, or frozen past the lease: the run stops, exits non-zero and names it;
  the recording is readable up to the fault (salvaged when the recorder itself died);
- another service frozen below the lease: the run pauses and completes, nothing lost, every
  output byte as offline.

    python3 benchmarks/fault_matrix.py --reps 3 --out /tmp/faults     # the table in docs/operations.md

Prints one JSON line per trial and a Markdown table; exits 1 when a cell differs from its
expectation. The fast cells are tests (tests/test_faults.py).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import random
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import psutil

from swarmslam.common import codec
from swarmslam.common.config import RunConfig
from swarmslam.common.messages import OUTPUT_TOPICS
from swarmslam.common.recording import read_recording
from swarmslam.common.runtime.processes import find_service
from swarmslam.common.tools.offline import run_offline
from swarmslam.common.world import BAILEY_MAP_FILE, data_root

SERVICES = ["sim", "pose_filter", "mapper", "evaluator", "recorder", "monitor"]
FAULTS = {"kill": None, "stop-short": 4.0, "stop-long": 15.0}  # SIGSTOP length in seconds (lease: 10 s)
COMPLETES, STOPS = "completes", "stops, named"


def expected(service: str, fault: str) -> str:
    """The documented outcome of a cell."""
    if service == "monitor" or fault == "stop-short":
        return COMPLETES
    return STOPS


def run_command(args: argparse.Namespace, out: Path) -> list[str]:
    cmd = [sys.executable, "-m", "swarmslam.common.cli.main", "run", "--world", args.world, "--loops", str(args.loops)]
    cmd += ["--particles", str(args.particles), "--seed", str(args.seed), "--out", str(out), "--quiet"]
    return [*cmd, "--run", out.name, "--save-rrd", str(out / "view.rrd")]


def reference(args: argparse.Namespace, config_file: Path) -> dict[str, list[bytes]]:
    """The offline engine's output messages for the run's exact configuration."""
    cfg = RunConfig.from_dict(json.loads(config_file.read_text()))
    out: dict[str, list[bytes]] = {}
    run_offline(cfg, sink=lambda s, t, m: out.setdefault(t, []).append(codec.pack(m)))
    return out


def trial(
    args: argparse.Namespace, service: str, fault: str, out: Path, rng: random.Random, ref: dict, latest: float
) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    p = subprocess.Popen(run_command(args, out), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    row: dict[str, Any] = {"service": service, "fault": fault, "expected": expected(service, fault)}
    try:
        target = find_service(p.pid, service, timeout=120)
        sim = find_service(p.pid, "sim", timeout=120)
        mcap = out / "run.mcap"
        deadline = time.monotonic() + 120
        while not (mcap.exists() and mcap.stat().st_size > 100_000):
            if time.monotonic() > deadline:
                raise TimeoutError("no data recorded within 120 s")
            time.sleep(0.05)
        delay = rng.uniform(0.5, latest)
        time.sleep(delay)  # the random point of the run
        row["fault_after_s"] = round(delay, 2)
        row["mid_run"] = sim.is_running() and sim.status() != psutil.STATUS_ZOMBIE
        t_fault = time.monotonic()
        if not row["mid_run"]:  # too late: the run is over; main() tries again earlier
            pass
        elif FAULTS[fault] is None:
            target.send_signal(signal.SIGKILL)
        else:
            target.send_signal(signal.SIGSTOP)
            time.sleep(FAULTS[fault])
            with contextlib.suppress(psutil.NoSuchProcess):  # the launcher may have stopped it (past the lease)
                target.send_signal(signal.SIGCONT)
        text, _ = p.communicate(timeout=600)
        row["ended_after_fault_s"] = round(time.monotonic() - t_fault, 2)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    s = json.loads((out / "summary.json").read_text())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = read_recording(out / "run.mcap", warn=False)
    row.update(
        exit_code=p.returncode,
        failed=s.get("failed_services"),
        failure=s.get("failure"),
        lost=s.get("messages_lost"),
        stall_s=(s.get("source_stalls") or {}).get("longest_s"),
        recording_complete=rec.complete,
        recorded_intervals=rec.topics().get("control", 0),
        monitor=(s.get("best_effort") or {}).get("monitor"),
    )
    if not ref:  # the offline reference, once, from the first run's exact configuration
        ref.update(reference(args, out / "config.json"))
    if p.returncode == 0:
        row["identical"] = all([m.data for m in rec.by_topic(t)] == ref.get(t, []) for t in OUTPUT_TOPICS)
        row["outcome"] = COMPLETES if row["lost"] == 0 and row["identical"] else "completes, differs"
    else:
        row["outcome"] = STOPS if row["failed"] == [service] else f"stops, named {row['failed']}"
    row["as_expected"] = bool(row["mid_run"]) and row["outcome"] == row["expected"]
    if not args.keep:
        for f in (out / "run.mcap", out / "view.rrd"):
            f.unlink(missing_ok=True)
    return row


def cell_text(rows: list[dict]) -> str:
    ok = sum(r["as_expected"] for r in rows)
    out = f"{rows[0]['outcome'] if ok == len(rows) else 'DIFFERS'} ({ok}/{len(rows)})"
    if rows[0]["expected"] == COMPLETES:
        stalls = [r["stall_s"] for r in rows if r.get("stall_s") is not None]
        if stalls:
            out += f"; longest stall {min(stalls):.1f}-{max(stalls):.1f} s"
    else:
        ends = [r["ended_after_fault_s"] for r in rows]
        out += f"; ended {min(ends):.1f}-{max(ends):.1f} s after the fault"
    return out


def table(rows: list[dict]) -> str:
    lines = ["| service | " + " | ".join(FAULTS) + " |", "|---|" + "---|" * len(FAULTS)]
    for service in dict.fromkeys(r["service"] for r in rows):
        cells = []
        for fault in FAULTS:
            sel = [r for r in rows if r["service"] == service and r["fault"] == fault]
            cells.append(cell_text(sel) if sel else "")
        lines.append(f"| {service} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bailey = data_root(required=False) / BAILEY_MAP_FILE
    ap.add_argument("--reps", type=int, default=3, help="trials per cell (default 3)")
    ap.add_argument("--services", default=",".join(SERVICES), help="comma-separated services")
    ap.add_argument("--faults", default=",".join(FAULTS), help=f"comma-separated faults of {', '.join(FAULTS)}")
    ap.add_argument("--world", default=str(bailey) if bailey.exists() else "small", help="world (default Bailey's)")
    ap.add_argument("--loops", type=int, default=None, help="loops (default 2 on Bailey's map, 8 on the small world)")
    ap.add_argument("--particles", type=int, default=100, help="particles (default 100)")
    ap.add_argument("--seed", type=int, default=1, help="the run's seed (default 1)")
    ap.add_argument("--fault-seed", type=int, default=1, help="seed of the fault times (default 1)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/swarmslam-faults"), help="folder for runs and faults.json")
    ap.add_argument("--keep", action="store_true", help="keep each trial's recording and .rrd")
    args = ap.parse_args()
    if args.loops is None:
        args.loops = 2 if args.world != "small" else 8
    rng = random.Random(args.fault_seed)
    args.out.mkdir(parents=True, exist_ok=True)
    ref: dict[str, list[bytes]] = {}
    rows: list[dict] = []
    for rep in range(args.reps):
        for service in args.services.split(","):
            for fault in args.faults.split(","):
                out = args.out / f"{service}-{fault}-{rep}"
                latest = 8.0
                for _ in range(4):  # a fault that would land after the run is tried again, earlier
                    row = trial(args, service, fault, out, rng, ref, latest)
                    if row["mid_run"]:
                        break
                    latest /= 2
                row["rep"] = rep
                rows.append(row)
                print(json.dumps(row), flush=True)
                (args.out / "faults.json").write_text(json.dumps(rows, indent=1))
    print(table(rows))
    return 0 if all(r["as_expected"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
