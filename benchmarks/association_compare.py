"""Unknown against known data association, paired by seed: accuracy, map and association errors.

Bailey's map (default) or any world; or an imported recording (``--recording FILE.mcap``, e.g. a
MRCLAM robot), reprocessed with each association. Every seed runs both ways; the table gives
the paired comparison of the RMS position error, and for ml the association statistics.

    python3 benchmarks/association_compare.py --seeds 30 --particles 100 --out /tmp/assoc.json
    python3 benchmarks/association_compare.py --recording robot2.mcap --seeds 3 --out /tmp/r2.json
    python3 benchmarks/association_compare.py --recording robot2.mcap --seeds 3 --set sigma_r=0.3 --out /tmp/r2.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.studies.paired import Column, median_of, paired_table
from swarmslam.common.tools.offline import run_offline
from swarmslam.common.tools.replay import load_recording, recorded_config, reprocess
from swarmslam.common.world import bailey_map

STATS = (
    "association_own_fraction",
    "association_cluster_fraction",
    "association_wrong_fraction",
    "association_rejected",
    "landmarks_mapped",
    "landmarks_matched",
    "final_map_duplicates",
    "duplicate_fraction",
)


def parse_sets(items: list[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``FIELD=VALUE`` items (VALUE as JSON) -> (scenario overrides, filter overrides); a filter
    field is prefixed ``filter.``."""
    scenario: dict[str, Any] = {}
    filt: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE")
        v = json.loads(value)
        if key.startswith("filter."):
            filt[key[len("filter.") :]] = v
        else:
            scenario[key] = v
    return scenario, filt


def one(args: argparse.Namespace, seed: int, association: str) -> dict[str, Any]:
    """One run's summary with its wall time."""
    t0 = time.perf_counter()
    scen, filt = parse_sets(args.set)
    if args.recording:
        rec = load_recording(args.recording)
        base = recorded_config(rec)
        fc = dataclasses.replace(base.filter, particles=args.particles, association=association, **filt)
        cfg = dataclasses.replace(
            base, seed=seed, scenario=dataclasses.replace(base.scenario, **scen), filter=fc, keyframe_every=0
        )
        s = reprocess(rec, Path(args.scratch) / f"{association}-{seed}", cfg, record=False)
    else:
        sc = dataclasses.replace(load_scenario(args.scenario), **scen)
        if args.loops:
            sc = dataclasses.replace(sc, loops=args.loops)
        fc = make_filter_config(args.variant, particles=args.particles, association=association, **filt)
        s = run_offline(
            RunConfig(run_id="assoc", seed=seed, world=args.world, scenario=sc, filter=fc, keyframe_every=0)
        )
    return {**s, "wall_s": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", help="world (default Bailey's map in the data folder, $SWARMSLAM_DATA)")
    ap.add_argument(
        "--recording", help="reprocess this recording instead of simulating (e.g. an imported MRCLAM robot)"
    )
    ap.add_argument("--scenario", default="bailey", help="scenario preset for simulated runs (default bailey)")
    ap.add_argument("--loops", type=int, help="laps for simulated runs (default the scenario's)")
    ap.add_argument("--variant", default="fastslam1", help="filter variant (default fastslam1)")
    ap.add_argument("--particles", type=int, default=100, help="particles (default 100)")
    ap.add_argument("--seeds", type=int, default=30, help="seeds first-seed .. first-seed + N - 1 (default 30)")
    ap.add_argument("--first-seed", type=int, default=1, help="first seed (default 1)")
    ap.add_argument("--scratch", default="/tmp/association_compare", help="folder for reprocess outputs")
    ap.add_argument("--out", type=Path, required=True, help="JSON file for every run's summary")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change a scenario field, or a filter field prefixed filter. (VALUE as JSON; repeatable), both associations",
    )
    args = ap.parse_args(argv)
    if not args.recording:
        args.world = args.world or str(bailey_map())
    runs: dict[str, list[dict[str, Any]]] = {"known": [], "ml": []}
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    for seed in tqdm(seeds, desc="seeds", unit="seed"):
        for association in runs:
            runs[association].append({"seed": seed, **one(args, seed, association)})
        args.out.write_text(json.dumps(runs, indent=1, default=str))
    print(paired_table(runs, columns=[Column("wall s", 8, ".1f", median_of("wall_s"))], label="association"))
    known = [r["rmse_position_m"] for r in runs["known"]]
    ml = [r["rmse_position_m"] for r in runs["ml"]]
    ratio = statistics.median(ml) / statistics.median(known)
    print(f"median RMS: known {statistics.median(known):.3f} m, ml {statistics.median(ml):.3f} m, ratio {ratio:.3f}")
    for k in STATS:
        vals = [r[k] for r in runs["ml"] if r.get(k) is not None]
        if vals:
            print(f"ml {k}: median {statistics.median(vals):.4g}, min {min(vals):.4g}, max {max(vals):.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
