"""Faults over the real bus: a best-effort monitor killed or frozen mid-run changes nothing, a frozen
recorder pauses the simulator (back-pressure that engages) and loses nothing, and a dead simulator,
evaluator or recorder stops the run naming it. The fault matrix with every service and longer runs
is ``benchmarks/fault_matrix.py`` (docs/operations.md, "Faults").

Every fault lands mid-run, and the test checks that it did: the recording already holds data and
the simulator process is still running when the signal is sent.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from swarmslam.common import codec, messages
from swarmslam.common.intervals import steps_in
from swarmslam.common.messages import OUTPUT_TOPICS
from swarmslam.common.recording import read_recording
from swarmslam.common.runtime.processes import find_service
from swarmslam.common.tools.offline import run_offline
from tests.conftest import short_config
from tests.waiting import wait_for_data

pytestmark = pytest.mark.zenoh

SEED = 7
PARTICLES = 10
LEASE_S = 10.0  # Zenoh's default lease, which a freeze must outlast to be declared dead
TEARDOWN_S = 10.0  # Zenoh closes an expired TCP link with a 10 s SO_LINGER, blocking one of its threads
SMALL_BUFFERS = ["--zenoh", "transport/link/tcp/so_sndbuf=16384", "--zenoh", "transport/link/tcp/so_rcvbuf=16384"]


STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_run_outlives_its_test():
    """A test that fails half-way must not leave its run (launcher and services) loading the machine
    and the loopback for the tests after it."""
    yield
    while STARTED:
        p = STARTED.pop()
        if p.poll() is None:
            try:
                procs = [*psutil.Process(p.pid).children(recursive=True), psutil.Process(p.pid)]
            except psutil.NoSuchProcess:
                procs = []
            for q in procs:
                with contextlib.suppress(psutil.Error):
                    q.kill()
            p.wait(timeout=30)


def start(out: Path, loops: int, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "swarmslam.common.cli.main", "run", "--world", "small", "--loops", str(loops)]
    cmd += ["--particles", str(PARTICLES), "--seed", str(SEED), "--out", str(out), "--quiet", "--run", out.name]
    p = subprocess.Popen([*cmd, *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    STARTED.append(p)
    return p


def mid_run(p: subprocess.Popen, out: Path, size: int = 60_000) -> psutil.Process:
    """Wait until the run is under way (data recorded); return the simulator, checked still running."""
    sim = find_service(p.pid, "sim", timeout=90)
    wait_for_data(out, size, timeout=90)
    assert sim.is_running() and sim.status() != psutil.STATUS_ZOMBIE, "the run ended before the fault"
    return sim


def finish(p: subprocess.Popen, timeout: float = 180) -> str:
    try:
        text, _ = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
    return text


def offline_outputs(loops: int) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    cfg = short_config("small", "fastslam1", particles=PARTICLES, seed=SEED, loops=loops)
    run_offline(cfg, sink=lambda s, t, m: out.setdefault(t, []).append(codec.pack(m)))
    return out


def assert_complete_and_identical(out: Path, text: str, loops: int) -> dict:
    """The run exited 0 with nothing lost, and every output message equals the offline engine's."""
    s = json.loads((out / "summary.json").read_text())
    assert s["messages_lost"] == 0 and not s["failed_services"], text
    rec = read_recording(out / "run.mcap")
    assert rec.complete
    ref = offline_outputs(loops)
    for t in OUTPUT_TOPICS:
        assert [m.data for m in rec.by_topic(t)] == ref.get(t, []), t
    return s


def test_killed_monitor_changes_no_output_byte(tmp_path):
    """At --rate max the simulator waits at its window all the time: a lost monitor must not count."""
    out = tmp_path / "killmon"
    p = start(out, 2, "--save-rrd", str(tmp_path / "view.rrd"))
    mon = find_service(p.pid, "monitor", timeout=90)
    mid_run(p, out)
    os.kill(mon.pid, signal.SIGKILL)
    text = finish(p)
    assert p.returncode == 0, text
    assert_complete_and_identical(out, text, 2)


def test_monitor_frozen_past_the_lease_changes_no_output_byte(tmp_path):
    """SIGSTOP the monitor for 20 s, past Zenoh's default lease and the 10 s its link's teardown
    may block, while the run goes on (paced), with socket buffers too small to hold the freeze's
    data: a monitor on the lossless keys would hold the simulator back at once and be declared dead
    at the lease; one announcing the default lease is torn down at it, and the teardown held the
    simulator (and in 4 of 5 trials failed the run). On the DROP copies, with the best-effort
    lease, the simulator is never held, the run neither waits for the monitor nor stops, and every
    output byte stands."""
    out = tmp_path / "stopmon"
    loops = 4  # paced at 4x real time: 175 s of driving take 44 s, past the freeze on any machine
    p = start(out, loops, *SMALL_BUFFERS, "--rate", "4", "--save-rrd", str(tmp_path / "view.rrd"))
    mon = find_service(p.pid, "monitor", timeout=90)
    sim = mid_run(p, out)
    os.kill(mon.pid, signal.SIGSTOP)
    try:
        time.sleep(LEASE_S + TEARDOWN_S)  # the fault itself: a freeze of a fixed length, past the lease
        assert sim.is_running(), "the run ended before the lease expired: the test proves nothing"
    finally:
        os.kill(mon.pid, signal.SIGCONT)
    text = finish(p)
    assert p.returncode == 0, text
    s = assert_complete_and_identical(out, text, loops)
    assert s["source_stalls"]["longest_s"] < 1.0, s["source_stalls"]


def test_frozen_recorder_pauses_the_simulator_and_loses_nothing(tmp_path):
    """With small socket buffers the recorder's queues fill within a second of its freeze: the
    simulator is held (its longest stall counted) for most of the freeze, then everything drains."""
    out = tmp_path / "stoprec"
    p = start(out, 3, *SMALL_BUFFERS)
    rec = find_service(p.pid, "recorder", timeout=90)
    sim = mid_run(p, out)
    os.kill(rec.pid, signal.SIGSTOP)
    freeze = 4.0  # below the 10 s lease: a pause, not a failure
    try:
        cpu0 = sim.cpu_times().user
        time.sleep(freeze)
        assert sim.is_running(), "the simulator finished during the freeze: back-pressure did not engage"
        held_cpu = sim.cpu_times().user - cpu0
    finally:
        os.kill(rec.pid, signal.SIGCONT)
    text = finish(p)
    assert p.returncode == 0, text
    s = json.loads((out / "summary.json").read_text())
    assert s["messages_lost"] == 0, text
    assert s["source_stalls"]["longest_s"] > 0.5 * freeze, s["source_stalls"]
    assert held_cpu < 0.5, f"the simulator computed for {held_cpu:.2f} s of the {freeze} s freeze"
    topics = read_recording(out / "run.mcap").topics()
    assert topics["control"] == topics["pose"] == s["scans"] + 1 and topics["metrics"] == s["scans"] > 3 * 200


@pytest.mark.parametrize("service", ["sim", "evaluator", "recorder"])
def test_a_killed_service_stops_the_run_and_is_named(tmp_path, service):
    out = tmp_path / f"kill-{service}"
    p = start(out, 2, "--rate", "8")
    target = find_service(p.pid, service, timeout=90)
    mid_run(p, out)
    os.kill(target.pid, signal.SIGKILL)
    t_kill = time.monotonic()
    text = finish(p, timeout=60)
    stopped = time.monotonic() - t_kill
    assert p.returncode != 0, text
    assert f"run failed: {service} " in text, text
    assert stopped < 10.0, f"took {stopped:.1f} s to stop"
    s = json.loads((out / "summary.json").read_text())
    assert s["failed_services"] == [service]
    rec = read_recording(out / "run.mcap", warn=False)  # salvaged up to the kill if the recorder died
    assert sum(steps_in(messages.decode("control", m.data)) for m in rec.by_topic("control")) > 100


@pytest.mark.parametrize("case", ["world", "config"])
def test_a_bad_argument_fails_before_anything_starts(tmp_path, case):
    from swarmslam.common.config import RunConfig

    out = tmp_path / "never"
    if case == "world":
        args = ["--world", "missing.json"]
        message = "world file 'missing.json' not found: give a .mat or .json path, or one of default, small"
    else:  # a --config file the options never see: its filter settings are checked all the same
        cfg = RunConfig().to_dict()
        cfg["filter"]["sampler"] = "bogus"
        (tmp_path / "bad.json").write_text(json.dumps(cfg))
        args, message = ["--config", str(tmp_path / "bad.json")], "unknown sampler 'bogus'"
    t0 = time.monotonic()
    bad = subprocess.run(
        [sys.executable, "-m", "swarmslam.common.cli.main", "run", *args, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode in (1, 2)
    assert message in bad.stderr, bad.stderr
    assert not out.exists(), "a refused run must leave no folder"
    assert time.monotonic() - t0 < 30, "refused only after services started"
