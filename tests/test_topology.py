"""common/topology.py: the one declaration of the pipeline's topics agrees with every node."""

from __future__ import annotations

import pytest

from swarmslam.common import messages, topology
from swarmslam.common.config import RunConfig
from swarmslam.common.runtime import launcher
from swarmslam.common.world import load_world
from swarmslam.services.evaluator.node import EvaluatorNode
from swarmslam.services.mapper.node import MapperNode
from swarmslam.services.monitor.node import TOPICS as MONITOR_TOPICS
from swarmslam.services.pose_filter.node import PoseFilterNode
from swarmslam.services.sim.node import SimNode
from swarmslam.services.smoother.node import SmootherNode

CFG = RunConfig(world="small")


@pytest.mark.parametrize(
    ("service", "node"),
    [
        ("pose_filter", PoseFilterNode(CFG)),
        ("mapper", MapperNode(CFG)),
        ("evaluator", EvaluatorNode(CFG)),
        ("sim", SimNode(CFG, load_world("small"))),
        ("smoother", SmootherNode(CFG)),
    ],
)
def test_each_nodes_inputs_and_outputs_are_the_topologys(service, node):
    assert set(node.inputs) == set(topology.inputs_of(service))
    assert set(node.outputs) == set(topology.outputs_of(service))


def test_every_topic_has_a_schema_and_the_recorder_and_monitor_see_all():
    assert set(topology.TOPICS) == set(messages.INPUT_TOPICS + messages.RECOMPUTED_TOPICS)
    for name in topology.TOPICS:
        messages.schema_of(name)  # raises for a topic without a schema
    assert set(topology.inputs_of("recorder")) == set(topology.TOPICS)
    assert {t for t in topology.TOPICS if not t.startswith("keyframe/")} <= set(MONITOR_TOPICS)
    assert all(t.delivery == topology.LOSSLESS for t in topology.TOPICS.values())


def test_the_launcher_reads_the_topology():
    assert launcher.CONSUMER_INPUTS["mapper"] == topology.inputs_of("mapper")
    assert launcher.PUBLISHERS["map_prior"] == "mapper"
    assert set(launcher.COMMANDS) == set(topology.PIPELINE) | {topology.SMOOTHER}
    assert launcher.CONSUMER_INPUTS[topology.SMOOTHER] == topology.inputs_of(topology.SMOOTHER)


def test_the_smoother_runs_beside_the_filter_or_alone():
    assert topology.pipeline("fastslam1") == topology.PIPELINE
    assert topology.pipeline("fastslam1", smoother=True) == (topology.SMOOTHER, *topology.PIPELINE)
    for variant in topology.SMOOTHER_VARIANTS:
        assert set(topology.pipeline(variant)) == {topology.SMOOTHER, "evaluator", "recorder"}


def test_flow_control_paces_on_the_evaluator_else_the_mapper():
    assert topology.flow_topic(["pose_filter", "mapper", "evaluator", "recorder"]) == "metrics"
    assert topology.flow_topic(["pose_filter", "mapper"]) == "map"
    assert topology.flow_topic(["recorder"]) is None
