"""End to end: the offline engine, and the full multi-process pipeline over Zenoh on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from swarmslam.common import codec
from swarmslam.common.messages import OUTPUT_TOPICS
from swarmslam.common.recording import read_recording
from swarmslam.common.runtime.processes import find_service
from swarmslam.common.tools.offline import run_offline
from tests.conftest import short_config
from tests.waiting import wait_for_data


def outputs(cfg) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    run_offline(cfg, sink=lambda s, t, m: out.setdefault(t, []).append(codec.pack(m)))
    return out


def test_offline_run_is_deterministic_and_accurate(small_world):
    cfg = short_config(small_world, "fastslam1", particles=10, seed=4)
    a, b = outputs(cfg), outputs(cfg)
    assert a == b
    s = run_offline(cfg)
    assert s["steps"] == 1737 and s["scans"] == 217
    assert s["rmse_position_m"] < 3.0, s
    assert s["landmarks_mapped"] == 9


@pytest.mark.parametrize("variant", ["fastslam1", "fastslam2"])
def test_known_map_localisation_is_accurate(small_world, variant):
    s = run_offline(short_config(small_world, variant, particles=20, seed=5, known_map=True))
    assert s["rmse_position_m"] < 0.5, s
    assert s["map_rmse_m"] < 1e-3


def swarmslam(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "swarmslam.common.cli.main", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


@pytest.mark.zenoh
def test_multiprocess_run_over_zenoh_matches_offline(small_world, tmp_path):
    out = tmp_path / "run"
    p = swarmslam(
        "run",
        "--world",
        str(small_world),
        "--loops",
        "1",
        "--particles",
        "10",
        "--seed",
        "4",
        "--out",
        str(out),
        "--quiet",
        "--run",
        "ztest",
    )
    text, _ = p.communicate(timeout=240)
    assert p.returncode == 0, text
    s = json.loads((out / "summary.json").read_text())
    assert s["messages_lost"] == 0 and s["messages_rejected"] == 0
    assert s["rmse_position_m"] < 3.0 and s["steps"] == 1737
    rec = read_recording(out / "run.mcap")
    assert rec.complete
    topics = rec.topics()
    for t in ("world", "control", "truth", "scan", "end", *OUTPUT_TOPICS):
        assert topics.get(t, 0) > 0 or t == "map_final", t  # map_final: unknown association only
    assert (
        topics["control"] == topics["truth"] == topics["pose"] == 218
    )  # 1,737 steps in 217 scans' intervals and one more
    assert topics["scan"] == topics["particles"] == topics["map"] == topics["map_prior"] == topics["metrics"] == 217
    # every output message equals the offline engine's, byte for byte
    cfg = short_config(small_world, "fastslam1", particles=10, seed=4)
    off = outputs(cfg)
    for t in OUTPUT_TOPICS:
        assert [m.data for m in rec.by_topic(t)] == off.get(t, []), t


@pytest.mark.zenoh
def test_killed_mapper_stops_the_run_and_is_named(tmp_path):
    out = tmp_path / "run"
    p = swarmslam("run", "--rate", "4", "--particles", "10", "--out", str(out), "--quiet", "--run", "ktest")
    try:
        mapper = find_service(p.pid, "mapper")
        wait_for_data(out, 150_000)  # mid-run, whatever the start-up took on a loaded machine
        os.kill(mapper.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        text, _ = p.communicate(timeout=30)
        stopped = time.monotonic() - t_kill
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode != 0
    assert "mapper" in text and "failed" in text, text
    assert stopped < 2.0, f"took {stopped:.2f} s to stop"
    rec = read_recording(out / "run.mcap")
    assert rec.topics().get("map", 0) > 5  # readable up to the kill


@pytest.mark.zenoh
def test_replay_on_the_bus_reproduces_every_output(small_world, tmp_path):
    from swarmslam.common.tools.replay import diff_recordings

    run = tmp_path / "run"
    p = swarmslam(
        "run",
        "--world",
        str(small_world),
        "--loops",
        "1",
        "--particles",
        "8",
        "--seed",
        "6",
        "--out",
        str(run),
        "--quiet",
        "--run",
        "rtest",
    )
    text, _ = p.communicate(timeout=240)
    assert p.returncode == 0, text
    rep = tmp_path / "replay"
    p = swarmslam("replay", str(run / "run.mcap"), "--out", str(rep), "--quiet")
    text, _ = p.communicate(timeout=240)
    assert p.returncode == 0, text
    s = json.loads((rep / "summary.json").read_text())
    assert s["messages_lost"] == 0
    assert diff_recordings(run / "run.mcap", rep / "run.mcap").identical


def test_the_last_error_line_of_a_service_log(tmp_path):
    from swarmslam.common.runtime.launcher import last_error_line

    log = tmp_path / "sim.log"
    log.write_text(
        "2026-01-01 00:00:00,000 swarmslam.service INFO sim ready\n"
        "Traceback (most recent call last):\n"
        '  File "x.py", line 1, in <module>\n'
        "ValueError: scenario 'x': set both sigma_displacement and sigma_turn_deg, or neither\n"
    )
    assert (
        last_error_line(log) == "ValueError: scenario 'x': set both sigma_displacement and sigma_turn_deg, or neither"
    )
    log.write_text(
        "2026-01-01 00:00:00,000 swarmslam.service ERROR mapper: lost messages: {'scan': 2}\n"
        "2026-01-01 00:00:00,100 swarmslam.service INFO mapper: signal 15, stopping\n"
    )
    assert last_error_line(log).endswith("ERROR mapper: lost messages: {'scan': 2}")
    log.write_text("swarmslam sim: error: world file 'w.json' not found: give a .mat or .json path\n")
    assert "world file 'w.json' not found" in last_error_line(log)
    log.write_text("2026-01-01 00:00:00,000 swarmslam.service INFO all well\n")
    assert last_error_line(log) is None and last_error_line(tmp_path / "absent.log") is None
