"""Service input handling over a fake bus with the real interface: bad input is rejected and counted,
the service keeps running and still produces the right outputs."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from swarmslam.common import codec, messages
from swarmslam.common.node import InputError
from swarmslam.common.recording import read_recording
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
    one = np.array([0.025])
    c = {"seq": 0, "step": 1, "t": one, "dt": one, "u": np.array([[3.0, 0.0]]), "scan_follows": False, "last": False}
    pf.handle("control", c)
    with pytest.raises(InputError, match="repeat"):
        pf.handle("control", c)
    assert EvaluatorNode(cfg).handle("truth", {"seq": 0, "step": 1, "t": one, "pose": np.zeros((1, 3))}) == []


# -- gaps and hostile input over the bus, for every consuming service ---------------------------


def _stream(cfg) -> list[tuple[str, bytes]]:
    """Every message of an offline run, encoded, in production order: a valid delivery order."""
    items: list[tuple[str, bytes]] = []
    run_offline(cfg, sink=lambda s, t, m: items.append((t, codec.pack(m))))
    return items


def _published(bus: FakeBus) -> dict[str, list[bytes]]:
    outs: dict[str, list[bytes]] = {}
    for t, data in bus.published:
        if not t.startswith("status/"):
            outs.setdefault(t, []).append(data)
    return outs


def _within(timeout: float, fn, *args, **kw):
    """``fn(*args, **kw)`` in a thread; its result, or a failure if it has not returned in ``timeout`` s
    (a service that waits forever for input it will never get is a failing test, not a hung one)."""
    out: list = []
    t = threading.Thread(target=lambda: out.append(fn(*args, **kw)), daemon=True)
    t.start()
    t.join(timeout)
    assert out, f"{getattr(fn, '__name__', fn)} did not return within {timeout:g} s"
    return out[0]


def _without(items, topic: str, seq: int) -> list[tuple[str, bytes]]:
    """``items`` less the message ``seq`` of ``topic``: a lost message."""
    out = [(t, d) for t, d in items if not (t == topic and codec.unpack(d)["seq"] == seq)]
    assert len(out) == len(items) - 1
    return out


CFG = short_config("small", "fastslam1", particles=5, seed=2, loops=1)
NODES = {"pose_filter": PoseFilterNode, "mapper": MapperNode, "evaluator": EvaluatorNode}
GAPS = {"pose_filter": "control", "mapper": "particles", "evaluator": "truth"}


@pytest.fixture(scope="module")
def stream() -> list[tuple[str, bytes]]:
    return _stream(CFG)


@pytest.mark.parametrize("service", sorted(NODES))
def test_a_sequence_gap_fails_the_service_naming_the_topic(stream, service):
    node = NODES[service](CFG)
    topic = GAPS[service]
    items = _without([it for it in stream if it[0] in node.inputs], topic, 20)
    bus = FakeBus(items)
    assert _within(60, serve_node, node, bus) == 1
    final = bus.statuses()[-1]
    assert final["state"] == "failed" and f"'{topic}': 1" in final["detail"], final


def test_a_sequence_gap_fails_the_recorder_naming_the_topic(stream, tmp_path):
    from swarmslam.services.recorder.service import serve_recorder

    bus = FakeBus(_without(stream, "scan", 3))
    assert _within(60, serve_recorder, bus, tmp_path / "r.mcap", {}, ["sim"]) == 1
    final = bus.statuses()[-1]
    assert final["state"] == "failed" and "'scan': 1" in final["detail"], final
    assert read_recording(tmp_path / "r.mcap").topics()["scan"] == 4  # scans 0-2 and 4: the file ends complete


def test_a_gap_on_the_flow_topic_fails_the_source(stream):
    from swarmslam.common.runtime.service_loop import serve_sim
    from swarmslam.common.world import load_world
    from swarmslam.services.sim.node import SimNode

    metrics = [it for it in stream if it[0] == "metrics"]
    bus = FakeBus([metrics[0], metrics[2]], alive=("evaluator",))
    assert _within(60, serve_sim, SimNode(CFG, load_world("small")), bus, ["evaluator"], window=0) == 1
    final = bus.statuses()[-1]
    assert final["state"] == "failed" and "'metrics': 1" in final["detail"], final
    assert bus.probes, "the source probed its routes before publishing"


class _Bridge:
    """A RerunBridge stand-in that counts what it is handed."""

    def __init__(self) -> None:
        self.handled: list[str] = []

    def handle(self, topic: str, msg: dict) -> None:
        self.handled.append(topic)

    def event(self, text: str, level: str = "INFO", scan: int | None = None) -> None:
        pass


def test_the_monitor_counts_gaps_and_drops_and_goes_on(stream):
    from swarmslam.services.monitor.node import MonitorNode

    node = MonitorNode(_Bridge())
    bus = FakeBus(_without([it for it in stream if it[0] in node.inputs], "pose", 100), lossy=True)
    bus.dropped = 7  # what a lossy inbox reports: it dropped its oldest to make room
    assert _within(60, serve_node, node, bus) == 0
    final = bus.statuses()[-1]
    assert final["state"] == "done"
    assert final["counters"]["lost"] == {"pose": 1} and final["counters"]["dropped"] == 7


HOSTILE = [
    ("scan", b"\x00garbage"),
    ("world", codec.pack({"seq": 5, "landmarks": "none"})),  # schema violation
    ("nope", codec.pack({"seq": 0})),  # a topic without a schema
]


@pytest.mark.parametrize("service", ["mapper", "evaluator"])
def test_hostile_input_over_the_bus_is_rejected_counted_and_harmless(stream, service):
    node = NODES[service](CFG)
    good = [it for it in stream if it[0] in node.inputs]
    particles = next(codec.unpack(d) for t, d in good if t == "particles")
    wrong_m = dict(particles, poses=np.zeros((7, 3)), logw=np.zeros(7), ancestors=np.arange(7, dtype=np.int64))
    replayed = next(it for it in good[3:] if it[0] == "particles")  # a repeated sequence number, later on
    hostile = list(HOSTILE)
    if service == "mapper":  # well formed, inconsistent with the run (the mapper checks M; the evaluator does not)
        hostile.append(("particles", codec.pack({**wrong_m, "seq": 999})))
    items = good[:5] + hostile + good[5:40] + [replayed] + good[40:]
    bus = FakeBus(items)
    assert serve_node(node, bus) == 0
    ref = FakeBus(good)
    assert serve_node(NODES[service](CFG), ref) == 0
    assert _published(bus) == _published(ref)  # harmless: the outputs of a clean run, byte for byte
    final = bus.statuses()[-1]
    assert final["state"] == "done"
    assert sum(final["counters"]["rejected"].values()) == len(hostile) + 1, final["counters"]["rejected"]


def test_evaluator_refuses_particles_of_another_run_size():
    """A particles message whose particle count is not the run's is an input error, not a silent score."""
    import pytest as _pytest

    from swarmslam.common.config import RunConfig, make_filter_config
    from swarmslam.common.node import InputError
    from swarmslam.services.evaluator.node import EvaluatorNode

    node = EvaluatorNode(RunConfig(world="small", filter=make_filter_config("fastslam1", particles=5)))
    msg = {
        "scan": 0,
        "step": 8,
        "t": 0.2,
        "poses": np.zeros((4, 3)),
        "logw": np.zeros(4),
        "ancestors": np.arange(4),
        "resampled": False,
        "neff": 4.0,
        "stats": {},
    }
    with _pytest.raises(InputError, match="4 particles"):
        node.handle("particles", msg)


def test_config_with_unknown_fields_is_a_clear_error():
    import pytest as _pytest

    from swarmslam.common.config import RunConfig

    with _pytest.raises(ValueError, match="unknown scenario field"):
        RunConfig.from_dict({"scenario": {"no_such_field": 1}})
