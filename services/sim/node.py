"""Simulator as a source node: ``start()`` gives the world, ``step()`` one control period's messages."""

from __future__ import annotations

from swarmslam.common.config import RunConfig
from swarmslam.common.node import Output
from swarmslam.common.world import World
from swarmslam.services.sim.step import Simulator


class SimNode:
    name = "sim"
    inputs: tuple[str, ...] = ()
    outputs = ("world", "control", "truth", "scan", "end")

    def __init__(self, cfg: RunConfig, world: World) -> None:
        self.sim = Simulator(world, cfg.scenario, cfg.seed)

    @property
    def finished(self) -> bool:
        return self.sim.state.done

    @property
    def scans(self) -> int:
        return self.sim.state.scans

    def start(self) -> list[Output]:
        return [("world", self.sim.world_message())]

    def step(self) -> list[Output]:
        out = self.sim.step()
        st = self.sim.state
        if st.done:
            out.append(("end", {"step": st.step, "scans": st.scans, "t": st.step * self.sim.sc.dt}))
        return out
