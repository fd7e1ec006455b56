"""``swarmslam monitor``: watch a run in the Rerun viewer (live or from a recording, or save an .rrd), or live in Foxglove."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from swarmslam.common.cli.busopts import add_bus_options, open_bus

log = logging.getLogger("swarmslam.monitor")

LINGER_S = 1.0  # live: keep drawing this long after the summary (final statuses, overtaken messages)

DESCRIPTION = """\
Log a run to Rerun: the true and estimated landmarks (with 2-sigma covariance ellipses) and
paths, the particles coloured by weight, the current scan as rays from the estimated pose, and
time series of position and heading error with 2-sigma bounds, Neff, PSO iterations and fitness,
R (range, bearing) against the truth and the pose NEES, plus a log of service events. Data go on
a 'scan' (sequence) and a 'sim_time' (duration) timeline, never the wall clock.

Live: subscribe to the run's topics on the Zenoh bus (--run, --connect/--listen) until the
evaluator's summary arrives. The monitor is best-effort: it drops its oldest inputs rather than
slow the pipeline down.
From a recording (--from FILE.mcap): convert as fast as possible, with the same view.

Sinks, any combination: --save FILE.rrd, --viewer (spawn a native viewer, bound to 127.0.0.1),
--connect-viewer URL (a viewer or server already running). Without a display, use --save and
open the file later where there is one: rerun FILE.rrd

Live only: --foxglove also serves the run to Foxglove on ws://127.0.0.1:PORT (a WebSocket data
source, loopback only), with the scene of 'swarmslam export --to foxglove'; it is a sink of its
own, so the Rerun sinks become optional. For a recording, export it instead.
"""

EPILOG = """\
examples:
  swarmslam monitor --from recordings/run/run.mcap --save run.rrd    # convert, headless
  rerun run.rrd                                                      # then look at it
  swarmslam monitor --from run.mcap --viewer                         # straight into a viewer
  swarmslam monitor --run myrun --connect tcp/127.0.0.1:7447 --viewer --save live.rrd
  swarmslam monitor --run myrun --connect tcp/127.0.0.1:7447 --foxglove  # open ws://127.0.0.1:8765 in Foxglove
  swarmslam run --viewer                                             # starts this monitor too
"""


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``monitor`` command to the CLI."""
    p = sub.add_parser(
        "monitor",
        help="watch a run in the Rerun viewer (live or from a recording) or save an .rrd file",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = p.add_argument_group("source (live bus by default)")
    src.add_argument(
        "--from", dest="source", metavar="FILE.mcap", help="convert this recording instead of listening to a live run"
    )
    src.add_argument(
        "--run",
        dest="run_id",
        metavar="ID",
        help="live: follow the run under swarmslam/<ID>/ (default: --config's run id, else 'run')",
    )
    src.add_argument(
        "--config",
        metavar="FILE",
        help="live: the run configuration JSON, shown in the viewer (swarmslam run passes it)",
    )
    out = p.add_argument_group("sinks (at least one)")
    out.add_argument("--save", metavar="FILE.rrd", help="write the Rerun recording to this file (works headless)")
    out.add_argument(
        "--viewer",
        action="store_true",
        help="spawn a native Rerun viewer (needs a display), or reuse one on --viewer-port",
    )
    out.add_argument(
        "--connect-viewer",
        metavar="URL",
        help="stream to a running viewer or server, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    out.add_argument(
        "--viewer-port",
        type=int,
        default=9876,
        metavar="PORT",
        help="port of the spawned viewer's gRPC server (default 9876)",
    )
    out.add_argument(
        "--foxglove",
        action="store_true",
        help="live: serve the run to Foxglove on a WebSocket on 127.0.0.1 (open ws://127.0.0.1:PORT in Foxglove)",
    )
    out.add_argument(
        "--foxglove-port",
        type=int,
        default=8765,
        metavar="PORT",
        help="port of the Foxglove WebSocket server (default 8765; 0 picks a free one, printed at start)",
    )
    tune = p.add_argument_group("view")
    tune.add_argument(
        "--particles-every",
        type=int,
        default=1,
        metavar="N",
        help="draw the particle cloud every N-th scan only (default 1: every scan)",
    )
    tune.add_argument("--quiet", action="store_true", help="no progress bar when converting")
    add_bus_options(p)
    p.set_defaults(func=run)


def _sinks(args: argparse.Namespace) -> bool:
    """Whether to spawn a viewer; raise ValueError when no sink is left."""
    from swarmslam.services.monitor.bridge import has_display

    spawn = bool(args.viewer)
    if spawn and not has_display():
        log.warning("monitor: no display (DISPLAY and WAYLAND_DISPLAY unset): not spawning a viewer")
        spawn = False
    if args.foxglove and args.source:
        raise ValueError(
            "--foxglove serves a live run; for a recording use: swarmslam export FILE.mcap --to foxglove OUT.mcap"
        )
    if not 0 <= args.foxglove_port <= 65535:
        raise ValueError("--foxglove-port must be 0-65535")
    if not (spawn or args.save or args.connect_viewer or args.foxglove):
        hint = ""
        if args.viewer:
            hint = " (no display here: use --save FILE.rrd, then 'rerun FILE.rrd' where there is one)"
        raise ValueError(f"nothing to log to: give --save FILE.rrd, --viewer, --connect-viewer URL or --foxglove{hint}")
    return spawn


def run(args: argparse.Namespace) -> int:
    """Convert a recording (``--from``) or follow a live run; return the exit code."""
    if args.particles_every < 1:
        raise ValueError("--particles-every must be at least 1")
    spawn = _sinks(args)
    if args.source:
        return _convert(args, spawn)
    return _live(args, spawn)


def _convert(args: argparse.Namespace, spawn: bool) -> int:
    from swarmslam.services.monitor.node import convert_recording

    if args.connect or args.listen:
        raise ValueError("--connect/--listen are for live mode; --from reads the recording alone")
    res = convert_recording(
        args.source,
        args.save,
        viewer=spawn,
        connect_url=args.connect_viewer,
        progress=not args.quiet,
        particles_every=args.particles_every,
        viewer_port=args.viewer_port,
    )
    what = f"{res.messages} messages in {res.seconds:.1f} s"
    if res.rejected:
        what += f", {res.rejected} rejected"
    if not res.complete:
        what += ", recording truncated"
    if res.rrd is not None:
        print(f"wrote {res.rrd} ({what}); open it with: rerun {res.rrd}")
    else:
        print(f"sent {what} to the viewer")
    return 0


def _live(args: argparse.Namespace, spawn: bool) -> int:
    from swarmslam.common.runtime import service_loop as service
    from swarmslam.services.monitor.bridge import RerunBridge
    from swarmslam.services.monitor.node import MonitorNode

    config = json.loads(Path(args.config).read_text()) if args.config else None
    run_id = args.run_id or (str(config["run_id"]) if config and config.get("run_id") else "run")
    bridges: list[Any] = []
    try:
        if spawn or args.save or args.connect_viewer:
            bridges.append(
                RerunBridge(
                    args.save,
                    spawn=spawn,
                    connect=args.connect_viewer,
                    recording_name=run_id,
                    particles_every=args.particles_every,
                    viewer_port=args.viewer_port,
                )
            )
        if args.foxglove:
            from swarmslam.services.monitor.foxglove_bridge import FoxgloveLive

            try:
                live = FoxgloveLive(args.foxglove_port, name=f"swarmslam {run_id}")
            except RuntimeError as exc:  # best-effort: without it the Rerun sinks go on, if any
                what = f"could not serve Foxglove on 127.0.0.1:{args.foxglove_port} ({exc}): choose another --foxglove-port"
                if not bridges:
                    raise RuntimeError(what) from None
                log.warning("monitor: %s; going on with the Rerun sinks", what)
            else:
                bridges.append(live)
                print(f"Foxglove: open {live.url()} as a WebSocket data source", flush=True)
        bridge: Any = bridges[0]
        if len(bridges) > 1:
            from swarmslam.services.monitor.foxglove_bridge import TeeBridge

            bridge = TeeBridge(*bridges)
        if config is not None:
            bridge.log_config({"config": config})
        node = MonitorNode(bridge, linger=LINGER_S)
        bus = open_bus(args, run_id, "monitor", lossy=True)
        try:
            return service.serve_node(node, bus)
        finally:
            bus.close()
    finally:
        for b in bridges:
            b.close()
        if args.save:
            print(f"wrote {args.save}; open it with: rerun {args.save}")
