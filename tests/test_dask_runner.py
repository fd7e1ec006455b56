"""The experiment on Dask: the same rows as in one process, worker deaths cost nothing, a run that
keeps killing its worker is recorded as failed, and a run's key ignores where the world file lies.

One LocalCluster of 2 single-threaded workers (allowed-failures 1) serves the module, reached by
its address as ``--scheduler`` would; the fault tests wrap the run function so that the worker
process running a chosen run kills itself (SIGKILL or a hard exit) mid-suite.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import os
import shutil
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cloudpickle
import pytest

from swarmslam.common.studies import dask_runner as D
from swarmslam.common.studies import experiment as E

cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import the tests folder

SPECS = E.make_specs(["bailey"], ["fastslam1", "fastslam2"], [5], runs=2, seed0=1)
VOLATILE = {"wall_s", "cpu_s", "host", "traceback", "git_revision"}  # git: others commit meanwhile


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    with D.dask_client(None, 2, allowed_failures=1) as client:
        yield client.scheduler.address


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    """The suite's records run in this process, from the world's file, as before Dask."""
    out = tmp_path_factory.mktemp("ref")
    recs = {}
    for spec in SPECS:
        cfg = E.run_config(spec, "small", 1)
        key = E.run_key(spec, cfg)
        rec, _ = E.compute_run(key, dataclasses.asdict(spec), E.run_config(spec, "small", 1, key).to_dict())
        recs[key] = rec
    assert len(recs) == len(SPECS) and not any(r["error"] for r in recs.values())
    del out
    return recs


def _stable(rec: dict[str, Any]) -> dict[str, Any]:
    """A record as stored (through JSON), without what differs from run to run."""
    return {k: v for k, v in json.loads(json.dumps(rec)).items() if k not in VOLATILE and k != "world_name"}


def _stored(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / E.RUNS_DIR).glob("*.json"))]


def test_dask_gives_the_same_rows_as_one_process(tmp_path: Path, scheduler: str, reference: dict) -> None:
    res = E.run_experiment(SPECS, tmp_path, world="small", loops=1, scheduler=scheduler, progress=False)
    assert (res.ran, res.failed) == (len(SPECS), 0), res.failures
    stored = _stored(tmp_path)
    assert {r["key"] for r in stored} == set(reference)
    for rec in stored:
        assert _stable(rec) == _stable(reference[rec["key"]])
        assert E.load_trace(tmp_path, rec["key"]) is not None
    meta = json.loads((tmp_path / E.EXPERIMENT_FILE).read_text())
    assert meta["invocations"][-1]["scheduler"] == scheduler


def test_workers_are_single_threaded(scheduler: str) -> None:
    from distributed import Client

    with Client(scheduler) as client:
        env = client.run(lambda: (os.environ.get("OMP_NUM_THREADS"), os.environ.get("OPENBLAS_NUM_THREADS")))
        threads = client.nthreads()
    assert set(env.values()) == {("1", "1")} and set(threads.values()) == {1} and len(threads) == 2


def _killing_compute(marker: str, victim: str, how: str, key: str, *args: Any) -> Any:
    """compute_run, except that the worker running ``victim`` dies: once (``once``) or every time."""
    if key == victim:
        if how == "always":
            os._exit(3)
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # only the first attempt dies
        except FileExistsError:
            pass
        else:
            os.close(fd)
            os.kill(os.getpid(), signal.SIGKILL)
    return E.compute_run(key, *args)


def test_a_worker_killed_mid_suite_loses_and_duplicates_nothing(
    tmp_path: Path, scheduler: str, reference: dict
) -> None:
    victim = sorted(reference)[2]
    marker = tmp_path / "killed"
    compute = functools.partial(_killing_compute, str(marker), victim, "once")
    out = tmp_path / "exp"
    res = E.run_experiment(SPECS, out, world="small", loops=1, scheduler=scheduler, progress=False, compute=compute)
    assert marker.exists(), "the victim's worker was never killed"
    assert (res.ran, res.failed) == (len(SPECS), 0), res.failures
    stored = _stored(out)
    assert sorted(r["key"] for r in stored) == sorted(reference)  # one record per run: none lost, none twice
    for rec in stored:
        assert _stable(rec) == _stable(reference[rec["key"]])
    with open(out / E.RESULTS_CSV) as fh:
        keys = [row["key"] for row in csv.DictReader(fh)]
    assert sorted(keys) == sorted(reference)
    assert len(list((out / E.TRACES_DIR).glob("*.npz"))) == len(SPECS)
    assert not list((out / E.RUNS_DIR).glob("*.tmp"))


def test_a_run_that_always_kills_its_worker_is_recorded_failed(tmp_path: Path, scheduler: str, reference: dict) -> None:
    victim = sorted(reference)[0]
    compute = functools.partial(_killing_compute, str(tmp_path / "unused"), victim, "always")
    specs = SPECS[:2]
    res = E.run_experiment(
        specs, tmp_path, world="small", loops=1, scheduler=scheduler, progress=False, compute=compute
    )
    assert res.ran == 2 and res.failed == 1
    (key, error) = res.failures[0]
    assert key == victim and "killed its worker" in error and "2 workers died" in error
    rows = {r["key"]: r for r in E.load_rows(tmp_path)}
    assert not rows[victim]["ok"] and rows[victim]["rmse_position_m"] is None
    assert all(r["ok"] for k, r in rows.items() if k != victim)
    # the next invocation retries the failed run (here it dies again) and keeps the finished one
    again = E.run_experiment(
        specs, tmp_path, world="small", loops=1, scheduler=scheduler, progress=False, compute=compute
    )
    assert (again.ran, again.skipped, again.failed) == (1, 1, 1)


def test_the_key_ignores_where_the_world_file_lies(tmp_path: Path) -> None:
    from swarmslam.common.world import load_world

    small = load_world("small")
    text = json.dumps({"landmarks": small.landmarks.tolist(), "waypoints": small.waypoints.tolist()})
    a, b = tmp_path / "a" / "one.json", tmp_path / "b" / "deep" / "other-name.json"
    for p in (a, b):
        p.parent.mkdir(parents=True)
        p.write_text(text)
    sa, sb = E.world_source(str(a)), E.world_source(str(b))
    assert sa.ident == sb.ident and sa.ident.startswith("sha256:") and str(tmp_path) not in sa.ident
    spec = SPECS[0]
    ka, kb = E.run_key(spec, E.run_config(spec, sa.ident, 1)), E.run_key(spec, E.run_config(spec, sb.ident, 1))
    assert ka == kb
    cfg = E.run_config(spec, sa.ident, 1, ka).to_dict()
    assert str(tmp_path) not in json.dumps(cfg)
    # a worker needs no file: the task carries the content; moved away, the run still gives the same result
    payload = sa.payload()
    shutil.rmtree(tmp_path / "a")
    rec, trace = E.compute_run(ka, dataclasses.asdict(spec), cfg, payload)
    ref, _ = E.compute_run(ka, dataclasses.asdict(spec), E.run_config(spec, "small", 1, ka).to_dict())
    assert rec["error"] is None and trace is not None
    assert rec["metrics"] == ref["metrics"]  # the world's content, not its source, decides
    # another content is another world
    moved = json.loads(text)
    moved["landmarks"][0][0] += 0.001
    b.write_text(json.dumps(moved))
    assert E.world_source(str(b)).ident != sa.ident


def test_an_unreachable_scheduler_says_what_to_do() -> None:
    with pytest.raises(ConnectionError, match="dask scheduler"), D.dask_client("tcp://127.0.0.1:9", 1, timeout_s=2):
        pass


def test_the_dask_compose_file_runs_an_experiment_on_its_workers() -> None:
    import yaml

    from swarmslam.common.cli.main import build_parser

    compose = yaml.safe_load((Path(__file__).resolve().parents[1] / "docker" / "compose.dask.yaml").read_text())
    svc = compose["services"]
    assert svc["dask-scheduler"]["entrypoint"] == ["dask", "scheduler"]
    assert svc["dask-worker"]["entrypoint"] == ["dask", "worker"]
    worker = svc["dask-worker"]["command"]
    assert worker[0] == "tcp://dask-scheduler:8786" and worker[worker.index("--nthreads") + 1] == "1"
    args = build_parser().parse_args(svc["experiment"]["command"])
    assert args.command == "experiment" and args.scheduler == "tcp://dask-scheduler:8786"
