"""The launcher's side of the service host (``common/cli/service_host.py``): start it, ask it for services, and
watch them through handles that behave like ``subprocess.Popen`` for what the launcher uses.

``SWARMSLAM_SERVICE_HOST=0`` in the environment makes the launcher start every service as its own
``python -m`` process instead, as before the host existed.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

READY, GO = "ready", "go"  # the host's and the launcher's first words (common/cli/service_host.py)
READY_TIMEOUT_S = 600.0  # a host importing on a machine loaded by other jobs: slow, never a failure
START_TIMEOUT_S = 60.0
ORPHAN_WAIT_S = 5.0  # a dead host's children get SIGKILL from the kernel (PR_SET_PDEATHSIG): wait for it


def _running(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def enabled() -> bool:
    """Whether services are forked from a service host (the default) or started one by one."""
    return os.environ.get("SWARMSLAM_SERVICE_HOST", "1") != "0"


class HostedProcess:
    """A service forked by the host: ``pid``, ``poll``, ``wait``, ``send_signal``, ``kill`` and
    ``returncode`` as ``subprocess.Popen`` has them (the exit code comes from the host)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self.cpu_s: float | None = None  # user and system CPU seconds, once it has ended
        self._ended = threading.Event()

    def _exited(self, code: int, cpu_s: float | None = None) -> None:
        self.returncode = code
        self.cpu_s = cpu_s
        self._ended.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._ended.wait(timeout):
            raise subprocess.TimeoutExpired(f"service pid {self.pid}", timeout or 0.0)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ServiceHost:
    """One service host process and the services it forked."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self._log = open(log, "wb")  # noqa: SIM115 - closed by close()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "swarmslam.common.cli.service_host"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            env=env,
        )
        self._started: queue.Queue[int | None] = queue.Queue()
        self._children: dict[int, HostedProcess] = {}
        self._early: dict[int, tuple[int, float | None]] = {}  # exits reported before their start was taken
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._went = False
        self._reader = threading.Thread(target=self._read, name="service-host", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            line = raw.decode().strip()
            if line == READY:
                self._ready.set()
                continue
            msg = json.loads(line)
            if "started" in msg:
                self._started.put(int(msg["started"]))
            elif "exit" in msg:
                pid, code = int(msg["exit"]), int(msg["code"])
                cpu = msg.get("cpu_s")
                with self._lock:
                    child = self._children.get(pid)
                    if child is None:
                        self._early[pid] = (code, cpu)
                if child is not None:
                    child._exited(code, cpu)
        self._started.put(None)  # the host is gone: no more starts; the kernel kills its children
        with self._lock:
            orphans = [c for c in self._children.values() if c.returncode is None]
        deadline = time.monotonic() + ORPHAN_WAIT_S
        for c in orphans:
            while _running(c.pid) and time.monotonic() < deadline:
                time.sleep(0.01)
            c._exited(-signal.SIGKILL)

    def go(self) -> None:
        """Let the host load the kernels (they are compiled now); once, before the first spawn."""
        if not self._went:
            self._went = True
            assert self.proc.stdin is not None
            self.proc.stdin.write((GO + "\n").encode())
            self.proc.stdin.flush()

    def wait_ready(self) -> None:
        """Wait for the host's imports and kernel load; RuntimeError if it dies on the way."""
        self.go()
        t0 = time.monotonic()
        while not self._ready.wait(0.2):
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"the service host exited ({self.proc.returncode}) before it was ready: see {self._log.name}"
                )
            if time.monotonic() - t0 > READY_TIMEOUT_S:
                raise RuntimeError(
                    f"the service host was not ready after {READY_TIMEOUT_S:.0f} s: see {self._log.name}"
                )

    def spawn(self, argv: list[str], log: Path, append: bool, env: dict[str, str]) -> HostedProcess:
        """Fork a service running ``swarmslam <argv>`` with its output to ``log``."""
        self.wait_ready()
        assert self.proc.stdin is not None
        request = {"argv": argv, "log": str(log), "append": append, "env": env}
        self.proc.stdin.write((json.dumps(request) + "\n").encode())
        self.proc.stdin.flush()
        try:
            pid = self._started.get(timeout=START_TIMEOUT_S)
        except queue.Empty:
            raise RuntimeError(f"the service host did not fork {argv[0]} within {START_TIMEOUT_S:.0f} s") from None
        if pid is None:
            raise RuntimeError(f"the service host exited ({self.proc.poll()}): see {self._log.name}")
        child = HostedProcess(pid)
        with self._lock:
            self._children[pid] = child
            early = self._early.pop(pid, None)
        if early is not None:
            child._exited(*early)
        return child

    def close(self) -> None:
        """Close the host's stdin (it kills what is left and exits) and wait for it."""
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=ORPHAN_WAIT_S + 1.0)  # it reads the host's last words, then ends
        if self.proc.stdout is not None and not self._reader.is_alive():
            self.proc.stdout.close()
        self._log.close()
