"""Kill trials: SIGKILL one service of a live run at a random moment; measure detection and loss.

For each trial: start ``swarmslam run`` (default world, paced at --rate), SIGKILL the chosen
service 1-6 s after data starts flowing, and measure how long the launcher takes to exit, that it names the service,
and how much of the recording survives (for the recorder: the controls the simulator had sent
but the salvaged file lacks, in seconds of sim time).

    python3 benchmarks/kill_trials.py --trials 3 --out /tmp/kills
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import time
import warnings
from datetime import datetime
from pathlib import Path

from swarmslam.common.recording import read_recording
from swarmslam.common.runtime.processes import find_service

SERVICES = ["sim", "pose_filter", "mapper", "evaluator", "recorder"]


def trial(service: str, out: Path, rate: float, rng: random.Random) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "swarmslam.common.cli.main",
        "run",
        "--rate",
        str(rate),
        "--particles",
        "20",
        "--out",
        str(out),
        "--quiet",
        "--run",
        out.name,
    ]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        target = find_service(p.pid, service, timeout=60)
    except TimeoutError:
        p.kill()
        raise
    deadline = time.monotonic() + 60
    mcap = out / "run.mcap"
    while not (mcap.exists() and mcap.stat().st_size > 50_000):  # under way once the recorder has flushed data
        if time.monotonic() > deadline:
            p.kill()
            raise TimeoutError(f"{out}: no data recorded within 60 s")
        time.sleep(0.05)
    delay = rng.uniform(1.0, 6.0)
    time.sleep(delay)
    target.send_signal(signal.SIGKILL)
    t_kill, wall_kill = time.monotonic(), time.time()
    text, _ = p.communicate(timeout=60)
    stopped = time.monotonic() - t_kill
    detected = None
    for line in text.splitlines():  # "YYYY-mm-dd HH:MM:SS,mmm swarmslam.launcher ERROR run failed: ..." (local time)
        if "run failed:" in line and "swarmslam.launcher" in line:
            stamp = datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
            detected = round(stamp.timestamp() - wall_kill, 3)
            break
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        rec = read_recording(out / "run.mcap", warn=False)
    summary = json.loads((out / "summary.json").read_text())
    recorded = rec.topics().get("control", 0)
    row = {
        "service": service,
        "killed_after_s": round(delay, 2),
        "detected_after_s": detected,
        "stopped_after_s": round(stopped, 3),
        "exit_code": p.returncode,
        "named": f"{service} died" in text or f"{service} exited" in text or f"{service} failed" in text,
        "recording_complete": rec.complete,
        "recorded_intervals": recorded,
        "failure": summary.get("failure"),
    }
    if service == "recorder":
        st = json.loads((out / "summary.json").read_text())
        row["note"] = "recorder killed: file salvaged linearly"
        row["summary_failed"] = st.get("failed_services")
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=3, help="trials per service (default 3)")
    ap.add_argument("--rate", type=float, default=4.0, help="real-time factor of the runs (default 4)")
    ap.add_argument("--services", default=",".join(SERVICES), help="comma-separated services to kill")
    ap.add_argument("--out", type=Path, default=Path("/tmp/swarmslam-kills"), help="folder for the runs and kills.json")
    ap.add_argument("--seed", type=int, default=1, help="seed of the kill times")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    rows = []
    for service in args.services.split(","):
        for i in range(args.trials):
            row = trial(service, args.out / f"{service}-{i}", args.rate, rng)
            rows.append(row)
            print(json.dumps(row), flush=True)
    (args.out / "kills.json").write_text(json.dumps(rows, indent=1))
    worst = max(r["stopped_after_s"] for r in rows)
    worst_detect = max(r["detected_after_s"] or float("inf") for r in rows)
    ok = all(r["exit_code"] != 0 and r["named"] for r in rows)
    print(
        f"{len(rows)} trials; all named and non-zero: {ok}; slowest detection {worst_detect:.3f} s, "
        f"slowest complete stop {worst:.3f} s"
    )
    return 0 if ok and worst_detect < 2.0 else 1


if __name__ == "__main__":
    sys.exit(main())
