"""The service host: one process that imports the services once, then forks each of them.

Every service process used to import NumPy, numba, Zenoh and its own modules and load the
compiled kernels itself: about a second of CPU each, five times over on two cores. The launcher
now starts this host once (``python -m swarmslam.common.cli.service_host``); it imports what
every service needs, loads the kernels and says ``ready``, then forks a child per request. A child
inherits the imported modules (copy-on-write), points its output at its log file, renames its
process title to the command it runs (``swarmslam pose-filter ...``, as a started service's), and
runs the CLI's ``main`` on its arguments. Nothing of Zenoh is opened before the fork: each child
opens its own session (docs/architecture.md, "Processes and topics").

Protocol, one line each: the launcher starts the host early, so that its imports overlap the
launcher's own start, and writes ``go`` once the kernels are compiled (``compile_first``); the host
loads them and says ``ready``. Then, one JSON object per line, the launcher writes ``{"argv": [...], "log": path, "append":
bool, "env": {...}}`` on the host's stdin; the host answers ``{"started": pid}`` and, when a child
ends, ``{"exit": pid, "code": n, "cpu_s": s}`` (``-signal`` for a killed one, as ``subprocess``
says; its CPU seconds, user and system, from ``wait4``). When its
stdin closes (the launcher is gone) it kills its children and exits. Single-threaded: it forks
only from its one thread, so no lock can be held across a fork.

``SWARMSLAM_PROFILE_DIR=DIR`` in the launcher's environment runs each service under cProfile and
writes ``DIR/<command>-<pid>.prof`` when it ends (docs/operations.md).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import select
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import setproctitle

from swarmslam.common.runtime.host_client import GO, READY

T0 = time.monotonic()  # the host's start, for its ready line

POLL_S = 0.05
PROFILE_ENV = "SWARMSLAM_PROFILE_DIR"
PR_SET_PDEATHSIG = 1


def _preload() -> None:
    """Import what the services run (the kernels' loading waits for ``go``, ``serve``)."""
    import swarmslam.common.cli.cmd_services  # noqa: F401
    import swarmslam.common.cli.main  # noqa: F401
    import swarmslam.common.runtime.service_loop  # noqa: F401
    import swarmslam.services.evaluator.node  # noqa: F401
    import swarmslam.services.mapper.node  # noqa: F401
    import swarmslam.services.pose_filter.node  # noqa: F401
    import swarmslam.services.recorder.service  # noqa: F401
    import swarmslam.services.sim.node  # noqa: F401


def _child(request: dict[str, Any]) -> None:
    """In the forked child: become the service and run it; never returns."""
    code = 1
    try:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        _die_with_parent()
        fd = os.open(request["log"], os.O_WRONLY | os.O_CREAT | (os.O_APPEND if request.get("append") else os.O_TRUNC))
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.close(null)
        os.environ.update(request.get("env", {}))
        argv = [str(a) for a in request["argv"]]
        setproctitle.setproctitle(" ".join([sys.executable, "-m", "swarmslam.common.cli.main", *argv]))
        sys.argv = ["swarmslam", *argv]
        from swarmslam.common.cli.main import main

        profile_dir = os.environ.get(PROFILE_ENV)
        code = _profiled(main, argv, Path(profile_dir)) if profile_dir else main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def _profiled(main: Any, argv: list[str], folder: Path) -> int:
    """Run ``main(argv)`` under cProfile and write ``folder/<command>-<pid>.prof`` (``SWARMSLAM_PROFILE_DIR``)."""
    import cProfile

    prof = cProfile.Profile()
    try:
        return prof.runcall(main, argv)
    finally:
        folder.mkdir(parents=True, exist_ok=True)
        prof.dump_stats(folder / f"{argv[0]}-{os.getpid()}.prof")


def _die_with_parent() -> None:
    """Have the kernel SIGKILL this child when the host dies (Linux ``PR_SET_PDEATHSIG``), so that a
    killed host leaves no service behind; the launcher then reads every child of it as killed."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


def _say(obj: dict[str, Any] | str) -> None:
    sys.stdout.write((obj if isinstance(obj, str) else json.dumps(obj)) + "\n")
    sys.stdout.flush()


def _reap(children: set[int]) -> None:
    while children:
        try:
            pid, status, usage = os.wait4(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        children.discard(pid)
        code = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
        _say({"exit": pid, "code": code, "cpu_s": round(usage.ru_utime + usage.ru_stime, 3)})


def serve() -> int:
    """Import, wait for ``go`` (the launcher has the kernels compiled), load the kernels, say
    ready, then fork a child per request line until stdin closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher stops the children, not a Ctrl-C
    _preload()
    stdin = sys.stdin.fileno()
    buf = b""
    while b"\n" not in buf:
        chunk = os.read(stdin, 65536)
        if not chunk:
            return 0
        buf += chunk
    line, buf = buf.split(b"\n", 1)
    if line.strip() != GO.encode():
        raise SystemExit(f"service host: expected {GO!r} first, got {line[:80]!r}")
    from swarmslam.common import kernels

    kernels.warm_up()
    _say(READY)
    now = time.time()
    stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(now)) + f",{int(now % 1 * 1000):03d}"
    print(
        f"{stamp} service host ready: imports and kernels in {time.monotonic() - T0:.2f} s", file=sys.stderr, flush=True
    )
    children: set[int] = set()
    while True:
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            request = json.loads(line)
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _child(request)
            children.add(pid)
            _say({"started": pid})
        ready, _, _ = select.select([stdin], [], [], POLL_S)
        _reap(children)
        if not ready:
            continue
        chunk = os.read(stdin, 65536)
        if not chunk:
            break
        buf += chunk
    for pid in children:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return 0


if __name__ == "__main__":
    code = serve()
    sys.stdout.flush()
    os._exit(code)  # without the interpreter's slow teardown of numba and NumPy
