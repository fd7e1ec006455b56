"""The child process of ``runtime/compile_cache.py``: compile a configuration's kernels by running it
on the small world for a few scans, printing the name of each kernel as numba starts compiling it."""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Callable

from swarmslam.common.config import RunConfig

WARM_SCANS = 3
"""Scans of the small world the child runs: every kernel a run calls is called by then."""


def compile_kernels(cfg: RunConfig, report: Callable[[str], None]) -> None:
    """Run ``cfg`` on the small world for ``WARM_SCANS`` scans; report each kernel numba compiles."""
    from numba.core import event

    report("fmath")  # its loops compile as the module is imported
    from swarmslam.common import kernels
    from swarmslam.common.tools.offline import run_offline, sim_source

    class _Report(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            func = getattr((ev.data or {}).get("dispatcher"), "py_func", None)
            if getattr(func, "__module__", "").startswith("swarmslam"):  # not numba's own helpers
                report(func.__name__)

        def on_end(self, ev: event.Event) -> None:
            pass

    small = dataclasses.replace(
        cfg, run_id="compile", world="small", scenario=dataclasses.replace(cfg.scenario, loops=1)
    )
    with event.install_listener("numba:compile", _Report()):
        kernels.warm_up()
        scans = 0
        source = []
        for item in sim_source(small):
            source.append(item)
            scans += item[1] == "scan"
            if scans > WARM_SCANS:
                break
        run_offline(small, source=source, partial=True)


def main(argv: list[str]) -> int:
    cfg = RunConfig.from_dict(json.loads(argv[0]))
    compile_kernels(cfg, lambda name: print(name, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
