"""The experiment's runs on Dask distributed: a LocalCluster of its own, or a scheduler's cluster.

:func:`run_tasks` submits one task per run and yields each run's result in the submitting process,
which alone writes the files (so a run retried after a worker died is still stored once). A task
is self-contained: the run's configuration and the world's content travel inside it, so a worker
needs the installed package and nothing of the submitting machine's files.

Worker deaths: with one thread per worker and a worker saturation of 1, a worker holds one run at
a time, so when it dies (killed, out of memory, a crash in native code) the scheduler counts that
death against that run alone and gives the run to another worker. A run that has killed
``allowed_failures`` + 1 workers raises ``KilledWorker``: it is recorded as failed with that
reason, and the other runs go on. ``retries`` re-runs a task that raised (the run's own errors are
caught inside it and recorded as its result, so this covers only failures around the run).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"
DEFAULT_RETRIES = 1
DEFAULT_ALLOWED_FAILURES = 2
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}


def machine_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, else the CPU count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def scheduler_address(given: str | None) -> str | None:
    """The scheduler to use: ``given``, else ``$DASK_SCHEDULER_ADDRESS``, else None (a LocalCluster)."""
    return given or os.environ.get(SCHEDULER_ENV) or None


@contextlib.contextmanager
def dask_client(
    scheduler: str | None, workers: int, allowed_failures: int = DEFAULT_ALLOWED_FAILURES, timeout_s: float = 20.0
) -> Iterator[Any]:
    """A ``distributed.Client``: to ``scheduler`` if given, else to a LocalCluster started here.

    The LocalCluster has ``workers`` worker processes of one thread each, single-threaded BLAS and
    OpenMP, no dashboard, errors-only logs, and ``allowed_failures`` worker deaths per task. A
    remote scheduler's own configuration decides the latter (``distributed.scheduler.allowed-failures``);
    connecting to it gives up after ``timeout_s``.
    """
    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{timeout_s}s")
        except (OSError, TimeoutError) as exc:
            raise ConnectionError(
                f"cannot reach the Dask scheduler at {scheduler} ({exc}): start one with 'dask scheduler' and "
                f"workers with 'dask worker {scheduler} --nthreads 1', or drop --scheduler (and unset "
                f"{SCHEDULER_ENV}) to run on a local cluster"
            ) from exc
        with client:
            yield client
        return
    settings = {
        "distributed.scheduler.allowed-failures": int(allowed_failures),
        "distributed.scheduler.worker-saturation": 1.0,  # one run per worker: a death blames that run only
        "distributed.nanny.pre-spawn-environ": {**THREAD_ENV, "MALLOC_TRIM_THRESHOLD_": 65536},
    }
    log = logging.getLogger("distributed")
    level = log.level
    log.setLevel(logging.ERROR)  # the scheduler and nannies run in this process: keep the progress bar clean
    with dask.config.set(settings):
        cluster = LocalCluster(
            n_workers=int(workers),
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
            env=dict(THREAD_ENV),
        )
        try:
            with Client(cluster) as client:
                yield client
        finally:
            log.setLevel(logging.CRITICAL)  # no noise while it stops
            with contextlib.suppress(Exception):
                cluster.close()
            log.setLevel(level)


def run_tasks(
    client: Any,
    tasks: Sequence[tuple[str, tuple[Any, ...]]],
    compute: Callable[..., Any],
    on_lost: Callable[[str, str], Any],
    retries: int = DEFAULT_RETRIES,
) -> Iterator[Any]:
    """Submit ``compute(*args)`` for each ``(key, args)`` and yield results as they finish.

    A task that killed too many workers, or failed outside the run, yields ``on_lost(key, reason)``
    instead. Each key is yielded exactly once. Interrupted, the pending tasks are cancelled.
    """
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    futures = {}
    for key, args in tasks:
        fut = client.submit(compute, *args, key=f"swarmslam-run-{key}", retries=retries, pure=False)
        futures[fut.key] = (key, fut)
    try:
        for fut in as_completed([f for _, f in futures.values()]):
            key = futures[fut.key][0]
            try:
                result = fut.result()
            except KilledWorker as exc:
                result = on_lost(
                    key,
                    f"the run killed its worker process again and again (Dask gave up after {_deaths(exc)}): "
                    "a crash in native code, the out-of-memory killer or a hard exit inside the run",
                )
            except Exception as exc:  # the task failed around the run (e.g. unpicklable): record it
                result = on_lost(key, f"the Dask task failed: {type(exc).__name__}: {exc}")
            futures.pop(fut.key)
            fut.release()
            yield result
    finally:
        if futures:  # interrupted: do not leave runs on a shared cluster
            with contextlib.suppress(Exception):
                client.cancel([f for _, f in futures.values()], force=True)


def _deaths(exc: BaseException) -> str:
    """How many workers a KilledWorker says died running the task, in words."""
    n = getattr(exc, "allowed_failures", None)
    return f"{n + 1} workers died running it" if isinstance(n, int) else "repeated worker deaths"
