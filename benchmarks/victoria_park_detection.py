"""How often Victoria Park's tree detector reports a mapped tree in the laser's field, by range.

The first ``--duration`` seconds are imported and reprocessed (FastSLAM 1.0, ml association, the
recorded configuration with ``--particles`` and ``--seed``); then, for every scan and every tree of
the final map inside the laser's field (180°, 1° inside its edges) seen from the estimated laser
pose at that scan, whether a detection of the scan lies within max(1.5 m, 3 % of the range) of
the tree. The detected fraction per range bin is the detector's detection probability as the
filter meets it (estimated poses, occlusion included); it sets the range within which a missed
tree counts as evidence against it (``evidence_range_m``; docs/results/victoria_park.md)::

    python3 benchmarks/victoria_park_detection.py --duration 300
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings
from pathlib import Path

import numpy as np

from swarmslam.common.intervals import split_steps
from swarmslam.common.messages import decode
from swarmslam.common.models import sensor_poses, wrap
from swarmslam.common.recording import read_recording
from swarmslam.common.tools.importers.victoria_park import SENSOR_OFFSET, default_file, import_victoria_park
from swarmslam.common.tools.replay import RECORDING_NAME, load_recording, recorded_config, reprocess

BINS = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 75.0)


def detection_rates(run_dir: Path, yaw_deg: float) -> list[tuple[float, float, int, float]]:
    """(bin start, bin end, tree-scans in view, detected fraction) per range bin of BINS."""
    rec = read_recording(run_dir / RECORDING_NAME, topics=("pose", "scan", "map_final"))
    poses: dict[int, np.ndarray] = {}
    scans = []
    trees = []
    for m in rec.messages:
        msg = decode(m.topic, m.data)
        if m.topic == "pose":
            poses.update((s["step"], s["mean"]) for s in split_steps(m.topic, msg))
        elif m.topic == "scan":
            scans.append(msg)
        else:
            trees.append(msg["mean"])
    lm = np.concatenate(trees)
    edges = np.array(BINS)
    seen = np.zeros(len(BINS) - 1)
    hit = np.zeros(len(BINS) - 1)
    for sc in scans:
        p = sensor_poses(np.asarray(poses[sc["step"]])[None], np.array(SENSOR_OFFSET))[0]
        heading = p[2] + np.radians(yaw_deg)  # the laser's own heading: its bearings are measured from it
        d = lm - p[:2]
        rng = np.hypot(d[:, 0], d[:, 1])
        ahead = np.abs(wrap(np.arctan2(d[:, 1], d[:, 0]) - heading)) < np.pi / 2 - np.radians(1.0)
        z = np.asarray(sc["z"]).reshape(-1, 2)
        zx = p[0] + z[:, 0] * np.cos(heading + z[:, 1])
        zy = p[1] + z[:, 0] * np.sin(heading + z[:, 1])
        for k in np.flatnonzero(ahead & (rng < BINS[-1])):
            b = int(np.searchsorted(edges, rng[k], side="right")) - 1
            seen[b] += 1
            if len(z) and np.min(np.hypot(zx - lm[k, 0], zy - lm[k, 1])) < max(1.5, 0.03 * rng[k]):
                hit[b] += 1
    return [(BINS[i], BINS[i + 1], int(seen[i]), hit[i] / max(seen[i], 1.0)) for i in range(len(BINS) - 1)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--file", type=Path, default=None, help="VictoriaPark.mat (default: the data folder's)")
    p.add_argument("--duration", type=float, default=300.0, help="import the first S seconds (default 300)")
    p.add_argument("--particles", type=int, default=20, help="particles of the reprocess (default 20)")
    p.add_argument("--seed", type=int, default=1, help="seed of the reprocess (default 1)")
    p.add_argument("--scratch", type=Path, default=Path("/tmp/vp-detection"), help="where recordings go")
    args = p.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*recorded with other versions")
    path = args.file or default_file()
    if not path.is_file():
        print(f"{path}: not found (set SWARMSLAM_DATA to the data folder)", file=sys.stderr)
        return 2
    args.scratch.mkdir(parents=True, exist_ok=True)
    source = args.scratch / "input.mcap"
    import_victoria_park(path, source, duration=args.duration)
    rec = load_recording(source)
    cfg = recorded_config(rec)
    cfg = dataclasses.replace(
        cfg, seed=args.seed, filter=dataclasses.replace(cfg.filter, particles=args.particles), keyframe_every=0
    )
    reprocess(rec, args.scratch / "run", cfg)
    print(f"first {args.duration:.0f} s, {args.particles} particles, seed {args.seed}: trees of the final map in view")
    for lo, hi, n, frac in detection_rates(args.scratch / "run", cfg.scenario.sensor_yaw_deg):
        print(f"  {lo:4.0f}-{hi:3.0f} m  tree-scans {n:6d}  detected {100 * frac:5.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
