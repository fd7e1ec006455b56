"""Running a whole pipeline as a library call: ``run_pipeline(cfg, out) -> PipelineResult``.

``swarmslam run`` and ``swarmslam replay`` (through the CLI, which only parses and prints) and
the bench call it. It starts the lossless consumers, optionally the Rerun monitor (best effort),
then the source; supervises them (services/…/node.py through the bus loop, runtime/launcher.py);
and writes ``summary.json`` beside the recording.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmslam.common import topology
from swarmslam.common.config import RunConfig
from swarmslam.common.runtime import compile_cache
from swarmslam.common.runtime.launcher import Launcher, finish_summary, last_error_line, scan_progress

RECORDING_NAME = "run.mcap"
SUMMARY_NAME = "summary.json"


@dataclass
class PipelineResult:
    """What a run came to: exit code (0: every service finished, nothing lost), the summary
    (evaluator figures plus accounting), the recording's path (None if none was written) and, on
    failure, why: the reason and each failed service's last error line from its log."""

    code: int
    summary: dict[str, Any] = field(default_factory=dict)
    recording: Path | None = None
    reason: str = ""
    errors: dict[str, str] = field(default_factory=dict)

    @property
    def lost(self) -> int:
        return int(self.summary.get("messages_lost") or 0)

    @property
    def ok(self) -> bool:
        return self.code == 0 and self.lost == 0


def compile_first(cfg: RunConfig, progress: bool) -> float:
    """Compile the configuration's kernels before any service starts, if they are not cached yet,
    with a progress line naming each kernel (a fresh install's first run: about 30 s on 2 cores)."""
    from tqdm import tqdm

    if compile_cache.is_compiled(cfg):
        return 0.0
    if progress:
        print(
            f"compiling kernels for {cfg.filter.variant} (once per install, about 30 s on 2 idle cores;"
            f" cached in {compile_cache.cache_root()})",
            file=sys.stderr,
            flush=True,
        )
    bar = tqdm(desc="compiling", unit="kernel", dynamic_ncols=True, disable=not progress, leave=False)

    def report(name: str) -> None:
        bar.set_postfix_str(name, refresh=False)
        bar.update(1)

    try:
        took = compile_cache.ensure_compiled(cfg, report)
    finally:
        bar.close()
    if progress:
        print(f"compiled {bar.n} kernels in {took:.0f} s", file=sys.stderr, flush=True)
    return took


def simulator_source(rate: float) -> list[str]:
    """The command line of the simulator as a run's source; ``rate`` 0 is as fast as possible."""
    return ["sim", "--rate", "max" if rate <= 0 else str(rate)]


def run_pipeline(
    cfg: RunConfig,
    out: str | Path,
    *,
    source: list[str] | None = None,
    rate: float = 0.0,
    viewer: bool = False,
    save_rrd: str | None = None,
    timeout: float | None = None,
    restart_on_failure: bool = False,
    progress: bool = True,
    attach: Callable[[Launcher], Callable[[], None]] | None = None,
    zenoh: dict[str, Any] | None = None,
    smoother: bool = False,
) -> PipelineResult:
    """Run ``cfg`` as separate processes over Zenoh on loopback and write ``out/summary.json``.

    ``source``: the source's command line (default the simulator at ``rate``: 0 as fast as the
    consumers allow, else a multiple of real time). ``viewer``/``save_rrd`` start the Rerun monitor
    too. ``restart_on_failure`` restarts a failed pose filter or mapper once each (``--resume``).
    ``attach(launcher)`` is called before any service starts and returns a function called once
    they have stopped, before the launcher closes (the bench measures latency and memory so).
    ``zenoh``: Zenoh config entries for the launcher's router and every service (e.g. a shorter
    lease, ``transport/link/tx/lease``). The monitor is best-effort: the source waits for it so
    that the view starts at the first message, but its loss or freeze never stops the run.
    ``smoother`` starts the factor-graph smoother beside the filter; a smoother variant
    (``--variant isam2|batch``) runs it alone (``topology.pipeline``).
    """
    from tqdm import tqdm

    out = Path(out)
    source = list(source) if source is not None else simulator_source(rate)
    restart = topology.RESTARTABLE if restart_on_failure else ()
    launcher = Launcher(cfg, out, restart=restart, zenoh=zenoh)
    recording = out / RECORDING_NAME
    detach = attach(launcher) if attach is not None else None
    t0 = time.monotonic()
    compile_first(cfg, progress)
    bar = tqdm(desc="scans", unit="scan", dynamic_ncols=True, disable=not progress, leave=progress)
    try:
        services = topology.pipeline(cfg.filter.variant, smoother)
        launcher.start_consumers(recording, services, smoother and not topology.smoother_alone(cfg.filter.variant))
        expect = list(services)
        if viewer or save_rrd:
            mon = ["monitor"] + (["--viewer"] if viewer else []) + (["--save", save_rrd] if save_rrd else [])
            launcher.start("monitor", mon, best_effort=True)
            expect.append("monitor")  # waited for, never fatal: serve_source treats topology.BEST_EFFORT so
        if restart:  # the source waits for a lost pose filter or mapper to come back
            source = [*source, "--allow-restart", ",".join(restart)]
        launcher.start("sim", [*source, "--expect", ",".join(expect)])
        res = launcher.supervise(scan_progress(bar), timeout=timeout)
        wall = time.monotonic() - t0
    finally:
        bar.close()
        if detach is not None:
            detach()
        launcher.close()
    res.recording = recording if recording.exists() else None
    errors = {name: line for name in res.failed if (line := last_error_line(launcher.logs.get(name, out / "-")))}
    summary = finish_summary(res, launcher, wall)
    summary["errors"] = errors
    (out / SUMMARY_NAME).write_text(json.dumps(summary, indent=1, sort_keys=True))
    return PipelineResult(res.code, summary, res.recording, res.reason, errors)
