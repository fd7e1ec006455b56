"""A fresh install's first run: the kernels compile once, before the services start, and say so;
services started by hand are waited for while they load, past the source's readiness timeout."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest

from swarmslam.common.bus import Bus
from swarmslam.common.config import RunConfig
from swarmslam.common.runtime import compile_cache
from swarmslam.common.runtime.launcher import free_port
from tests.conftest import short_config
from tests.waiting import wait_until

pytestmark = pytest.mark.zenoh


def cli(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "swarmslam.common.cli.main", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )


def test_the_first_run_with_an_empty_cache_compiles_once_and_succeeds(tmp_path, monkeypatch):
    """With an empty NUMBA_CACHE_DIR the run compiles in one child first, saying so, then runs; the
    stamp then says the configuration is compiled, so the next run compiles nothing."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    args = ["run", "--world", "small", "--loops", "1", "--particles", "5"]
    p = cli(*args, "--out", str(tmp_path / "first"), env=env)
    text, _ = p.communicate(timeout=600)
    assert p.returncode == 0, text
    assert "compiling kernels for fastslam1" in text and "compiled " in text, text
    s = json.loads((tmp_path / "first" / "summary.json").read_text())
    assert s["messages_lost"] == 0 and not s["failed_services"]
    stamps = list((tmp_path / "cache").glob("swarmslam-compiled-*.json"))
    assert len(stamps) == 1, "the compile left its stamp in the cache"
    assert list((tmp_path / "cache").rglob("*kernels*.nbi")), "numba cached the kernels there"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    cfg = RunConfig.from_dict(json.loads((tmp_path / "first" / "config.json").read_text()))
    assert compile_cache.is_compiled(cfg) and compile_cache.ensure_compiled(cfg) == 0.0


def test_run_says_it_compiles(tmp_path, monkeypatch, capsys):
    """Not --quiet, the first run names what it does and how long it took."""
    from swarmslam.common.runtime import pipeline

    calls = []
    monkeypatch.setattr(compile_cache, "is_compiled", lambda cfg: False)
    monkeypatch.setattr(compile_cache, "ensure_compiled", lambda cfg, report: calls.append(report("ekf_update")) or 3.0)
    assert pipeline.compile_first(RunConfig(), progress=True) == 3.0
    err = capsys.readouterr().err
    assert "compiling kernels for fastslam1 (once per install" in err and "compiled 1 kernels in 3 s" in err
    monkeypatch.setattr(compile_cache, "is_compiled", lambda cfg: True)
    assert pipeline.compile_first(RunConfig(), progress=True) == 0.0


def test_stamp_depends_on_what_selects_kernels():
    a = RunConfig()
    b = RunConfig.from_dict({**a.to_dict(), "filter": {**a.to_dict()["filter"], "variant": "fastslam2"}})
    c = RunConfig.from_dict({**a.to_dict(), "seed": 99})
    assert compile_cache.stamp_path(a) != compile_cache.stamp_path(b)
    assert compile_cache.stamp_path(a) == compile_cache.stamp_path(c)


def test_a_starting_service_is_waited_for_past_the_readiness_timeout(tmp_path):
    """Services started by hand take over a second to import and load their kernels; the simulator
    with a 0.5 s readiness timeout waits for them because they hold their ``starting`` tokens."""
    cfg = short_config("small", "fastslam1", particles=5, seed=3, loops=1)
    cfg_file = tmp_path / "config.json"
    cfg_file.write_text(json.dumps(cfg.to_dict()))
    ep = f"tcp/127.0.0.1:{free_port()}"
    common = ["--config", str(cfg_file), "--connect", ep]
    watcher = Bus(cfg.run_id, "test", listen=[ep])
    seen: set[str] = set()
    lock = threading.Lock()

    def on_starting(name: str, up: bool) -> None:
        with lock:
            if up:
                seen.add(name)

    watcher.watch_alive(on_starting, kind="starting")
    procs = [cli(cmd, *common) for cmd in ("pose-filter", "mapper", "evaluator")]
    procs.append(cli("record", *common, "--file", str(tmp_path / "run.mcap")))
    try:
        wait_until(lambda: {"pose_filter", "mapper", "evaluator"} <= seen, 60, "the starting tokens")
        alive = watcher.alive_services(timeout=2)
        assert not {"pose_filter", "mapper"} & alive, "ready already: the test would prove nothing"
        sim = cli("sim", *common, "--rate", "max", "--ready-timeout", "0.5")
        text, _ = sim.communicate(timeout=180)
        assert sim.returncode == 0, text
        for p in procs:
            assert p.wait(timeout=60) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        watcher.close()
