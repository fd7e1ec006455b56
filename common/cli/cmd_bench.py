"""``swarmslam bench``: the performance benchmarks, printed as a table and written as JSON.

The measurements live in ``services.bench``; this module turns the options into a
:class:`~swarmslam.common.studies.bench.BenchOptions`, prints the table and writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from swarmslam.common.cli.cmd_experiment import int_list, name_list
from swarmslam.common.cli.options import warnings_to_stderr
from swarmslam.common.studies import bench as B


def register(sub: Any) -> None:
    targets = "; ".join(f"{label} < {limit:g} {unit}" for _, label, _, _, limit, unit in B.TARGETS)
    p = sub.add_parser(
        "bench",
        help="measure the offline engine, the pipeline over Zenoh, map-size scaling and memory; table and JSON",
        description="Benchmark on Bailey's map with his defaults (scenario bailey, 2 loops, 434.55 s of driving, "
        "seed 1): (1) the offline engine, reprocess-style: the simulator's messages are generated first, then "
        "the filter is timed on them, for every --variants x --particles, each case in a fresh worker process "
        "with single-threaded BLAS, one case at a time; (2) the pipeline as 'swarmslam run --rate max' starts it "
        "(five processes over Zenoh on loopback, recorder on): wall time, real-time factor, scan-to-map latency "
        "p50/p99, messages per second, loss, peak RSS of each service; (3) map-size scaling: generated straight "
        "roads whose landmark density keeps the number in view constant while the map grows to --landmarks "
        "(per-scan filter time should stay nearly flat). Prints a table with the targets of the issue (met or "
        f"missed, and the ratio measured/limit) and writes --json. Targets: {targets}. Numbers are only "
        "comparable within one invocation on one machine; the machine, its load and the revision are recorded.",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="a subset in under a minute: offline fastslam1 at 100 and nf-pso at 20 particles, one pipeline run, "
        f"map scaling at {', '.join(map(str, B.QUICK_LANDMARKS))} landmarks, one repeat "
        "(--variants/--particles/--landmarks/--repeat still override it)",
    )
    p.add_argument(
        "--variants",
        type=name_list,
        metavar="LIST",
        help=f"comma-separated variants for the offline engine, out of {', '.join(B.OFFLINE_VARIANTS)}; "
        "default all; the smoother's isam2 and batch run once each, whatever --particles",
    )
    p.add_argument(
        "--particles",
        type=int_list,
        metavar="LIST",
        help=f"comma-separated particle counts for the offline engine; default {','.join(map(str, B.DEFAULT_PARTICLES))}",
    )
    p.add_argument(
        "--repeat",
        type=int,
        metavar="N",
        help="timed runs per offline case on the same messages; the table shows the best, the JSON also the median "
        "and each run; repeats stop early once they would pass --max-seconds in total (default 3, --quick 1)",
    )
    p.add_argument(
        "--max-seconds",
        type=float,
        default=B.DEFAULT_MAX_SECONDS,
        metavar="S",
        help="per case: skip a case whose estimate (the previous smaller case scaled linearly) exceeds S, and "
        "abort one whose simulation or one timed run takes longer than S (default %(default)g)",
    )
    p.add_argument(
        "--world",
        metavar="FILE",
        help="world for the offline and pipeline cases (Bailey's .mat, a JSON world or a shipped one); default "
        "Bailey's map, bailey/example_webmap.mat in the data folder ($SWARMSLAM_DATA, else shared/data beside "
        "the checkout); an error where it is absent",
    )
    p.add_argument("--loops", type=int, metavar="L", help="laps instead of the scenario's 2 (offline and pipeline)")
    p.add_argument(
        "--landmarks",
        type=int_list,
        metavar="LIST",
        help=f"map scaling: landmark counts of the generated roads; default {','.join(map(str, B.DEFAULT_LANDMARKS))}",
    )
    p.add_argument(
        "--map-particles",
        type=int,
        default=B.MAP_PARTICLES,
        metavar="M",
        help="map scaling: particles (default %(default)s)",
    )
    p.add_argument(
        "--in-view",
        type=float,
        default=B.ROAD_IN_VIEW,
        metavar="K",
        help="map scaling: landmark density of the generated roads as the mean count in the sensor's half disc "
        "(default %(default)g; the road is 2.36 m per landmark at 10)",
    )
    p.add_argument(
        "--pipeline-particles",
        type=int,
        default=B.PIPELINE_PARTICLES,
        metavar="M",
        help="particles of the pipeline run (default %(default)s)",
    )
    p.add_argument(
        "--pipeline-out",
        metavar="DIR",
        help="keep the pipeline run's folder (recording, summary, service logs) here; default a temporary folder",
    )
    p.add_argument(
        "--latency-rate",
        type=float,
        metavar="FACTOR",
        help="also run the pipeline paced at FACTOR x real time (434.55 s / FACTOR of driving): if it keeps up, "
        "nothing queues and its scan-to-map latency is one scan's alone (default: not run)",
    )
    p.add_argument(
        "--association",
        choices=["known", "ml"],
        default="known",
        help="data association of the offline and map-scaling cases (default known; ml: per-particle maximum "
        "likelihood, whose per-scan cost must stay flat in the map's size too)",
    )
    p.add_argument("--skip-offline", action="store_true", help="do not benchmark the offline engine")
    p.add_argument("--skip-pipeline", action="store_true", help="do not run the pipeline over Zenoh")
    p.add_argument("--skip-map-scaling", action="store_true", help="do not run the map-size scaling cases")
    p.add_argument("--json", metavar="PATH", help="write the full report as JSON here (default: bench.json)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument(
        "--compare",
        metavar="REV",
        help="also bench git revision REV (a commit, tag or branch of this checkout, from the layout with "
        "common/cli/main.py on) with the same options, each in a child process, and print both tables and "
        "the ratios new/old; --json then holds both reports",
    )
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace) -> B.BenchOptions:
    """The benchmark's options: --quick's subset or the full set, with the explicit options on top."""
    if args.variants or args.particles or not args.quick:
        plan = B.offline_plan(args.variants or list(B.OFFLINE_VARIANTS), args.particles or list(B.DEFAULT_PARTICLES))
    else:
        plan = list(B.QUICK_OFFLINE)
    if args.skip_offline:
        plan = []
    for name, v in (("--map-particles", args.map_particles), ("--pipeline-particles", args.pipeline_particles)):
        if v < 1:
            raise ValueError(f"{name} must be positive")
    if args.latency_rate is not None and args.latency_rate <= 0:
        raise ValueError("--latency-rate must be positive")
    if args.in_view <= 0:
        raise ValueError("--in-view must be positive")
    if args.loops is not None and args.loops < 1:
        raise ValueError("--loops must be at least 1")
    return B.BenchOptions(
        world=args.world,
        plan=plan,
        repeat=args.repeat if args.repeat is not None else (1 if args.quick else 3),
        max_seconds=args.max_seconds,
        loops=args.loops,
        pipeline=not args.skip_pipeline,
        pipeline_particles=args.pipeline_particles,
        pipeline_out=args.pipeline_out,
        latency_rate=args.latency_rate,
        map_scaling=not args.skip_map_scaling,
        landmarks=tuple(args.landmarks or (B.QUICK_LANDMARKS if args.quick else B.DEFAULT_LANDMARKS)),
        map_particles=args.map_particles,
        in_view=args.in_view,
        quick=args.quick,
        association=args.association,
        progress=not args.quiet,
    )


def run_compare(args: argparse.Namespace) -> int:
    """``--compare REV``: the older revision's bench, then this one's, then the ratios."""
    from swarmslam.common.studies import bench_compare as C
    from swarmslam.common.world import data_root

    options_from_args(args)  # bad options fail here, before anything is exported
    commit = C.resolve(args.compare)
    pkgs = C.export_revision(commit)
    argv = C.bench_argv(sys.argv[sys.argv.index("bench") + 1 :] if "bench" in sys.argv else [])
    os.environ.setdefault("SWARMSLAM_DATA", str(data_root(required=False)))
    old_label, new_label = commit[:10], "this revision"
    old = C.run_bench(pkgs, argv, f"{args.compare} ({old_label})")
    new = C.run_bench(None, argv, new_label)
    path = Path(args.json or "bench-compare.json")
    path.write_text(json.dumps({"old": old, "new": new, "old_revision": commit}, indent=1, sort_keys=True))
    print(f"\n=== {args.compare} ({old_label}) against {new_label}, one invocation ===")
    print(C.compare_table(old, new, old_label, "new"))
    print(f"\nJSON: {path}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.compare:
        return run_compare(args)
    opts = options_from_args(args)
    with warnings_to_stderr("bench"):
        report = B.run_bench(opts)
    path = Path(args.json or "bench.json")
    path.write_text(json.dumps(report, indent=1, sort_keys=True))
    print(B.format_report(report))
    print(f"\nJSON: {path}")
    failed = [c["case"] for c in report["cases"] if c["status"] == "failed"]
    if failed:
        print(f"failed: {', '.join(failed)}")
        return 1
    return 0
