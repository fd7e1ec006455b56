"""The offline engine: the services' nodes wired together in one process, no bus.

Used by ``reprocess``, ``experiment`` and ``bench``. The source is read one interval between scans
at a time; each topic's messages of that interval reach every node that consumes the topic in
their order, several at once where a node takes them so (``handle_many``: the pose filter predicts
an interval's steps in one kernel call), then what the nodes made of them, and so on. Nodes are
insensitive to cross-topic order, and outputs are stamped with the same per-service sequence
numbers as the bus stamps, so they equal a live run's byte for byte.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np

from swarmslam.common.config import RunConfig
from swarmslam.common.node import Output, Stamper
from swarmslam.common.topology import smoother_alone
from swarmslam.common.world import World, load_world
from swarmslam.services.evaluator.node import EvaluatorNode
from swarmslam.services.mapper.node import MapperNode
from swarmslam.services.pose_filter.node import PoseFilterNode
from swarmslam.services.sim.node import SimNode

Sink = Callable[[str, str, dict[str, Any]], None]  # (service, topic, stamped message)


def _freeze(msg: dict[str, Any]) -> dict[str, Any]:
    for v in msg.values():
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
    return msg


INTERVAL_LIMIT = 4096
"""Source messages delivered together at most, should a source have no scans for long."""


def _intervals(src: Iterator[tuple[str, str, dict[str, Any]]]) -> Iterator[list[tuple[str, str, dict[str, Any]]]]:
    """The source's messages in runs that end with each scan: one interval between scans."""
    run: list[tuple[str, str, dict[str, Any]]] = []
    for item in src:
        run.append(item)
        if item[1] == "scan" or len(run) >= INTERVAL_LIMIT:
            yield run
            run = []
    if run:
        yield run


def _deliver(node: Any, topic: str, msgs: list[dict[str, Any]]) -> list[Output]:
    """``msgs`` (one topic, in order) to ``node``: at once where it takes several, else one by one."""
    many = getattr(node, "handle_many", None)
    if many is not None:
        return many(topic, msgs)
    outs: list[Output] = []
    for msg in msgs:
        outs.extend(node.handle(topic, msg))
    return outs


def sim_source(cfg: RunConfig, world: World | None = None) -> Iterator[tuple[str, str, dict[str, Any]]]:
    """Stamped simulator messages (service, topic, message), one control step at a time."""
    node = SimNode(cfg, world or load_world(cfg.world))
    st = Stamper()
    for topic, payload in node.start():
        yield "sim", topic, st.stamp(topic, payload)
    while not node.finished:
        for topic, payload in node.step():
            yield "sim", topic, st.stamp(topic, payload)


def filter_nodes(cfg: RunConfig, smoother: bool = False) -> list[Any]:
    """The consuming nodes of one run, in delivery order: the filter's, with the smoother beside it
    (``smoother``), or the smoother alone for a smoother variant (``--variant isam2|batch``)."""
    if smoother or smoother_alone(cfg.filter.variant):
        # GTSAM takes about 0.17 s to import: only runs with the smoother pay it
        from swarmslam.services.smoother.node import SmootherNode
    if smoother_alone(cfg.filter.variant):
        return [SmootherNode(cfg), EvaluatorNode(cfg)]
    if smoother:
        return [PoseFilterNode(cfg), MapperNode(cfg), SmootherNode(cfg), EvaluatorNode(cfg, smoother=True)]
    return [PoseFilterNode(cfg), MapperNode(cfg), EvaluatorNode(cfg)]


def run_offline(
    cfg: RunConfig,
    source: Iterable[tuple[str, str, dict[str, Any]]] | None = None,
    sink: Sink | None = None,
    nodes: list[Any] | None = None,
    partial: bool = False,
    smoother: bool = False,
) -> dict[str, Any]:
    """Run the pipeline on ``source`` (default: the simulator); return the evaluator's summary.
    ``partial``: the source may end before the run does (compiling the kernels on a few scans).
    ``smoother``: the smoother runs beside the filter (``filter_nodes``)."""
    nodes = filter_nodes(cfg, smoother) if nodes is None else nodes
    stampers = {n.name: Stamper() for n in nodes}
    routes: dict[str, list[Any]] = {}
    for n in nodes:
        for t in n.inputs:
            routes.setdefault(t, []).append(n)
    summary: dict[str, Any] = {}
    src = iter(sim_source(cfg) if source is None else source)
    for wave in _intervals(src):
        while wave:  # the interval's messages, then what the nodes made of them, and so on
            groups: dict[str, list[dict[str, Any]]] = {}
            for service, topic, msg in wave:
                _freeze(msg)
                if sink is not None:
                    sink(service, topic, msg)
                if topic == "summary":
                    summary = msg["summary"]
                groups.setdefault(topic, []).append(msg)
            wave = []
            for topic, msgs in groups.items():
                for node in routes.get(topic, ()):
                    for t, payload in _deliver(node, topic, msgs):
                        wave.append((node.name, t, stampers[node.name].stamp(t, payload)))
    unfinished = [n.name for n in nodes if not n.finished]
    if unfinished and not partial:
        raise RuntimeError(f"input ended before {', '.join(unfinished)} finished: the source is incomplete")
    return summary
