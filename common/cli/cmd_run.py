"""``swarmslam run``: the whole pipeline, each service its own process, over Zenoh on loopback."""

from __future__ import annotations

import argparse
import dataclasses
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from swarmslam.common.cli.busopts import zenoh_entries
from swarmslam.common.cli.options import add_run_options, config_from_args, rate_type
from swarmslam.common.runtime.pipeline import SUMMARY_NAME, run_pipeline, simulator_source

TABLE = [
    ("rmse_position_m", "RMS position error", "m"),
    ("rmse_heading_deg", "RMS heading error", "deg"),
    ("final_position_error_m", "final position error", "m"),
    ("map_rmse_m", "map RMS error", "m"),
    ("nees_pose_mean", "pose NEES (mean)", ""),
    ("scans", "scans", ""),
    ("steps", "control steps", ""),
    ("wall_s", "wall time", "s"),
    ("realtime_factor", "real-time factor", "x"),
    ("messages_lost", "messages lost", ""),
    ("messages_rejected", "messages rejected", ""),
]


SMOOTHER_TABLE = [
    ("online_rmse_position_m", "smoother RMS, online", "m"),
    ("smoothed_rmse_position_m", "smoother RMS, smoothed", "m"),
    ("map_rmse_m", "smoother map RMS", "m"),
    ("chi2_per_dof", "smoother chi2/dof", ""),
]


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run the whole pipeline (simulator, pose filter, mapper, evaluator, recorder) as separate processes",
        description="Run the whole pipeline, each service its own OS process over Zenoh on loopback; print the "
        "summary, write summary.json and the MCAP recording into --out. Exits non-zero if a service failed "
        "or a message was lost.",
    )
    add_run_options(p)
    p.add_argument(
        "--out",
        metavar="DIR",
        help="folder for run.mcap, summary.json, config.json and service logs (default recordings/<run id>)",
    )
    add_launch_options(p)
    add_zenoh_options(p)
    p.set_defaults(func=run)


def add_zenoh_options(p) -> None:
    """Zenoh settings passed to the launcher's router and every service (``replay`` has them from its
    bus options)."""
    g = p.add_argument_group("Zenoh (the launcher's router and every service)")
    g.add_argument(
        "--lease-ms",
        type=int,
        metavar="MS",
        help="link lease: a service frozen or cut off longer than this is declared gone (Zenoh's default 10000; "
        "docs/operations.md, 'Faults')",
    )
    g.add_argument(
        "--zenoh",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="one Zenoh configuration entry for every service, VALUE as JSON (repeatable), e.g. "
        "transport/link/tcp/so_sndbuf=65536",
    )


def add_launch_options(p) -> None:
    """Options of the commands that launch the services (run, replay)."""
    p.add_argument(
        "--rate",
        type=rate_type,
        default=0.0,
        metavar="max|FACTOR",
        help="'max' (default): as fast as the services allow, without loss; FACTOR: sim time at FACTOR x real time",
    )
    p.add_argument(
        "--smoother",
        action="store_true",
        help="also start the factor-graph smoother (iSAM2 online, batch Levenberg-Marquardt at the end) beside the "
        "filter; the summary gains its figures under 'smoother' (docs/architecture.md, 'The smoother baseline')",
    )
    p.add_argument("--viewer", action="store_true", help="also start the Rerun monitor and spawn the viewer")
    p.add_argument("--save-rrd", metavar="FILE", help="also start the Rerun monitor and save an .rrd file")
    p.add_argument("--timeout", type=float, metavar="S", help="stop the run after S seconds of wall time")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--restart-on-failure",
        action="store_true",
        help="restart a pose filter or mapper that dies or fails, once each, with --resume (it continues from "
        "its last keyframe with the recorder's history; the outputs equal an uninterrupted run's byte for "
        "byte); other failures still stop the run",
    )


def default_run_id(cfg) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return f"{cfg.filter.variant}-m{cfg.filter.particles}-s{cfg.seed}-{stamp}"


def print_table(s: dict[str, Any], rows: list[tuple[str, str, str]]) -> None:
    """One summary figure per line: label, value, unit."""
    for k, label, unit in rows:
        v = s.get(k)
        text = "n/a" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))
        print(f"  {label:24s} {text:>12s} {unit}")


def r_floor_warning(s: dict[str, Any], floor_sigma: tuple[float, float]) -> str | None:
    """A warning when an adapted R ended at its floor (``floor_sigma``: range m, bearing rad), else None.

    At the floor the filter trusts the sensor as much as it is allowed to, and the χ² gate (if on)
    then rejects good measurements: usually the adaptation's statistic has cancelled noise that
    persists from one sighting to the next, as on the MRCLAM data.
    """
    final = s.get("r_final_sigma")
    if s.get("adapt_r") in (None, "static") or not final:
        return None
    floor = (floor_sigma[0], math.degrees(floor_sigma[1]))
    hit = [
        f"{name} sigma {f:.3g} {unit}"
        for name, unit, v, f in zip(("range", "bearing"), ("m", "deg"), final, floor, strict=True)
        if v <= 1.01 * f
    ]
    if not hit:
        return None
    return (
        f"warning: the adapted R ended at its floor ({', '.join(hit)}): the adaptation's statistic has probably "
        "cancelled noise that persists between sightings (README, 'Real data'); compare with --adapt-r static "
        "or --r-statistic innovation"
    )


def print_summary(s: dict[str, Any]) -> None:
    print(
        f"\nswarmslam run {s.get('run_id')}: {s.get('variant')} with {s.get('particles') or 'no'} particles, "
        f"seed {s.get('seed')}, scenario {s.get('scenario')}, world {s.get('world')}"
    )
    print_table(s, TABLE)
    sm = s.get("smoother")
    if sm:
        print_table(sm, SMOOTHER_TABLE)
    if s.get("r_final_sigma"):
        print(f"  {'R final (sigma r, b)':24s} {s['r_final_sigma'][0]:.3f} m, {s['r_final_sigma'][1]:.3f} deg")
    for r in s.get("restarts") or []:
        kf = "the start" if r.get("keyframe_scan") is None else f"the keyframe of scan {r['keyframe_scan']}"
        after = (
            "not resumed" if r.get("resumed_after_s") is None else f"resumed from {kf} in {r['resumed_after_s']:.2f} s"
        )
        print(f"  {'restarted':24s} {r['service']} ({r['reason']}, at scan {r.get('last_scan')}): {after}")
    if s.get("failure"):
        print(f"  FAILED: {s['failure']}")


def preflight(cfg) -> None:
    """Refuse, before any service starts, what the services would refuse: the world and the filter
    settings (a ``--config`` file's included), each with the message the service would give."""
    from swarmslam.common.cli.options import filter_config
    from swarmslam.common.world import load_world

    fields = dataclasses.asdict(cfg.filter)
    filter_config(fields.pop("variant"), **fields)
    sc = cfg.scenario
    for covariance in (sc.q_true, sc.r_true, sc.q_filter, sc.q_rate, sc.r_filter):
        covariance()  # a scenario's noise settings are checked where they are used
    load_world(cfg.world)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    preflight(cfg)
    if not args.run_id:
        cfg = dataclasses.replace(cfg, run_id=default_run_id(cfg))
    out = Path(args.out) if args.out else Path("recordings") / cfg.run_id
    return launch(cfg, out, simulator_source(args.rate), args)


def zenoh_options(args: argparse.Namespace) -> dict[str, Any]:
    """The Zenoh config entries of the launch options (--zenoh, --lease-ms)."""
    entries = zenoh_entries(getattr(args, "zenoh", None) or [])
    if getattr(args, "lease_ms", None):
        entries["transport/link/tx/lease"] = args.lease_ms
    return entries


def launch(cfg, out: Path, source_argv: list[str], args: argparse.Namespace) -> int:
    """Run the pipeline with the launch options of ``args`` (run, replay) and print its summary."""
    res = run_pipeline(
        cfg,
        out,
        source=source_argv,
        viewer=args.viewer,
        save_rrd=args.save_rrd,
        timeout=args.timeout,
        restart_on_failure=getattr(args, "restart_on_failure", False),
        progress=not args.quiet,
        zenoh=zenoh_options(args),
        smoother=getattr(args, "smoother", False),
    )
    s = res.summary
    print_summary(s)
    warning = r_floor_warning(s, cfg.filter.r_floor_sigma)
    if warning:
        print(f"  {warning}")
    print(f"  recording: {res.recording or 'none written'}\n  summary:   {out / SUMMARY_NAME}")
    if res.code != 0:
        print(f"run failed: {res.reason} (service logs in {out})")
        for name, line in res.errors.items():
            print(f"  {name}: {line}")
        return 1
    if res.lost:
        print(f"run lost {s['messages_lost']} messages: {s['messages_lost_by_subscription']}")
        return 1
    return 0
