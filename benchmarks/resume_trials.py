"""Resume trials: SIGKILL the pose filter or the mapper of a live run at a random point; check the resume.

Each trial starts ``swarmslam run --restart-on-failure`` (the small world by default), kills the
chosen service once the recording has grown to a random fraction (10-85 %) of the whole run's
size (progress measured by the data, not by a clock on a loaded machine), and waits for the run
to finish. It reports the kill point (the last scan the killed service had completed, as
recorded), the keyframe it resumed from, the restart time (SIGKILL to the resumed service's
``resumed`` status: detection, process start, history fetch and replay; the replay alone in
``replay s``), and whether every output and keyframe of
the recording equals an uninterrupted run's byte for byte (the offline engine's, which equals a
live run's: tests/test_pipeline.py).

    python3 benchmarks/resume_trials.py --trials 3 --out /tmp/resume-trials
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from swarmslam.common.config import RunConfig
from swarmslam.common.runtime.processes import find_service
from swarmslam.common.tools.replay import diff_recordings, record_offline_run


def trial(args: argparse.Namespace, service: str, out: Path, fraction: float, full_size: int | None) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "swarmslam.common.cli.main",
        "run",
        "--world",
        args.world,
        "--loops",
        str(args.loops),
        "--particles",
        str(args.particles),
        "--seed",
        str(args.seed),
        "--variant",
        args.variant,
        "--keyframe-every",
        str(args.keyframe_every),
        "--rate",
        args.rate,
        "--out",
        str(out),
        "--run",
        out.name,
        "--quiet",
        "--restart-on-failure",
    ]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    target = find_service(p.pid, service)
    mcap = out / "run.mcap"
    goal = fraction * (full_size or args.expected_bytes)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (mcap.exists() and mcap.stat().st_size >= goal):
        time.sleep(0.02)
    os.kill(target.pid, signal.SIGKILL)
    killed_unix = time.time()
    text, _ = p.communicate(timeout=300)
    s = json.loads((out / "summary.json").read_text())
    r = (s.get("restarts") or [{}])[0]
    resumed = r.get("resumed_unix")
    return {
        "service": service,
        "fraction": round(fraction, 2),
        "kill_scan": r.get("last_scan"),
        "keyframe_scan": r.get("keyframe_scan"),
        "restart_s": None if resumed is None else round(resumed - killed_unix, 3),
        "replay_s": r.get("replay_s"),
        "replayed": r.get("history_messages"),
        "suppressed": r.get("suppressed"),
        "exit_code": p.returncode,
        "lost": s.get("messages_lost"),
        "rejected": s.get("messages_rejected"),
        "repaired": s.get("messages_repaired"),
        "scans": s.get("scans"),
        "failure": s.get("failure") or "",
        "tail": "" if p.returncode == 0 else text[-2000:],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=3, help="trials per service (default 3)")
    ap.add_argument("--services", default="pose_filter,mapper", help="comma-separated services to kill")
    ap.add_argument("--world", default="small", help="world (default small)")
    ap.add_argument("--loops", type=int, default=1, help="laps (default 1)")
    ap.add_argument("--particles", type=int, default=20, help="particles (default 20)")
    ap.add_argument("--variant", default="fastslam1", help="filter variant (default fastslam1)")
    ap.add_argument("--seed", type=int, default=1, help="run seed (default 1)")
    ap.add_argument("--keyframe-every", type=int, default=20, help="keyframe interval in scans (default 20)")
    ap.add_argument("--rate", default="max", help="'max' (default) or a real-time factor")
    ap.add_argument("--rng-seed", type=int, default=1, help="seed of the kill points (default 1)")
    ap.add_argument("--expected-bytes", type=int, default=1_000_000, help="recording size guess for trial 1")
    ap.add_argument("--out", type=Path, default=Path("/tmp/swarmslam-resume"), help="folder for runs and trials.json")
    args = ap.parse_args()
    rng = random.Random(args.rng_seed)
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    reference: Path | None = None
    full_size: int | None = None
    n = 0
    for service in args.services.split(","):
        for _ in range(args.trials):
            n += 1
            out = args.out / f"trial{n}-{service}"
            row = trial(args, service, out, rng.uniform(0.10, 0.85), full_size)
            if reference is None:  # the uninterrupted run of the same configuration
                cfg = RunConfig.from_dict(json.loads((out / "config.json").read_text()))
                reference = record_offline_run(cfg, args.out / "reference")
            d = diff_recordings(reference, out / "run.mcap")
            row["identical"] = d.identical
            row["first_difference"] = "" if d.first is None else d.first.describe()
            full_size = full_size or (out / "run.mcap").stat().st_size
            row["trial"] = n
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "tail"}), flush=True)
    (args.out / "trials.json").write_text(json.dumps(rows, indent=1))
    print(
        f"\n{'trial':>5} {'service':12} {'kill at':>10} {'keyframe':>9} {'restart s':>10} {'replay s':>9} {'exit':>5} "
        f"{'lost':>5} {'rej':>4} {'rep':>4} {'byte-identical':>15}"
    )
    for r in rows:
        kill = f"scan {r['kill_scan']}"
        print(
            f"{r['trial']:5d} {r['service']:12} {kill:>10} {r['keyframe_scan']!s:>9} {r['restart_s']!s:>10} {r['replay_s']!s:>9} "
            f"{r['exit_code']:5d} {r['lost']!s:>5} {r['rejected']!s:>4} {r['repaired']!s:>4} "
            f"{'yes' if r['identical'] else 'NO':>15}"
        )
    ok = all(r["identical"] and r["exit_code"] == 0 for r in rows)
    times = [r["restart_s"] for r in rows if r["restart_s"] is not None]
    print(
        f"{sum(r['identical'] for r in rows)} of {len(rows)} trials byte-identical, all exit 0: "
        f"{all(r['exit_code'] == 0 for r in rows)}; restart time {min(times, default=0):.2f}-{max(times, default=0):.2f} s"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
