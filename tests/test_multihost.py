"""Several hosts: each service in its own network namespace, joined through ``swarmslam router``.

The test builds its own private network inside the sandbox (namespaces, veth pairs and a bridge
in the router's namespace, addresses 10.203.0.0/24 that exist only there) and removes it after.
Skipped where network namespaces cannot be created (not root, no iproute2).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid

import pytest

from swarmslam.common import codec
from swarmslam.common.messages import OUTPUT_TOPICS
from swarmslam.common.recording import read_recording
from swarmslam.common.tools.offline import run_offline
from tests.conftest import short_config
from tests.waiting import wait_for_data

HOSTS = {"sim": 2, "pose_filter": 3, "mapper": 4, "evaluator": 5, "recorder": 6}
ROUTER = "10.203.0.1"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def network():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    tag = uuid.uuid4().hex[:5]
    names = {h: f"ss{tag}{h[:3]}" for h in ["router", *HOSTS]}
    try:
        _ip("netns", "add", names["router"])
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"cannot create network namespaces here: {exc.stderr.decode().strip()}")
    try:
        r = names["router"]
        _ip("-n", r, "link", "set", "lo", "up")
        _ip("-n", r, "link", "add", "br0", "type", "bridge")
        _ip("-n", r, "addr", "add", f"{ROUTER}/24", "dev", "br0")
        _ip("-n", r, "link", "set", "br0", "up")
        for host, octet in HOSTS.items():
            ns = names[host]
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("link", "add", f"h{tag}{octet}", "type", "veth", "peer", "name", f"r{tag}{octet}")
            _ip("link", "set", f"h{tag}{octet}", "netns", ns)
            _ip("link", "set", f"r{tag}{octet}", "netns", r)
            _ip("-n", ns, "link", "set", f"h{tag}{octet}", "name", "eth0")
            _ip("-n", ns, "addr", "add", f"10.203.0.{octet}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", r, "link", "set", f"r{tag}{octet}", "master", "br0")
            _ip("-n", r, "link", "set", f"r{tag}{octet}", "up")
        yield names, tag
    finally:
        for ns in names.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _start(ns: str, *argv: str, log) -> subprocess.Popen:
    cmd = ["ip", "netns", "exec", ns, sys.executable, "-m", "swarmslam.common.cli.main", *argv]
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)


def _launch(names, tmp_path, cfg, rate: str):
    cfg_file = tmp_path / "config.json"
    cfg_file.write_text(json.dumps(cfg.to_dict()))
    common = ["--mode", "client", "--connect", f"tcp/{ROUTER}:7447", "--config", str(cfg_file), "--lease-ms", "1000"]
    procs = {}
    logs = {h: open(tmp_path / f"{h}.log", "wb") for h in ["router", *HOSTS]}  # noqa: SIM115
    procs["router"] = _start(
        names["router"], "router", "--listen", f"tcp/{ROUTER}:7447", "--lease-ms", "1000", log=logs["router"]
    )
    time.sleep(1.0)
    procs["recorder"] = _start(
        names["recorder"], "record", *common, "--file", str(tmp_path / "run.mcap"), log=logs["recorder"]
    )
    for host, cmd in (("evaluator", "evaluator"), ("mapper", "mapper"), ("pose_filter", "pose-filter")):
        procs[host] = _start(names[host], cmd, *common, log=logs[host])
    procs["sim"] = _start(names["sim"], "sim", *common, "--rate", rate, log=logs["sim"])
    return procs, logs


def _stop(procs, logs):
    for p in procs.values():
        if p.poll() is None:
            p.terminate()
    for p in procs.values():
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
    for f in logs.values():
        f.close()


@pytest.mark.zenoh
def test_pipeline_across_hosts_matches_single_host(network, tmp_path):
    names, _ = network
    cfg = short_config("small", "fastslam1", particles=8, seed=11)
    procs, logs = _launch(names, tmp_path, cfg, "max")
    try:
        for host in HOSTS:
            assert procs[host].wait(timeout=180) == 0, (tmp_path / f"{host}.log").read_text()
    finally:
        _stop(procs, logs)
    rec = read_recording(tmp_path / "run.mcap")
    off: dict[str, list[bytes]] = {}
    run_offline(cfg, sink=lambda s, t, m: off.setdefault(t, []).append(codec.pack(m)))
    for t in OUTPUT_TOPICS:
        assert [m.data for m in rec.by_topic(t)] == off.get(t, []), t


@pytest.mark.zenoh
def test_cut_link_is_detected_and_reported(network, tmp_path):
    names, tag = network
    cfg = short_config("small", "fastslam1", particles=8, seed=12)
    procs, logs = _launch(names, tmp_path, cfg, "3")
    try:
        wait_for_data(tmp_path, 30_000, timeout=120)  # mid-run, however long the start-up took
        print(f"cut at {(tmp_path / 'run.mcap').stat().st_size} bytes")
        assert procs["sim"].poll() is None, (tmp_path / "sim.log").read_text()
        _ip("-n", names["router"], "link", "set", f"r{tag}{HOSTS['mapper']}", "down")
        t_cut = time.monotonic()
        rc = procs["sim"].wait(timeout=30)
        detected = time.monotonic() - t_cut
    finally:
        _stop(procs, logs)
    text = (tmp_path / "sim.log").read_text()
    assert rc != 0 and "mapper" in text, text
    print(f"cut link detected after {detected:.2f} s")
    assert detected < 5.0, f"detected after {detected:.1f} s"
