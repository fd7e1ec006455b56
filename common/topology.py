"""The pipeline's topology in one place: services, topics, who publishes and who consumes each,
the delivery policy and the flow control (docs/architecture.md, "Processes and topics").

The launcher, ``swarmslam run``, the bench, the message accounting and the bus loop read it;
``tests/test_topology.py`` checks every node's ``inputs`` and ``outputs`` against it.
"""

from __future__ import annotations

from dataclasses import dataclass

SOURCE = "sim"
"""The role that publishes a run's input streams: the simulator, or ``replay`` of a recording."""

PIPELINE = ("pose_filter", "mapper", "evaluator", "recorder")
"""The lossless consumers ``swarmslam run`` starts before the source, in start order after the recorder."""

RESTARTABLE = ("pose_filter", "mapper")
"""The services that can resume from a state keyframe after a failure."""

SMOOTHER = "smoother"
SMOOTHER_VARIANTS = ("isam2", "batch")
"""``--variant`` values that run the factor-graph smoother alone, with no pose filter or mapper:
its final estimate is iSAM2's own or a batch Levenberg-Marquardt fit (services/smoother/)."""

BEST_EFFORT = ("monitor",)
"""Consumers that may fall behind, fail or be absent without affecting the run."""

LOSSLESS = "lossless"
BEST_EFFORT_DELIVERY = "best-effort"


@dataclass(frozen=True)
class Topic:
    """One topic: its publisher, its lossless consumers (the recorder records every topic too)
    and its delivery policy."""

    name: str
    publisher: str
    consumers: tuple[str, ...]
    delivery: str = LOSSLESS


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic("world", SOURCE, ("pose_filter", "mapper", "evaluator", SMOOTHER)),
        Topic("control", SOURCE, ("pose_filter", SMOOTHER)),
        Topic("truth", SOURCE, ("evaluator",)),
        Topic("scan", SOURCE, ("pose_filter", "mapper", "evaluator", SMOOTHER)),
        Topic("end", SOURCE, ("mapper", "evaluator", SMOOTHER)),
        Topic("map_prior", "mapper", ("pose_filter",)),
        Topic("particles", "pose_filter", ("mapper", "evaluator")),
        Topic("pose", "pose_filter", ("evaluator",)),
        Topic("map", "mapper", ("evaluator",)),
        Topic("map_final", "mapper", ("evaluator",)),  # ml association only, after the last scan
        Topic("metrics", "evaluator", ()),
        Topic("summary", "evaluator", ()),
        Topic("keyframe/pose_filter", "pose_filter", ()),
        Topic("keyframe/mapper", "mapper", ()),
        # the smoother (swarmslam run --smoother, --variant isam2|batch): per scan, and after the last
        Topic("smoother_pose", SMOOTHER, ("evaluator",)),
        Topic("smoother_path", SMOOTHER, ("evaluator",)),
        Topic("smoother_map", SMOOTHER, ("evaluator",)),
    )
}

FLOW_CONTROL = ("metrics", "map")
"""The source runs at most a window of scans ahead of the first of these topics whose publisher
it expects: the evaluator's metrics, else the mapper's map (``serve_source``)."""


def smoother_alone(variant: str) -> bool:
    """Whether ``variant`` runs the smoother alone (no pose filter, no mapper)."""
    return variant in SMOOTHER_VARIANTS


def pipeline(variant: str, smoother: bool = False) -> tuple[str, ...]:
    """The lossless consumers a run starts, as ``PIPELINE``: the smoother, evaluator and recorder for a
    smoother variant; ``PIPELINE`` with the smoother first when ``smoother`` runs it beside the filter."""
    if smoother_alone(variant):
        return (SMOOTHER, "evaluator", "recorder")
    return (SMOOTHER, *PIPELINE) if smoother else PIPELINE


def publisher(topic: str) -> str:
    """The service that publishes ``topic``."""
    return TOPICS[topic].publisher


def inputs_of(service: str) -> tuple[str, ...]:
    """The topics ``service`` consumes losslessly, in the order of ``TOPICS``."""
    if service == "recorder":
        return tuple(TOPICS)
    return tuple(name for name, t in TOPICS.items() if service in t.consumers)


def outputs_of(service: str) -> tuple[str, ...]:
    """The topics ``service`` publishes, in the order of ``TOPICS``."""
    return tuple(name for name, t in TOPICS.items() if t.publisher == service)


def flow_topic(expected: tuple[str, ...] | list[str]) -> str | None:
    """The topic the source paces itself on, given the services it expects (None: no pacing)."""
    for topic in FLOW_CONTROL:
        if publisher(topic) in expected:
            return topic
    return None
