"""Launch a run's services as separate OS processes over Zenoh on loopback and supervise them.

The launcher hosts a Zenoh router on a free loopback port; every service connects to it (and,
through gossip, directly to each other). It watches the services' liveliness tokens and exit
codes: a service that dies or fails stops the run within a fraction of a second, the others are
stopped cleanly (the recorder finishes its file), and the launcher names the culprit. At the end
it accounts for every message (sent by each publisher against received by each subscriber)
and writes ``summary.json``.

With ``restart`` (``swarmslam run --restart-on-failure``: the pose filter and the mapper) a
failure of one of those services does not stop the run: the launcher makes sure the process is
gone, starts it again with ``--resume`` (it continues from its last keyframe with the history the
recorder holds, common/runtime/resume.py) and records the restart (``restarts`` in the summary, with
the time from detection to the resumed service's ``resumed`` status). A second failure of the same
service (``max_restarts``), or a failure of any other service, stops the run as before.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmslam.common import messages, topology
from swarmslam.common.bus import Bus
from swarmslam.common.config import RunConfig
from swarmslam.common.runtime import host_client

log = logging.getLogger("swarmslam.launcher")

CONSUMER_INPUTS = {name: topology.inputs_of(name) for name in ("pose_filter", "mapper", topology.SMOOTHER, "evaluator")}
PUBLISHERS = {name: t.publisher for name, t in topology.TOPICS.items()}
RESTARTABLE = topology.RESTARTABLE  # the services that can resume from a keyframe


COMMANDS = {
    "recorder": "record",
    "evaluator": "evaluator",
    "mapper": "mapper",
    "pose_filter": "pose-filter",
    topology.SMOOTHER: "smoother",
}
"""The ``swarmslam`` subcommand that runs each consumer."""

BEST_EFFORT_GRACE_S = 15.0
# every service's environment: unbuffered output, single-threaded BLAS (two cores, five processes)
SERVICE_ENV = {"PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class RunResult:
    code: int
    summary: dict[str, Any] = field(default_factory=dict)
    failed: list[str] = field(default_factory=list)
    reason: str = ""
    recording: Path | None = None


_EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt)\b.*")


def last_error_line(path: Path) -> str | None:
    """The last line of a service's log that says what went wrong: an ERROR record, a command's
    ``error:`` message or a traceback's final line; None when there is none."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        text = line.strip()
        if " ERROR " in text or " CRITICAL " in text or ": error: " in text or _EXCEPTION_LINE.match(text):
            return text
    return None


def account(statuses: dict[str, dict[str, Any]], source: str = "sim") -> tuple[int, int, dict[str, int]]:
    """Messages lost and rejected over all subscriptions, from the services' final counters."""
    sent: dict[str, int] = {}
    for topic, svc in PUBLISHERS.items():
        svc = source if svc == "sim" else svc
        st = statuses.get(svc)
        if st is not None:
            sent[topic] = st["counters"]["sent"].get(topic, 0)
    lost, rejected, per = 0, 0, {}
    consumers = dict(CONSUMER_INPUTS)
    if "recorder" in statuses:
        consumers["recorder"] = tuple(t for t in sent)
    for svc, inputs in consumers.items():
        st = statuses.get(svc)
        if st is None:
            continue
        c = st["counters"]
        rejected += sum(c["rejected"].values())
        for t in inputs:
            missing = sent.get(t, 0) - c["received"].get(t, 0)
            if missing > 0:
                per[f"{svc}:{t}"] = missing
                lost += missing
    return lost, rejected, per


class Launcher:
    """Start services, watch them, stop them; one instance per run."""

    def __init__(
        self,
        cfg: RunConfig,
        out_dir: Path,
        verbose: bool = False,
        restart: Collection[str] = (),
        max_restarts: int = 1,
        zenoh: dict[str, Any] | None = None,
    ) -> None:
        unknown = set(restart) - set(RESTARTABLE)
        if unknown:
            raise ValueError(f"only {', '.join(RESTARTABLE)} can be restarted, not {', '.join(sorted(unknown))}")
        self.cfg = cfg
        self.out = out_dir
        self.out.mkdir(parents=True, exist_ok=True)
        # forks the services (cli/service_host.py); started first, so that its imports overlap the
        # rest of the launcher's start (the router session takes about 0.5 s)
        self.host: host_client.ServiceHost | None = None
        if host_client.enabled():
            self.host = host_client.ServiceHost(dict(os.environ, **SERVICE_ENV), self.out / "service_host.log")
        self.config_file = self.out / "config.json"
        self.config_file.write_text(json.dumps(cfg.to_dict(), indent=1, sort_keys=True))
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.zenoh = dict(zenoh or {})  # Zenoh config entries for the hub and every service (--zenoh)
        try:
            self.hub = Bus(cfg.run_id, "launcher", listen=[self.endpoint], mode="router", extra=self.zenoh)
        except BaseException:
            if self.host is not None:
                self.host.close()
            raise
        self.procs: dict[str, subprocess.Popen | host_client.HostedProcess] = {}
        self.alive: dict[str, bool] = {}
        self.statuses: dict[str, dict[str, Any]] = {}
        self.events: queue.Queue[tuple[str, str]] = queue.Queue()
        self.summary: dict[str, Any] = {}
        self.verbose = verbose
        self.hub.watch_alive(self._on_alive)
        self.hub.subscribe(["status/*", "summary"])
        self.logs: dict[str, Path] = {}
        self.best_effort: set[str] = set()
        self.argv: dict[str, list[str]] = {}
        self.restart = frozenset(restart)
        self.max_restarts = max_restarts
        self.restarts: list[dict[str, Any]] = []  # one entry per restart, in order
        self.t0 = time.monotonic()

    def _on_alive(self, name: str, up: bool) -> None:
        self.alive[name] = up
        if not up:
            self.events.put(("lost", name))

    def start_consumers(
        self, recording: Path, services: tuple[str, ...] = topology.PIPELINE, smoother: bool = False
    ) -> None:
        """Start the recorder, evaluator, mapper and pose filter (``services``: ``topology.pipeline``'s,
        e.g. with the smoother): everything but the source, which is started last and waits for their
        ready statuses. The recorder ends once the source and the others are done; ``smoother``
        tells the evaluator to score the smoother too."""
        until = ",".join([topology.SOURCE, *(s for s in services if s != "recorder")])
        for name in reversed(services):  # the recorder first, so it misses nothing
            argv = [COMMANDS[name]]
            if name == "recorder":
                argv += ["--file", str(recording)] + (["--expect", until] if services != topology.PIPELINE else [])
            if name == "evaluator" and smoother:
                argv.append("--smoother")
            self.start(name, argv)

    def start(self, name: str, argv: list[str], best_effort: bool = False) -> None:
        """Start ``swarmslam <argv>`` as service ``name``; a best-effort one (the monitor) may fail alone."""
        if best_effort:
            self.best_effort.add(name)
        self.argv[name] = list(argv)
        self._spawn(name, argv, append_log=False)

    def _spawn(self, name: str, argv: list[str], append_log: bool) -> None:
        args = [*argv, "--connect", self.endpoint, "--config", str(self.config_file), "--run", self.cfg.run_id]
        for k, v in self.zenoh.items():
            args += ["--zenoh", f"{k}={json.dumps(v)}"]
        logf = self.out / f"{name}.log"
        self.logs[name] = logf
        with open(logf, "ab" if append_log else "wb") as f:  # the child keeps its own copy of the descriptor
            if append_log:
                f.write(f"\n---- launcher: restarting {name} with --resume ----\n".encode())
                f.flush()
            if self.host is None:  # SWARMSLAM_SERVICE_HOST=0: a process of its own
                cmd = [sys.executable, "-m", "swarmslam.common.cli.main", *args]
                env = dict(os.environ, **SERVICE_ENV)
                self.procs[name] = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
                return
        self.procs[name] = self.host.spawn(args, logf, True, SERVICE_ENV)  # the kernels are compiled by now

    def _restart(self, name: str, reason: str) -> None:
        """Make sure ``name``'s process and liveliness token are gone, then start it with ``--resume``."""
        p = self.procs[name]
        if p.poll() is None:
            p.kill()
        p.wait()
        deadline = time.monotonic() + 5.0
        while self.alive.get(name) and time.monotonic() < deadline:  # its token's DELETE is still on the way
            time.sleep(0.01)
        self._drain_bus()  # its last statuses, before they could be taken for its successor's
        stale = []
        while not self.events.empty():  # events of the dead process must not fail its successor
            ev = self.events.get()
            if ev[1] != name:
                stale.append(ev)
        for ev in stale:
            self.events.put(ev)
        st = self.statuses.get(name, {})
        entry = {
            "service": name,
            "reason": reason,
            "exit_code": p.returncode,
            "last_scan": st.get("scan"),
            "detected_at_s": round(time.monotonic() - self.t0, 3),
            "detected_unix": time.time(),
            "resumed_after_s": None,
            "resumed_unix": None,
            "keyframe_scan": None,
        }
        self.restarts.append(entry)
        log.warning("launcher: %s; restarting it with --resume", reason)
        self._spawn(name, [*self.argv[name], "--resume"], append_log=True)

    def _drain_bus(self) -> None:
        while True:
            try:
                topic, data = self.hub.inbox.get_nowait()
            except queue.Empty:
                return
            try:
                msg = messages.decode("status" if topic.startswith("status/") else topic, data)
            except messages.MessageError as exc:
                log.warning("launcher: ignoring a bad message: %s", exc)
                continue
            if topic == "summary":
                self.summary = msg["summary"]
            else:
                self.statuses[msg["service"]] = msg
                if msg["state"] == "failed":
                    self.events.put(("failed", msg["service"]))
                elif msg["state"] == "resumed":
                    self._resumed(msg)

    def _resumed(self, msg: dict[str, Any]) -> None:
        """A restarted service has caught up: complete its restart entry."""
        for entry in reversed(self.restarts):
            if entry["service"] == msg["service"] and entry["resumed_unix"] is None:
                entry["resumed_unix"] = time.time()
                entry["resumed_after_s"] = round(entry["resumed_unix"] - entry["detected_unix"], 3)
                info = msg["counters"].get("resume") or {}
                entry.update({k: info.get(k) for k in ("keyframe_scan", "history_messages", "suppressed", "replay_s")})
                recorded = info.get("outputs_recorded") or {}
                scans = [n for t, n in recorded.items() if t in ("particles", "map")]
                if scans:  # the scans the dead service had completed, as recorded (statuses lag)
                    entry["last_scan"] = max(scans) - 1
                return

    def supervise(self, progress: Any = None, timeout: float | None = None) -> RunResult:
        """Wait for every service to exit; stop all at the first failure."""
        t0 = time.monotonic()
        failed: list[str] = []
        reason = ""
        while True:
            self._drain_bus()
            if progress is not None:
                progress(self.statuses)
            while not self.events.empty():
                kind, name = self.events.get()
                self._drain_bus()  # the service's last status, sent before its token went
                st = self.statuses.get(name, {})
                if kind == "lost" and st.get("state") in ("done", "stopped"):
                    continue
                if name in self.best_effort and name in self.procs:
                    log.warning("launcher: best-effort service %s %s; the run goes on", name, kind)
                    continue
                if name not in failed and name in self.procs:
                    why = (
                        f"{name} died (liveliness lost)" if kind == "lost" else f"{name} failed: {st.get('detail', '')}"
                    )
                    reason = self._fail(name, why, failed, reason)
            for name, p in list(self.procs.items()):
                rc = p.poll()
                if rc is not None and rc != 0 and name not in failed and name not in self.best_effort:
                    self._drain_bus()
                    reason = self._fail(name, f"{name} exited with code {rc}", failed, reason)
            if failed:
                log.error("run failed: %s; stopping the other services", reason)
                self.stop_all(exclude=failed)
                return RunResult(1, self.summary, failed, reason)
            essential = [p for n, p in self.procs.items() if n not in self.best_effort]
            if all(p.poll() is not None for p in essential):
                self._drain_bus()
                self._finish_best_effort()
                return RunResult(0, self.summary)
            if timeout is not None and time.monotonic() - t0 > timeout:
                self.stop_all()
                return RunResult(1, self.summary, [], f"timed out after {timeout} s")
            time.sleep(0.05)

    def _fail(self, name: str, why: str, failed: list[str], reason: str) -> str:
        """Record a failure of ``name`` (or restart it); return the run's reason, the first one.

        A service that stopped because another vanished (the source's ``failed`` status says
        ``service lost: [...]``) is not the culprit: the services it names are. So the run names
        a frozen consumer, not the source that noticed it first."""
        for culprit, text in self._culprits(name, why):
            if culprit in failed:
                continue
            if culprit == name and self._may_restart(name):
                self._restart(name, why)
                continue
            failed.append(culprit)
            reason = reason or text
        return reason

    def _culprits(self, name: str, why: str) -> list[tuple[str, str]]:
        st = self.statuses.get(name, {})
        detail = str(st.get("detail", ""))
        if st.get("state") == "failed" and detail.startswith("service lost: "):
            lost = [n for n in re.findall(r"'([^']+)'", detail) if n in self.procs and n != name]
            if lost:
                return [(n, f"{n} lost ({name} saw its liveliness token go)") for n in lost]
        return [(name, why)]

    def _may_restart(self, name: str) -> bool:
        done = sum(1 for r in self.restarts if r["service"] == name)
        return name in self.restart and done < self.max_restarts

    def _finish_best_effort(self, grace: float = BEST_EFFORT_GRACE_S) -> None:
        """Give best-effort services (the monitor) ``grace`` seconds to finish, then stop them."""
        deadline = time.monotonic() + grace
        for name in sorted(self.best_effort):
            p = self.procs.get(name)
            if p is None:
                continue
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("launcher: %s still busy %.0f s after the run; stopping it", name, grace)
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    def stop_all(self, exclude: list[str] | None = None, grace: float = 5.0) -> None:
        """SIGTERM every running service (the recorder finishes its file), SIGKILL after ``grace``."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for p in self.procs.values():
            left = max(0.0, deadline - time.monotonic())
            try:
                p.wait(timeout=left)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        if self.host is not None:
            self.host.close()
        self.hub.close()


def scan_progress(bar: Any) -> Callable[[dict[str, Any]], None]:
    """A ``supervise`` callback that advances a tqdm bar to the evaluator's scan (None: no bar)."""

    def progress(statuses: dict[str, Any]) -> None:
        if bar is not None and "evaluator" in statuses:
            k = statuses["evaluator"]["scan"] + 1
            if k > bar.n:
                bar.update(k - bar.n)

    return progress


def finish_summary(res: RunResult, launcher: Launcher, wall: float, source: str = "sim") -> dict[str, Any]:
    """The evaluator's summary plus wall time, real-time factor and the message accounting."""
    lost, rejected, per = account(launcher.statuses, source)
    repaired = sum(sum(st["counters"].get("repaired", {}).values()) for st in launcher.statuses.values())
    cfg = launcher.cfg
    s = {  # the run's identity even when the evaluator never got to its summary
        "variant": cfg.filter.variant,
        "particles": cfg.filter.particles,
        "seed": cfg.seed,
        "scenario": cfg.scenario.name,
        "world": cfg.world,
        **res.summary,
    }
    sim_t = float(s.get("sim_time_s") or 0.0)
    s.update(
        {
            "wall_s": wall,
            "realtime_factor": sim_t / wall if wall > 0 else None,
            "messages_lost": lost,
            "messages_lost_by_subscription": per,
            "messages_rejected": rejected,
            "failed_services": res.failed,
            "failure": res.reason,
            "restarts": launcher.restarts,
            "messages_repaired": repaired,  # missed after a restart, filled from the recorder
            # per service: how long its publications were held back by a full consumer queue, and the
            # source's stalls (held at a step by back-pressure or the window: a consumer not draining)
            "back_pressure": {
                n: st["counters"]["blocked"] for n, st in launcher.statuses.items() if "blocked" in st["counters"]
            },
            "source_stalls": launcher.statuses.get(source, {}).get("counters", {}).get("stalls"),
            # per best-effort service: messages its inbox dropped and the gaps it saw (dropped upstream)
            "best_effort": {
                n: {"dropped": st["counters"].get("dropped", 0), "gaps": sum(st["counters"].get("lost", {}).values())}
                for n, st in launcher.statuses.items()
                if n in launcher.best_effort
            },
            # per service forked by the service host: CPU seconds, user and system (None otherwise)
            "cpu_s": {n: getattr(p, "cpu_s", None) for n, p in launcher.procs.items()},
            "run_id": launcher.cfg.run_id,
            "recording": str(res.recording) if res.recording else None,
        }
    )
    return s
