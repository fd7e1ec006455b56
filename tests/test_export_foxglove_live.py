"""``monitor --foxglove``: a WebSocket client subscribes to the live server and receives the scene."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from websockets.sync.client import ClientConnection, connect

from swarmslam.common import messages
from swarmslam.common.tools.export.stream import stream_recording
from swarmslam.services.monitor.foxglove_bridge import TOPICS, FoxgloveLive, TeeBridge
from swarmslam.services.monitor.node import MonitorNode

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "recordings" / "reference" / "run.mcap"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
# clients keep every frame they have not read (max_queue=None): a full queue would stop them reading
# the socket, and so the server's answer to their close
TIMEOUT_S = 20.0


def recorded() -> list[tuple[str, dict[str, Any]]]:
    return [(t, m) for t, _, m in stream_recording(REFERENCE, ("world", "truth", "scan", "pose", "particles", "map"))]


def advertised(ws: ClientConnection, topics: set[str]) -> dict[str, int]:
    """Channel ids by topic, once the server has advertised all of ``topics``; fails after TIMEOUT_S."""
    chans: dict[str, int] = {}
    deadline = time.monotonic() + TIMEOUT_S
    while not topics <= set(chans):
        left = deadline - time.monotonic()
        assert left > 0, f"the server did not advertise {sorted(topics - set(chans))}"
        frame = ws.recv(timeout=left)
        if isinstance(frame, str):
            d = json.loads(frame)
            if d.get("op") == "advertise":
                chans.update({c["topic"]: c["id"] for c in d["channels"]})
    return chans


def first_message(ws: ClientConnection, subscription: int) -> tuple[int, bytes]:
    """(log time, payload) of the first data frame of ``subscription``; fails after TIMEOUT_S."""
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        left = deadline - time.monotonic()
        assert left > 0, f"no message on subscription {subscription}"
        frame = ws.recv(timeout=left)
        if isinstance(frame, bytes) and frame[0] == 1:  # opcode 1: message data
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            if sub == subscription:
                return log_time, frame[13:]


def subscribe(ws: ClientConnection, chans: dict[str, int], topics: list[str]) -> None:
    subs = [{"id": i + 1, "channelId": chans[t]} for i, t in enumerate(topics)]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


def wait_until(condition: Any, what: str) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting until {what}"
        time.sleep(0.01)


def test_live_server_sends_the_scene_to_a_subscriber() -> None:
    msgs = recorded()
    live = FoxgloveLive(0)
    node = MonitorNode(TeeBridge(live))
    try:
        assert live.url().startswith("ws://127.0.0.1:") and live.port > 0
        for topic, m in msgs[:300]:  # logged before the client connects
            node.handle(topic, m)
        with connect(live.url(), subprotocols=SUBPROTOCOLS, open_timeout=TIMEOUT_S, max_queue=None) as ws:
            topics = [TOPICS["world"], TOPICS["landmarks"], TOPICS["particles"]]
            chans = advertised(ws, set(topics))
            subscribe(ws, chans, topics)
            wait_until(lambda: live.scene["world"].has_sinks() and live.particles.has_sinks(), "subscribed")
            for topic, m in msgs[300:]:
                node.handle(topic, m)
            _, data = first_message(ws, 1)
            world = SceneUpdate()
            world.ParseFromString(data)
            lm = next(m for t, m in msgs if t == "world")["landmarks"]
            assert world.entities[0].id == "landmarks/true"
            assert np.array_equal([[s.pose.position.x, s.pose.position.y] for s in world.entities[0].spheres], lm)
            _, data = first_message(ws, 2)
            scene = SceneUpdate()
            scene.ParseFromString(data)
            assert scene.entities and all(e.id.startswith("landmark/") for e in scene.entities)
            _, data = first_message(ws, 3)
            cloud = PosesInFrame()
            cloud.ParseFromString(data)
            assert len(cloud.poses) == 5 and cloud.frame_id == "map"
        assert node.failures == 0
    finally:
        node.bridge.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.zenoh
def test_monitor_cli_serves_a_live_run_over_zenoh() -> None:
    from swarmslam.common.bus import Bus

    endpoint, port = f"tcp/127.0.0.1:{_free_port()}", _free_port()
    cmd = [sys.executable, "-m", "swarmslam.common.cli.main", "monitor", "--run", "foxlive", "--listen", endpoint]
    proc = subprocess.Popen(
        [*cmd, "--foxglove", "--foxglove-port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    bus = Bus("foxlive", "tester", connect=[endpoint])
    msgs = recorded()
    try:
        up = {"monitor": False}
        bus.watch_alive(lambda name, alive: up.__setitem__(name, alive))
        deadline = time.monotonic() + 30
        while not up.get("monitor") and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert up.get("monitor"), "the monitor did not come up"
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=TIMEOUT_S, max_queue=None) as ws:
            chans = advertised(ws, {TOPICS["landmarks"]})
            subscribe(ws, chans, [TOPICS["landmarks"]])
            time.sleep(0.3)  # subscriber declarations propagate asynchronously
            seqs: dict[str, int] = {}
            for topic, m in msgs[:400]:
                seqs[topic] = seqs.get(topic, -1) + 1
                bus.publish(topic, messages.encode(topic, {**m, "seq": seqs[topic]}))
            _, data = first_message(ws, 1)
            scene = SceneUpdate()
            scene.ParseFromString(data)
            assert scene.entities[0].id.startswith("landmark/")
            bus.publish("summary", messages.encode("summary", {"seq": 0, "summary": {}}))
            code = proc.wait(timeout=30)
    finally:
        bus.close()
        if proc.poll() is None:
            proc.kill()
    out = proc.stdout.read().decode() if proc.stdout else ""
    assert code == 0, out
    assert f"ws://127.0.0.1:{port}" in out
