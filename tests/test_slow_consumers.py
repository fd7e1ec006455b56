"""Slow consumers: a stalled recorder pauses the pipeline and loses nothing; a stalled monitor
(best-effort, lossy inbox) never holds the filters back."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from swarmslam.common.recording import read_recording
from swarmslam.common.runtime.processes import find_service


def _start(tmp_path, *extra: str) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "swarmslam.common.cli.main",
        "run",
        "--world",
        "small",
        "--loops",
        "1",
        "--particles",
        "10",
        "--out",
        str(tmp_path / "run"),
        "--quiet",
        *extra,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for_data(tmp_path, timeout: float = 90.0) -> None:
    mcap = tmp_path / "run" / "run.mcap"
    deadline = time.monotonic() + timeout
    while not (mcap.exists() and mcap.stat().st_size > 20_000):
        assert time.monotonic() < deadline, "no data recorded"
        time.sleep(0.05)


@pytest.mark.zenoh
def test_stalled_recorder_pauses_the_pipeline_and_loses_nothing(tmp_path):
    p = _start(tmp_path, "--run", "stallrec")
    rec = find_service(p.pid, "recorder", timeout=90)
    _wait_for_data(tmp_path)
    os.kill(rec.pid, signal.SIGSTOP)
    time.sleep(3.0)
    os.kill(rec.pid, signal.SIGCONT)
    text, _ = p.communicate(timeout=180)
    assert p.returncode == 0, text
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["messages_lost"] == 0 and s["steps"] == 1737
    topics = read_recording(tmp_path / "run" / "run.mcap").topics()
    assert topics["control"] == topics["pose"] == 1737 and topics["map"] == 217


@pytest.mark.zenoh
def test_stalled_monitor_never_holds_back_the_filters(tmp_path):
    p = _start(tmp_path, "--run", "stallmon", "--save-rrd", str(tmp_path / "view.rrd"))
    mon = find_service(p.pid, "monitor", timeout=90)
    recorder = find_service(p.pid, "recorder", timeout=90)
    _wait_for_data(tmp_path)
    os.kill(mon.pid, signal.SIGSTOP)
    try:
        # the whole run (recorder included) finishes while the monitor is frozen
        recorder.wait(timeout=120)
    finally:
        os.kill(mon.pid, signal.SIGCONT)
    text, _ = p.communicate(timeout=120)
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["messages_lost"] == 0 and s["steps"] == 1737, text
    assert read_recording(tmp_path / "run" / "run.mcap").topics()["metrics"] == 217
