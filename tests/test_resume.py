"""Keyframes and resume: a restarted pose filter or mapper continues its run byte for byte.

Pure tests (no bus): node state -> keyframe -> a new node restored from it gives the same outputs
for the rest of the inputs as the original; the history read from a recording; old configurations.
Zenoh tests: SIGKILL the mapper or the pose filter mid-run under ``swarmslam run
--restart-on-failure``; the run finishes, reports the restart, and its recording equals an
uninterrupted run's (the offline engine's, which equals a live run's: tests/test_pipeline.py).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from swarmslam.common import codec, messages
from swarmslam.common.config import RunConfig
from swarmslam.common.recording import read_recording
from swarmslam.common.runtime.processes import find_service
from swarmslam.common.runtime.resume import (
    FileHistory,
    History,
    RecorderHistory,
    answer_history_request,
    decode_history,
    encode_history,
    read_history,
    restore_node,
    run_resumed,
)
from swarmslam.common.runtime.service_loop import serve_node
from swarmslam.common.state import StateError
from swarmslam.common.tools.replay import diff_recordings, record_offline_run
from swarmslam.services.mapper.node import MapperNode
from swarmslam.services.pose_filter.node import PoseFilterNode
from tests.conftest import short_config
from tests.fakes import FakeBus
from tests.waiting import wait_for_data

NODES = {"pose_filter": PoseFilterNode, "mapper": MapperNode}


def config(variant: str = "fastslam1", keyframe_every: int = 20, **kw) -> RunConfig:
    """A short run of ``variant``; ``fastslam1-ml``: FastSLAM 1.0 with unknown association."""
    if variant.endswith("-ml"):
        variant, kw = variant[: -len("-ml")], {**kw, "association": "ml"}
    return dataclasses.replace(short_config("small", variant, particles=6, seed=4, **kw), keyframe_every=keyframe_every)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Offline recordings of one lap of the small world (217 scans), keyframes every 20 scans."""
    out = {}
    for variant in ("fastslam1", "fastslam2", "nf-pso", "fastslam1-ml"):
        out[variant] = record_offline_run(config(variant), tmp_path_factory.mktemp(variant))
    return out


def history_at(rec, service: str, index: int, recorded_extra: int) -> History:
    """The history of ``service`` resumed from its keyframe ``index``, dead ``recorded_extra``
    messages per output topic after it: every input after the keyframe, in recorded order."""
    node = NODES[service](config())
    kf = rec.by_topic(messages.keyframe_topic(service))[index]
    after = messages.decode("keyframe", kf.data)["inputs"]
    msgs = [m for m in rec.messages if m.topic in node.inputs and m.sequence > after.get(m.topic, -1)]
    sent = messages.decode("keyframe", kf.data)["sent"]
    recorded = {t: sent.get(t, 0) + recorded_extra for t in node.outputs}
    kf_topic = messages.keyframe_topic(service)
    recorded[kf_topic] = max(recorded[kf_topic], index + 1)  # the keyframe itself is recorded
    return History(service, kf.data, msgs, recorded)


def assert_continues(rec, service: str, outs: list, recorded: dict[str, int]) -> None:
    """The resumed outputs are exactly the original's after what was recorded."""
    for t in NODES[service].outputs:
        orig = [m.data for m in rec.by_topic(t)][recorded.get(t, 0) :]
        new = [codec.pack(m) for topic, m in outs if topic == t]
        assert new == orig, f"{service} {t}: {len(new)} resumed vs {len(orig)} original messages"


@pytest.mark.parametrize("variant", ["fastslam1", "fastslam2", "nf-pso", "fastslam1-ml"])
@pytest.mark.parametrize("service", ["pose_filter", "mapper"])
def test_node_restored_from_a_keyframe_continues_byte_for_byte(recordings, variant, service):
    rec = read_recording(recordings[variant])
    kfs = rec.by_topic(messages.keyframe_topic(service))
    assert len(kfs) == 217 // 20
    for index, extra in ((0, 0), (4, 13), (len(kfs) - 1, 5)):
        h = history_at(rec, service, index, extra)
        outs = run_resumed(NODES[service](config(variant)), h)
        assert outs, "nothing left to compute"
        assert_continues(rec, service, outs, h.recorded)


def test_keyframe_point_and_counts(recordings):
    rec = read_recording(recordings["fastslam1"])
    for service in NODES:
        for i, m in enumerate(rec.by_topic(messages.keyframe_topic(service))):
            kf = messages.decode("keyframe", m.data)
            assert kf["seq"] == i and kf["scan"] == 20 * i + 19 and kf["service"] == service
            assert kf["sent"].get(messages.keyframe_topic(service), 0) == i
    kf = messages.decode("keyframe", rec.by_topic("keyframe/pose_filter")[2].data)
    assert kf["sent"] == {"particles": 60, "pose": 60, "keyframe/pose_filter": 2}  # pose: one per interval
    assert kf["inputs"] == {"control": 59, "scan": 59, "map_prior": 59}
    kf = messages.decode("keyframe", rec.by_topic("keyframe/mapper")[2].data)
    assert kf["sent"] == {"map_prior": 60, "map": 60, "keyframe/mapper": 2}
    assert kf["inputs"] == {"scan": 59, "particles": 59}


def test_history_from_a_recording_resumes_from_its_last_keyframe(recordings, tmp_path):
    path = recordings["nf-pso"]
    rec = read_recording(path)
    for service, cls in NODES.items():
        node = cls(config("nf-pso"))
        h = read_history(path, service, node.inputs, node.outputs)
        assert messages.decode("keyframe", h.keyframe_data)["scan"] == 199
        assert h.recorded[messages.keyframe_topic(service)] == 10 and f"status/{service}" not in h.recorded
        assert {m.topic for m in h.messages} <= set(node.inputs) and any(m.topic == "world" for m in h.messages)
        h2 = decode_history(list(reversed(encode_history(h))))  # over the bus, parts in any order
        assert (h2.keyframe_data, h2.recorded, [m.data for m in h2.messages]) == (
            h.keyframe_data,
            h.recorded,
            [m.data for m in h.messages],
        )
        assert FileHistory(path, service, node.inputs, node.outputs).fetch().recorded == h.recorded
        # a service dead since its last keyframe: the rest of the run, nothing already recorded
        h.recorded = {t: messages.decode("keyframe", h.keyframe_data)["sent"].get(t, 0) for t in node.outputs}
        h.recorded[messages.keyframe_topic(service)] += 1
        assert_continues(rec, service, run_resumed(cls(config("nf-pso")), h), h.recorded)
        # gap filling: one topic after a sequence number, no keyframe
        g = read_history(path, service, node.inputs[1:2], node.outputs, after={node.inputs[1]: 100})
        assert g.keyframe_data is None and [m.sequence for m in g.messages][:2] == [101, 102]


def test_without_keyframes_a_resume_starts_from_the_beginning(tmp_path):
    cfg = config(keyframe_every=0)
    path = record_offline_run(cfg, tmp_path)
    rec = read_recording(path)
    assert not any(t.startswith(messages.KEYFRAME_PREFIX) for t in rec.topics())
    node = MapperNode(cfg)
    h = read_history(path, "mapper", node.inputs, node.outputs)
    assert h.keyframe_data is None
    h.recorded = {"map_prior": 100, "map": 99}
    assert_continues(rec, "mapper", run_resumed(MapperNode(cfg), h), h.recorded)


def test_configurations_without_the_field_have_no_keyframes():
    d = config().to_dict()
    assert RunConfig.from_dict(d).keyframe_every == 20
    del d["keyframe_every"]
    assert RunConfig.from_dict(d).keyframe_every == 0  # recorded before keyframes: reprocesses unchanged
    with pytest.raises(ValueError, match="keyframe_every"):
        dataclasses.replace(config(), keyframe_every=-1)


def test_a_keyframe_that_does_not_fit_is_refused(recordings):
    rec = read_recording(recordings["fastslam1"])
    h = history_at(rec, "mapper", 1, 0)
    kf = messages.decode("keyframe", h.keyframe_data)
    with pytest.raises(StateError, match="means"):  # another particle count
        node = MapperNode(config())
        node.handle("world", messages.decode("world", rec.by_topic("world")[0].data))
        node.restore({**kf, "state": {**kf["state"], "means": kf["state"]["means"][:3]}})
    bad = dict(kf, state={**kf["state"], "w_prior": np.full(6, np.nan)})
    h.keyframe_data = codec.pack(bad)
    with pytest.raises(StateError, match="w_prior"):
        restore_node(MapperNode(config()), h)
    h.keyframe_data = codec.pack(dict(kf, service="pose_filter"))
    with pytest.raises(ValueError, match="cannot resume"):
        restore_node(MapperNode(config()), h)


class ResumeBus(FakeBus):
    """FakeBus plus queries answered by ``answer`` (a History) and a peer restart announced through
    the liveliness callback."""

    def __init__(self, items: list[tuple[str, bytes]], answer=None, restarted: str | None = None) -> None:
        super().__init__(items)
        self.answer = answer
        self.restarted = restarted
        self.queries = 0

    def watch_alive(self, on_change) -> None:
        if self.restarted:
            on_change(self.restarted, True)
            on_change(self.restarted, False)
            on_change(self.restarted, True)

    def query(self, topic: str, payload: bytes, timeout: float) -> list[bytes]:
        self.queries += 1
        return self.answer(payload)


def published(bus: ResumeBus, topic: str) -> list[bytes]:
    return [d for t, d in bus.published if t == topic]


def test_resumed_service_over_a_fake_bus_publishes_only_what_is_not_recorded(recordings):
    """serve_node with --resume: history from the 'recorder', live messages overlapping it."""
    rec = read_recording(recordings["fastslam1"])
    h = history_at(rec, "mapper", 4, 6)  # keyframe of scan 99, died 6 scans later
    live = [(m.topic, m.data) for m in rec.messages if m.topic in MapperNode.inputs and m.sequence >= 95]
    bus = ResumeBus(live, answer=lambda payload: encode_history(h))
    node = MapperNode(config())
    assert serve_node(node, bus, resume=RecorderHistory(bus, "mapper", node.inputs, node.outputs)) == 0
    for t in MapperNode.outputs:
        assert published(bus, t) == [m.data for m in rec.by_topic(t)][h.recorded[t] :], t
    final = messages.decode("status", bus.published[-1][1])
    assert final["state"] == "done" and not final["counters"]["rejected"] and not final["counters"]["lost"]
    assert final["counters"]["sent"]["map"] == 217 and final["counters"]["received"]["particles"] == 217
    assert final["counters"]["resume"]["keyframe_scan"] == 99 and final["counters"]["resume"]["suppressed"] > 0
    states = [messages.decode("status", d)["state"] for t, d in bus.published if t.startswith("status/")]
    assert states[0] == "ready" and "resumed" in states


def test_after_a_peer_restart_gaps_are_filled_from_the_recorder_and_repeats_dropped(recordings):
    """A killed publisher's last messages may reach the recorder and not this consumer (or the reverse)."""
    path = recordings["fastslam1"]
    rec = read_recording(path)
    items = [(m.topic, m.data) for m in rec.messages if m.topic in MapperNode.inputs]
    particles = [i for i, (t, _) in enumerate(items) if t == "particles"]
    repeat = items[particles[40]]
    items.insert(particles[60], repeat)  # particles 40 arrived twice
    del items[particles[51]], items[particles[50]]  # and particles 50 and 51 never arrived
    bus = ResumeBus(items, answer=lambda payload: answer_history_request(payload, path), restarted="pose_filter")
    assert serve_node(MapperNode(config()), bus) == 0
    for t in ("map_prior", "map", "keyframe/mapper"):
        assert published(bus, t) == [m.data for m in rec.by_topic(t)], t
    c = messages.decode("status", bus.published[-1][1])["counters"]
    assert c["repaired"] == {"particles": 2} and c["duplicates"] == 1 and not c["rejected"] and not c["lost"]
    assert bus.queries == 1


# -- over Zenoh -----------------------------------------------------------------------------------

ARG = {"mapper": "mapper", "pose_filter": "pose-filter"}
RUN = ["--world", "small", "--loops", "1", "--particles", "10", "--seed", "4", "--keyframe-every", "20"]


def run_config() -> RunConfig:
    return dataclasses.replace(short_config("small", "fastslam1", particles=10, seed=4), keyframe_every=20)


def start_run(out: Path, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "swarmslam.common.cli.main", "run", *RUN, "--out", str(out), "--quiet"]
    return subprocess.Popen(
        [*cmd, "--run", out.name, *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The uninterrupted run (offline: byte-identical to a live one, tests/test_pipeline.py)."""
    return record_offline_run(run_config(), tmp_path_factory.mktemp("reference"))


@pytest.mark.zenoh
@pytest.mark.parametrize("service", ["mapper", "pose_filter"])
def test_killed_service_is_restarted_and_the_run_matches_byte_for_byte(reference, tmp_path, service):
    out = tmp_path / f"kill-{service}"
    p = start_run(out, "--rate", "5", "--restart-on-failure")
    try:
        target = find_service(p.pid, service)
        wait_for_data(out, 250_000)  # mid-run: about scan 75 of 217
        os.kill(target.pid, signal.SIGKILL)
        text, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, text
    assert f"restarted                {service}" in text, text
    s = json.loads((out / "summary.json").read_text())
    assert s["messages_lost"] == 0 and s["messages_rejected"] == 0 and not s["failed_services"]
    [r] = s["restarts"]
    assert r["service"] == service and r["exit_code"] == -signal.SIGKILL
    assert r["resumed_after_s"] is not None and r["keyframe_scan"] is not None and r["keyframe_scan"] >= 19
    rec = read_recording(out / "run.mcap")
    assert rec.complete
    d = diff_recordings(reference, rec)  # every output and keyframe
    assert d.identical, d.describe()
    # map_final: ml association only; no smoother in this run
    assert set(d.channels) == set(messages.RECOMPUTED_TOPICS) - {"map_final", *messages.SMOOTHER_TOPICS}


@pytest.mark.zenoh
def test_a_second_failure_of_the_same_service_stops_the_run(tmp_path):
    out = tmp_path / "twice"
    p = start_run(out, "--rate", "5", "--restart-on-failure")
    try:
        first = find_service(p.pid, "mapper")
        wait_for_data(out, 150_000)
        os.kill(first.pid, signal.SIGKILL)
        second = find_service(p.pid, "mapper", exclude=first.pid)
        wait_for_data(out, 350_000)
        os.kill(second.pid, signal.SIGKILL)
        text, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode != 0, text
    assert "mapper died" in text and "FAILED" in text, text
    s = json.loads((out / "summary.json").read_text())
    assert s["failed_services"] == ["mapper"] and len(s["restarts"]) == 1


class _LateRecorderBus:
    """A bus whose history query finds no recorder for the first ``late`` asks (a queryable not yet
    routed to a session opened just now), then answers with ``parts``."""

    def __init__(self, late: int, parts: list[bytes]) -> None:
        self.late, self.parts, self.asked = late, parts, 0

    def query(self, key: str, payload: bytes, timeout: float) -> list[bytes]:
        self.asked += 1
        return [] if self.asked <= self.late else self.parts


def test_a_resumed_service_asks_again_until_the_recorder_answers(monkeypatch):
    parts = encode_history(History("mapper", None, [], {}, "the recorder"))
    bus = _LateRecorderBus(3, parts)
    got = RecorderHistory(bus, "mapper", ("scan",), ("map",)).fetch()
    assert bus.asked == 4 and got.service == "mapper" and got.messages == []
    monkeypatch.setattr("swarmslam.common.runtime.resume.QUERY_WAIT_S", 0.2)
    never = _LateRecorderBus(10**9, parts)
    with pytest.raises(RuntimeError, match="no recorder answered"):
        RecorderHistory(never, "mapper", ("scan",), ("map",)).fetch()
    assert never.asked > 1
