"""How often a MRCLAM robot's camera reports a landmark in its field, and how far off its ranges
are, by range, from Vicon truth.

For every scan of an imported recording (``swarmslam import utias``) with a valid truth pose at its
step, every true landmark within the scenario's range and 0.05 rad inside its field of view counts
as in view, and as detected when the scan holds its barcode id. The rate bounds the existence
evidence a miss may weigh. Each detection's range and bearing are compared with those of its true
landmark seen from the Vicon pose: the median and robust s.d. (1.4826 MAD) per range bin are the
measurement noise the filter's R stands for (docs/results/association.md)::

    python3 benchmarks/utias_detection.py robot2.mcap [robot3.mcap ...]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from swarmslam.common.intervals import split_steps
from swarmslam.common.messages import decode
from swarmslam.common.models import wrap
from swarmslam.common.recording import read_recording
from swarmslam.common.studies.experiment import robust_sd
from swarmslam.common.tools.replay import recorded_config


def _read(path: Path) -> tuple:
    """The recording's scenario, true landmarks and ids, truth poses by step, and scans."""
    rec = read_recording(path, topics=("world", "truth", "scan"))
    sc = recorded_config(rec).scenario
    truth: dict[int, np.ndarray] = {}
    scans = []
    world = None
    for m in rec.messages:
        msg = decode(m.topic, m.data)
        if m.topic == "world":
            world = msg
        elif m.topic == "truth":
            truth.update((s["step"], s["pose"]) for s in split_steps(m.topic, msg) if s.get("valid", True))
        else:
            scans.append(msg)
    if world is None:
        raise ValueError(f"{path}: no world message")
    return sc, np.asarray(world["landmarks"]), np.asarray(world["ids"]), truth, scans


def detection_rates(path: Path, bin_m: float = 1.0) -> list[tuple[float, float, int, float]]:
    """(bin start, bin end, landmark-scans in view, detected fraction) per range bin."""
    sc, lm, ids, truth, scans = _read(path)
    nbins = math.ceil(sc.max_range / bin_m)
    seen, hit = np.zeros(nbins), np.zeros(nbins)
    half = math.radians(sc.fov_deg) / 2.0 - 0.05
    for scan in scans:
        pose = truth.get(scan["step"])
        if pose is None:
            continue
        d = lm - pose[:2]
        rng = np.hypot(d[:, 0], d[:, 1])
        inside = (rng < sc.max_range) & (np.abs(wrap(np.arctan2(d[:, 1], d[:, 0]) - pose[2])) < half)
        got = set(np.asarray(scan["ids"]).tolist())
        for k in np.flatnonzero(inside):
            b = min(int(rng[k] / bin_m), nbins - 1)
            seen[b] += 1
            hit[b] += int(ids[k]) in got
    return [(i * bin_m, (i + 1) * bin_m, int(seen[i]), hit[i] / max(seen[i], 1.0)) for i in range(nbins)]


def range_errors(paths: list[Path]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True range (m), range error (m) and bearing error (rad) of every detection with a truth
    pose, pooled over the recordings."""
    out: list[tuple[float, float, float]] = []
    for path in paths:
        _, lm, ids, truth, scans = _read(path)
        where = {int(i): k for k, i in enumerate(ids)}
        for scan in scans:
            pose = truth.get(scan["step"])
            if pose is None:
                continue
            for i, z in zip(np.asarray(scan["ids"]).tolist(), np.asarray(scan["z"]), strict=True):
                if i not in where:
                    continue
                d = lm[where[i]] - pose[:2]
                rng = math.hypot(d[0], d[1])
                out.append((rng, z[0] - rng, float(wrap(z[1] - math.atan2(d[1], d[0]) + pose[2]))))
    a = np.asarray(out, dtype=np.float64).reshape(-1, 3)
    return a[:, 0], a[:, 1], a[:, 2]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("recordings", type=Path, nargs="+", help="imported MRCLAM robots (swarmslam import utias)")
    p.add_argument("--bin", type=float, default=1.0, help="range bin width in metres (default 1)")
    args = p.parse_args(argv)
    for path in args.recordings:
        print(f"{path}: detections")
        for lo, hi, n, frac in detection_rates(path, args.bin):
            print(f"  {lo:4.1f}-{hi:4.1f} m  landmark-scans {n:6d}  detected {100 * frac:5.1f} %")
    rng, er, eb = range_errors(args.recordings)
    print(f"measurement errors, pooled over {len(args.recordings)} recording(s), {len(rng)} detections")
    for lo in np.arange(0.0, float(rng.max(initial=0.0)) + args.bin, args.bin):
        k = (rng >= lo) & (rng < lo + args.bin)
        if k.sum() >= 20:
            print(
                f"  {lo:4.1f}-{lo + args.bin:4.1f} m  n {k.sum():5d}  range median {np.median(er[k]):+.3f} m, "
                f"robust s.d. {robust_sd(er[k]):.3f} m; bearing robust s.d. {math.degrees(robust_sd(eb[k])):.2f}°"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
