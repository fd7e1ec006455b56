"""Simulator as a source node: ``start()`` gives the world, ``step()`` one control period's messages.

The simulator steps at the control rate; the node holds each step's truth and control until the
interval ends (a scan follows, or the run's last step) and then gives the interval's truth and
controls, one message each (common/intervals.py), then the scan. Steps inside an interval give
nothing, so a paced source still paces every step.
"""

from __future__ import annotations

from typing import Any

from swarmslam.common.config import RunConfig
from swarmslam.common.intervals import join_steps
from swarmslam.common.node import Output
from swarmslam.common.world import World
from swarmslam.services.sim.step import Simulator


class SimNode:
    name = "sim"
    inputs: tuple[str, ...] = ()
    outputs = ("world", "control", "truth", "scan", "end")

    def __init__(self, cfg: RunConfig, world: World) -> None:
        self.sim = Simulator(world, cfg.scenario, cfg.seed)
        self._held: dict[str, list[dict[str, Any]]] = {"truth": [], "control": []}

    @property
    def finished(self) -> bool:
        return self.sim.state.done

    @property
    def scans(self) -> int:
        return self.sim.state.scans

    def start(self) -> list[Output]:
        return [("world", self.sim.world_message())]

    def step(self) -> list[Output]:
        out: list[Output] = []
        for topic, payload in self.sim.step():
            if topic in self._held:
                self._held[topic].append(payload)
            else:
                out.append((topic, payload))
        control = self._held["control"][-1]
        if not (control["scan_follows"] or control["last"]):
            return []
        batch = [(topic, join_steps(topic, self._held[topic])) for topic in ("truth", "control")]
        self._held = {"truth": [], "control": []}
        st = self.sim.state
        if st.done:
            out.append(("end", {"step": st.step, "scans": st.scans, "t": st.step * self.sim.sc.dt}))
        return batch + out
