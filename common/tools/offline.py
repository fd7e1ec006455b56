"""The offline engine: the services' nodes wired together in one process, no bus.

Used by ``reprocess``, ``experiment`` and ``bench``. Messages are delivered in FIFO order to every
node that consumes the topic, exactly as the bus would (nodes are insensitive to cross-topic
order), and stamped with the same per-service sequence numbers, so the outputs equal a live run's
byte for byte.
"""

from __future__ import annotations

from collections import deque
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
from swarmslam.services.smoother.node import SmootherNode

Sink = Callable[[str, str, dict[str, Any]], None]  # (service, topic, stamped message)


def _freeze(msg: dict[str, Any]) -> dict[str, Any]:
    for v in msg.values():
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
    return msg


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
    queue: deque[tuple[str, str, dict[str, Any]]] = deque()
    summary: dict[str, Any] = {}
    src = iter(sim_source(cfg) if source is None else source)
    while True:
        if not queue:
            item = next(src, None)
            if item is None:
                break
            queue.append(item)
        service, topic, msg = queue.popleft()
        _freeze(msg)
        if sink is not None:
            sink(service, topic, msg)
        if topic == "summary":
            summary = msg["summary"]
        for node in routes.get(topic, ()):
            outs: list[Output] = node.handle(topic, msg)
            for t, payload in outs:
                queue.append((node.name, t, stampers[node.name].stamp(t, payload)))
    unfinished = [n.name for n in nodes if not n.finished]
    if unfinished and not partial:
        raise RuntimeError(f"input ended before {', '.join(unfinished)} finished: the source is incomplete")
    return summary
