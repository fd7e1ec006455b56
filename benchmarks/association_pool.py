"""Pool ``association_compare.py`` results (one JSON per MRCLAM robot) into the association table's
"all runs" row, with bootstrap intervals that show how far twelve runs settle it.

The own-cluster and wrong shares are pooled over the accepted observations of every ml run; the
RMS errors are the medians over the runs, and the ratio is ml's median over known's. The intervals
resample the runs (paired: a run keeps its known and ml errors together) with a fixed seed::

    python3 benchmarks/association_pool.py r2.json r3.json r4.json r5.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from swarmslam.common.studies.paired import pool_associations


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", type=Path, nargs="+", help="JSON files written by association_compare.py --out")
    p.add_argument("--resamples", type=int, default=5000, help="bootstrap resamples of the runs (default 5000)")
    p.add_argument("--seed", type=int, default=0, help="the bootstrap's random seed (default 0)")
    args = p.parse_args(argv)
    runs = {"known": [], "ml": []}
    for path in args.results:
        data = json.loads(path.read_text())
        if not data.get("ml") or len(data["ml"]) != len(data.get("known", [])):
            raise SystemExit(f"{path}: expected paired 'known' and 'ml' runs (association_compare.py --out)")
        for k in runs:
            runs[k] += data[k]
    pooled = pool_associations(runs["known"], runs["ml"], args.resamples, np.random.default_rng(args.seed))
    lo, hi = pooled["ratio_interval"]
    olo, ohi = pooled["own_cluster_interval"]
    print(
        f"{pooled['runs']} paired runs, {pooled['accepted']} accepted observations\n"
        f"  own id {100 * pooled['own']:.1f} %, same cluster {100 * pooled['cluster']:.1f} %, "
        f"own cluster {100 * pooled['own_cluster']:.1f} % (90 %: {100 * olo:.1f}-{100 * ohi:.1f}), "
        f"wrong {100 * pooled['wrong']:.2f} %\n"
        f"  median RMS known {pooled['known_median']:.3f} m, ml {pooled['ml_median']:.3f} m, "
        f"ratio {pooled['ratio']:.2f} (90 %: {lo:.2f}-{hi:.2f}); ml better in {pooled['ml_better']}/{pooled['runs']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
