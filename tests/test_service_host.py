"""The service host (common/cli/service_host.py): imports once, forks each service, reports exits."""

from __future__ import annotations

import json
import os
import pstats
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from swarmslam.common.runtime import host_client
from swarmslam.common.runtime.launcher import SERVICE_ENV
from swarmslam.common.runtime.processes import find_service, service_of

REFERENCE = Path(__file__).resolve().parents[1] / "recordings" / "reference" / "run.mcap"


@pytest.fixture
def host(tmp_path: Path):
    h = host_client.ServiceHost(dict(os.environ, **SERVICE_ENV), tmp_path / "host.log")
    yield h
    h.close()


def test_a_forked_command_runs_logs_and_reports_its_exit_code(host, tmp_path: Path) -> None:
    ok = host.spawn(["info", str(REFERENCE)], tmp_path / "ok.log", False, {})
    bad = host.spawn(["info", str(tmp_path / "missing.mcap")], tmp_path / "bad.log", False, {})
    assert ok.wait(timeout=60) == 0 and bad.wait(timeout=60) == 1
    assert "format      2" in (tmp_path / "ok.log").read_text()
    assert "no such recording" in (tmp_path / "bad.log").read_text()
    assert psutil.Process(host.proc.pid).is_running()  # the host outlives its children


def test_a_killed_child_reads_as_killed_and_looks_like_a_started_service(host, tmp_path: Path) -> None:
    """A child's process title is the command it runs, so tools find it as a service; SIGKILL gives
    -9 as subprocess does; a timeout on wait raises as subprocess does."""
    child = host.spawn(["mapper", "--run", "host-test"], tmp_path / "m.log", False, {})
    deadline = time.monotonic() + 30
    while service_of(psutil.Process(child.pid)) != "mapper":
        assert time.monotonic() < deadline, psutil.Process(child.pid).cmdline()
        time.sleep(0.05)
    assert psutil.Process(child.pid).ppid() == host.proc.pid
    assert find_service(os.getpid(), "mapper", timeout=5).pid == child.pid
    with pytest.raises(subprocess.TimeoutExpired):
        child.wait(timeout=0.2)
    child.kill()
    assert child.wait(timeout=30) == -signal.SIGKILL and child.poll() == -signal.SIGKILL


def test_closing_the_host_ends_what_it_started(tmp_path: Path) -> None:
    h = host_client.ServiceHost(dict(os.environ, **SERVICE_ENV), tmp_path / "host.log")
    child = h.spawn(["mapper", "--run", "host-test"], tmp_path / "m.log", False, {})
    h.close()
    assert h.proc.returncode == 0
    deadline = time.monotonic() + 10
    while psutil.pid_exists(child.pid) and psutil.Process(child.pid).status() != psutil.STATUS_ZOMBIE:
        assert time.monotonic() < deadline, "the host's child outlived it"
        time.sleep(0.05)


def test_a_run_forks_its_services_from_one_host(tmp_path: Path) -> None:
    """... and reports each one's CPU time in the summary; with SWARMSLAM_PROFILE_DIR each service
    leaves its cProfile statistics there."""
    out, profiles = tmp_path / "run", tmp_path / "profiles"
    cmd = [sys.executable, "-m", "swarmslam.common.cli.main", "run", "--world", "small", "--loops", "1"]
    env = dict(os.environ, SWARMSLAM_PROFILE_DIR=str(profiles))
    p = subprocess.Popen(
        [*cmd, "--particles", "5", "--rate", "4", "--out", str(out), "--quiet", "--run", "host"], env=env
    )
    try:
        parents = {
            find_service(p.pid, s, timeout=120).ppid()
            for s in ("sim", "pose_filter", "mapper", "evaluator", "recorder")
        }
        assert len(parents) == 1 and parents != {p.pid}
        assert "service_host" in " ".join(psutil.Process(parents.pop()).cmdline())
    finally:
        assert p.wait(timeout=240) == 0
    summary = json.loads((out / "summary.json").read_text())
    services = {"sim", "pose_filter", "mapper", "evaluator", "recorder"}
    assert set(summary["cpu_s"]) == services
    assert all(0.0 < v < 240.0 for v in summary["cpu_s"].values()), summary["cpu_s"]
    written = sorted(profiles.glob("*.prof"))
    assert {f.name.rsplit("-", 1)[0] for f in written} == {"sim", "pose-filter", "mapper", "evaluator", "record"}
    for f in written:
        assert pstats.Stats(str(f)).total_tt > 0.0


def test_a_killed_host_takes_its_services_with_it(tmp_path: Path) -> None:
    """No service outlives its host: the kernel kills them (PR_SET_PDEATHSIG), and the launcher's
    handles read them as killed, so a run whose host dies fails instead of leaving orphans."""
    h = host_client.ServiceHost(dict(os.environ, **SERVICE_ENV), tmp_path / "host.log")
    child = h.spawn(["mapper", "--run", "host-test"], tmp_path / "m.log", False, {})
    os.kill(h.proc.pid, signal.SIGKILL)
    assert child.wait(timeout=30) == -signal.SIGKILL
    assert not psutil.pid_exists(child.pid) or psutil.Process(child.pid).status() == psutil.STATUS_ZOMBIE
    h.close()
