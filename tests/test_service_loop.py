"""Service input handling over a fake bus with the real interface: bad input is rejected and counted,
the service keeps running and still produces the right outputs."""

from __future__ import annotations

import numpy as np
import pytest

from swarmslam.common import codec, messages
from swarmslam.common.node import InputError
from swarmslam.common.runtime.service_loop import serve_node
from swarmslam.common.tools.offline import run_offline, sim_source
from swarmslam.services.evaluator.node import EvaluatorNode
from swarmslam.services.mapper.node import MapperNode
from swarmslam.services.pose_filter.node import PoseFilterNode
from tests.conftest import short_config
from tests.fakes import FakeBus


def _inputs(cfg, topics):
    return [(t, messages.encode(t, m)) for _, t, m in sim_source(cfg) if t in topics]


def test_pose_filter_service_survives_hostile_input_and_matches_offline():
    cfg = short_config("small", "fastslam1", particles=5, seed=2, loops=1)
    off: dict[str, list[bytes]] = {}
    run_offline(cfg, sink=lambda s, t, m: off.setdefault(t, []).append(codec.pack(m)))
    # the pose filter's real inputs: simulator streams plus the mapper's priors from the offline run
    good = _inputs(cfg, ("world", "control", "scan")) + [("map_prior", b) for b in off["map_prior"]]
    hostile = [
        ("control", b"\x00garbage"),
        ("scan", codec.pack({"seq": 10**6, "scan": 0})),
        (
            "map_prior",
            codec.pack(
                {
                    "seq": 0,
                    "scan": 0,
                    "step": 8,
                    "t": 0.2,
                    "ids": np.zeros(0, np.int64),
                    "mean": np.zeros((7, 0, 2)),
                    "cov": np.zeros((7, 0, 2, 2)),
                    "r": np.eye(2),
                }
            ),
        ),
        ("control", good[1][1]),  # a replayed control: repeated sequence number
    ]
    items = good[:3] + hostile + good[3:]
    bus = FakeBus(items)
    node = PoseFilterNode(cfg)
    assert serve_node(node, bus) == 0
    outs: dict[str, list[bytes]] = {}
    for t, data in bus.published:
        if not t.startswith("status/"):
            outs.setdefault(t, []).append(data)
    assert outs["particles"] == off["particles"] and outs["pose"] == off["pose"]
    final = messages.decode("status", bus.published[-1][1])
    assert final["state"] == "done"
    assert sum(final["counters"]["rejected"].values()) == 4


def test_nodes_reject_inconsistent_inputs():
    cfg = short_config("small", "fastslam1", particles=5)
    m = MapperNode(cfg)
    bad = {
        "seq": 0,
        "scan": 0,
        "step": 8,
        "t": 0.2,
        "poses": np.zeros((6, 3)),
        "logw": np.zeros(6),
        "ancestors": np.zeros(6, np.int64),
        "resampled": False,
        "neff": 1.0,
        "stats": {},
    }
    with pytest.raises(InputError, match="particles"):
        m.handle("particles", bad)
    bad = dict(bad, poses=np.zeros((5, 3)), logw=np.zeros(5), ancestors=np.full(5, 9, np.int64))
    with pytest.raises(InputError, match="ancestor"):
        m.handle("particles", bad)
    pf = PoseFilterNode(cfg)
    c = {"seq": 0, "step": 1, "t": 0.025, "dt": 0.025, "u": np.array([3.0, 0.0]), "scan_follows": False, "last": False}
    pf.handle("control", c)
    with pytest.raises(InputError, match="repeat"):
        pf.handle("control", c)
    assert EvaluatorNode(cfg).handle("truth", {"seq": 0, "step": 1, "t": 0.025, "pose": np.zeros(3)}) == []
