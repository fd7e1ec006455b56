"""``swarmslam sim | pose-filter | mapper | evaluator | record``: start one service each.

Every service takes the same run options (or ``--config FILE``), so services launched by hand in
different terminals or on different hosts agree on the run; ``--connect``/``--listen`` join them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from swarmslam.common import topology
from swarmslam.common.cli.busopts import add_bus_options, open_bus
from swarmslam.common.cli.options import add_run_options, config_from_args, rate_type
from swarmslam.common.provenance import provenance
from swarmslam.common.world import load_world

SERVICES = list(topology.PIPELINE)
RECORDED_UNTIL = ",".join([topology.SOURCE, *(s for s in topology.PIPELINE if s != "recorder")])
FROM_RECORDER = "recorder"  # --resume without a file: ask the recorder


def add_restart_options(p: argparse.ArgumentParser) -> None:
    """The source's options for services that may be restarted (sim, replay-source)."""
    p.add_argument(
        "--allow-restart",
        default="",
        metavar="LIST",
        help="comma-separated services (pose_filter, mapper) whose loss does not stop the run: the source "
        "waits for them to come back (resumed)",
    )
    p.add_argument(
        "--restart-grace",
        type=float,
        default=60.0,
        metavar="S",
        help="how long to wait for a lost --allow-restart service before stopping the run (default 60)",
    )


def register(sub) -> None:
    helps = {
        "sim": "vehicle and sensor simulator: publishes world, controls, truth and scans",
        "pose-filter": "PSO / FastSLAM pose filter: particles and pose estimates",
        "mapper": "landmark EKF mapper with R adaptation: map priors and map estimates",
        "evaluator": "errors against the truth: per-scan metrics and the run summary",
        "smoother": "factor-graph smoother baseline (GTSAM iSAM2, batch Levenberg-Marquardt): online and smoothed "
        "estimates",
        "record": "record every topic of the run to an MCAP file",
    }
    for name, text in helps.items():
        p = sub.add_parser(name, help=text, description=f"Start the {text}.")
        add_run_options(p)
        add_bus_options(p)
        if name == "sim":
            p.add_argument(
                "--rate",
                type=rate_type,
                default=0.0,
                metavar="max|FACTOR",
                help="'max' (default): as fast as the services allow; FACTOR: sim time at FACTOR x real time",
            )
            p.add_argument(
                "--window",
                type=int,
                default=20,
                metavar="SCANS",
                help="at --rate max, run at most this many scans ahead of the evaluator (default 20)",
            )
            p.add_argument(
                "--expect",
                default=",".join(SERVICES),
                metavar="LIST",
                help=f"comma-separated services to wait for before starting (default {','.join(SERVICES)})",
            )
            p.add_argument(
                "--ready-timeout",
                type=float,
                default=60.0,
                metavar="S",
                help="give up when they are not ready after S seconds",
            )
            add_restart_options(p)
        if name in ("pose-filter", "mapper"):
            p.add_argument(
                "--resume",
                nargs="?",
                const=FROM_RECORDER,
                metavar="FILE.mcap",
                help="continue a run from this service's last keyframe: the history (keyframe, inputs after it, "
                "what is already recorded) comes from the run's recorder over the bus, or from FILE.mcap",
            )
        if name == "evaluator":
            p.add_argument(
                "--smoother",
                action="store_true",
                help="score the smoother's estimates too, and wait for its final path and map before the summary "
                "(the run has a smoother beside the filter: swarmslam run --smoother)",
            )
        if name == "record":
            p.add_argument(
                "--out", default="recordings", metavar="DIR", help="folder for <run>.mcap (default recordings/)"
            )
            p.add_argument("--file", metavar="FILE", help="exact output path (overrides --out)")
            p.add_argument(
                "--expect",
                default=RECORDED_UNTIL,
                metavar="LIST",
                help=f"services whose 'done' ends the recording (default {RECORDED_UNTIL})",
            )
        p.set_defaults(func=lambda a, n=name: start(n, a))


def start(name: str, args: argparse.Namespace) -> int:
    from swarmslam.common.runtime import service_loop as service

    cfg = config_from_args(args)
    if name == "sim":
        from swarmslam.services.sim.node import SimNode

        node = SimNode(cfg, load_world(cfg.world))
        bus = open_bus(args, cfg.run_id, "sim")
        try:
            expect = [s for s in args.expect.split(",") if s]
            return service.serve_sim(
                node,
                bus,
                expect,
                rate=args.rate,
                window=args.window,
                ready_timeout=args.ready_timeout,
                restartable=[s for s in args.allow_restart.split(",") if s],
                restart_grace=args.restart_grace,
            )
        finally:
            bus.close()
    if name == "record":
        from swarmslam.services.recorder.service import serve_recorder

        path = Path(args.file) if args.file else Path(args.out) / f"{cfg.run_id}.mcap"
        bus = open_bus(args, cfg.run_id, "recorder")
        try:
            expect = [s for s in args.expect.split(",") if s]
            return serve_recorder(bus, path, provenance(cfg.to_dict(), "swarmslam record"), expect)
        finally:
            bus.close()
    bus = open_bus(args, cfg.run_id, name.replace("-", "_"))
    bus.declare_starting()  # the source waits while this service loads or compiles its kernels
    try:
        if name == "pose-filter":
            from swarmslam.services.pose_filter.node import PoseFilterNode as Node
        elif name == "mapper":
            from swarmslam.services.mapper.node import MapperNode as Node
        elif name == "smoother":
            from swarmslam.services.smoother.node import SmootherNode as Node
        else:
            from swarmslam.services.evaluator.node import EvaluatorNode as Node
        node = Node(cfg, smoother=True) if getattr(args, "smoother", False) else Node(cfg)
        if name in ("pose-filter", "mapper"):
            from swarmslam.common import kernels

            kernels.warm_up()  # load the compiled kernels now, not at the first scan
        return service.serve_node(node, bus, resume=history_source(getattr(args, "resume", None), node, bus))
    finally:
        bus.close()


def history_source(resume: str | None, node, bus):
    """Where ``--resume`` takes the history from: the recorder over the bus, or a recording file."""
    if resume is None:
        return None
    from swarmslam.common.runtime import resume as res

    if resume == FROM_RECORDER:
        return res.RecorderHistory(bus, node.name, node.inputs, node.outputs)
    return res.FileHistory(resume, node.name, node.inputs, node.outputs)
