"""The thin adapters between the bus and the pure nodes: one loop per service process.

``serve_node`` drives any consuming node: decode and validate each sample, check its sequence
number, hand it to ``node.handle``, stamp and publish the outputs. Bad input is rejected, logged
with topic and reason, counted, and never stops the service. ``serve_sim`` drives the simulator
with the start handshake and flow control. Statuses (ready, progress, done, failed) go to
``status/<service>`` with the service's counters, so the launcher can account for every message.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import signal
import threading
import time
from collections.abc import Iterable, Iterator
from typing import Any

from swarmslam.common import messages
from swarmslam.common.bus import Bus
from swarmslam.common.messages import MessageError
from swarmslam.common.node import InputError, SequenceError, SequenceTracker, Stamper

log = logging.getLogger("swarmslam.service")

PROGRESS_EVERY_S = 0.5
LINGER_S = 120.0  # longest a finished service waits for the recorder to drain its messages


def schema_topic(topic: str) -> str:
    return "status" if topic.startswith("status/") else topic


class Counters:
    """Per-topic counts a service reports in its statuses."""

    def __init__(self) -> None:
        self.seq = SequenceTracker()
        self.stamper = Stamper()
        self.rejected: dict[str, int] = {}
        self.reasons: list[str] = []

    def reject(self, topic: str, reason: str) -> None:
        self.rejected[topic] = self.rejected.get(topic, 0) + 1
        if len(self.reasons) < 20:
            self.reasons.append(f"{topic}: {reason}")
        log.error("rejected a message on %s: %s", topic, reason)

    def as_dict(self) -> dict[str, Any]:
        return {
            "sent": dict(self.stamper.sent),
            "received": dict(self.seq.received),
            "lost": dict(self.seq.lost),
            "rejected": dict(self.rejected),
        }


class Service:
    """Shared plumbing: status publication, signal handling, publishing stamped outputs."""

    def __init__(self, bus: Bus, name: str) -> None:
        self.bus = bus
        self.name = name
        self.c = Counters()
        self.stop = threading.Event()
        self.scan = -1
        self._last_progress = 0.0
        self.peers: dict[str, bool] = {}

    def watch_peers(self) -> None:
        """Track the run's liveliness tokens (call before publishing, so the history is in)."""
        self.bus.watch_alive(lambda name, up: self.peers.__setitem__(name, up))

    def linger(self, timeout: float = LINGER_S) -> None:
        """Wait until the recorder (if one runs) has gone: it leaves only after it has every
        service's 'done', so everything this service published has been drained to it. Leaving
        earlier could discard messages still queued for a stalled recorder."""
        deadline = time.monotonic() + timeout
        while self.peers.get("recorder") and time.monotonic() < deadline and not self.stop.is_set():
            time.sleep(0.02)

    def install_signals(self) -> None:
        def handler(signum: int, _frame: Any) -> None:
            log.info("%s: signal %d, stopping", self.name, signum)
            self.stop.set()

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, handler)
            signal.signal(signal.SIGINT, handler)

    def status(self, state: str, detail: str = "") -> None:
        msg = self.c.stamper.stamp(
            f"status/{self.name}",
            {
                "service": self.name,
                "state": state,
                "scan": self.scan,
                "counters": self.c.as_dict(),
                "detail": detail,
            },
        )
        self.bus.publish(f"status/{self.name}", messages.encode("status", msg))

    def maybe_progress(self) -> None:
        now = time.monotonic()
        if now - self._last_progress >= PROGRESS_EVERY_S:
            self._last_progress = now
            self.status("progress")

    def publish(self, topic: str, payload: dict[str, Any]) -> dict[str, Any]:
        msg = self.c.stamper.stamp(topic, payload)
        self.bus.publish(topic, messages.encode(topic, msg))
        if "scan" in payload and isinstance(payload["scan"], int):
            self.scan = max(self.scan, payload["scan"])
        return msg

    def receive(self, topic: str, data: bytes, commit: bool = True) -> dict[str, Any] | None:
        """Decode, validate and sequence-check one sample; None (counted, logged) if rejected.

        With ``commit=False`` the sequence number is only checked; the caller commits it once the
        node has accepted the message, so a rejected message never takes a valid one's number.
        """
        st = schema_topic(topic)
        try:
            msg = messages.decode(st, data)
            self.c.seq.peek(topic, msg["seq"])
        except (MessageError, SequenceError) as exc:
            self.c.reject(topic, str(exc))
            return None
        if commit:
            self.c.seq.commit(topic, msg["seq"])
        return msg


def serve_node(node: Any, bus: Bus, idle_timeout: float | None = None) -> int:
    """Run a consuming node until it finishes or is stopped; return the process exit code.

    On a lossless bus a sequence gap fails the service (a lost message is a broken run); on a
    lossy one (the monitor) gaps are only counted and reported in the statuses.
    """
    svc = Service(bus, node.name)
    svc.install_signals()
    lossless = not getattr(bus, "lossy", False)
    if lossless:
        svc.watch_peers()
    bus.subscribe(node.inputs)
    bus.declare_alive()
    svc.status("ready")
    log.info("%s ready on run %s, inputs %s", node.name, bus.run_id, ", ".join(node.inputs))
    last_input = time.monotonic()
    try:
        while not svc.stop.is_set() and not node.finished:
            try:
                topic, data = bus.inbox.get(timeout=0.1)
            except queue.Empty:
                svc.maybe_progress()
                if idle_timeout is not None and time.monotonic() - last_input > idle_timeout:
                    svc.status("failed", f"no input for {idle_timeout} s")
                    return 1
                continue
            last_input = time.monotonic()
            msg = svc.receive(topic, data, commit=False)
            if msg is None:
                continue
            try:
                outs = node.handle(schema_topic(topic), msg)
            except InputError as exc:  # well formed but inconsistent with the run
                svc.c.reject(topic, str(exc))
                continue
            svc.c.seq.commit(topic, msg["seq"])
            for t, payload in outs:
                svc.publish(t, payload)
            if svc.c.seq.lost and not getattr(bus, "lossy", False):
                detail = f"lost messages: {svc.c.seq.lost}"
                log.error("%s: %s", node.name, detail)
                svc.status("failed", detail)
                return 1
            svc.maybe_progress()
        if not node.finished:
            svc.status("stopped", "stopped before the end of the run")
            return 0
        svc.status("done")
        log.info("%s done: %s", node.name, svc.c.as_dict())
        if lossless:
            svc.linger()
        return 0
    except Exception as exc:
        log.exception("%s failed", node.name)
        with contextlib.suppress(Exception):  # the bus may be gone too
            svc.status("failed", f"{type(exc).__name__}: {exc}")
        return 1


Batch = list[tuple[str, bytes, dict[str, Any]]]  # one control step's (topic, bytes, decoded message)


def sim_batches(node: Any, svc: Service) -> Iterator[Batch]:
    """The simulator's messages, stamped and encoded, one control step per batch."""

    def enc(outs: list[tuple[str, dict[str, Any]]]) -> Batch:
        batch = []
        for topic, payload in outs:
            msg = svc.c.stamper.stamp(topic, payload)
            batch.append((topic, messages.encode(topic, msg), msg))
        return batch

    yield enc(node.start())
    while not node.finished:
        yield enc(node.step())


def serve_sim(
    node: Any, bus: Bus, expect: list[str], rate: float = 0.0, window: int = 20, ready_timeout: float = 60.0
) -> int:
    """Run the simulator as the run's source (see :func:`serve_source`)."""
    svc = Service(bus, "sim")
    return serve_source(svc, sim_batches(node, svc), expect, rate, window, ready_timeout)


def serve_source(
    svc: Service,
    batches: Iterable[Batch],
    expect: list[str],
    rate: float = 0.0,
    window: int = 20,
    ready_timeout: float = 60.0,
) -> int:
    """Publish a run's input streams once every expected service is ready.

    ``batches`` yields one control step's messages at a time (the simulator, or a recording
    being replayed). ``rate`` 0 runs as fast as the consumers allow, at most ``window`` scans
    ahead of the slowest flow-control topic (the evaluator's metrics if expected, else the
    mapper's map); a positive rate paces sim time at that multiple of real time.
    """
    bus = svc.bus
    svc.install_signals()
    alive: dict[str, bool] = {}
    lock = threading.Condition()

    def on_alive(name: str, up: bool) -> None:
        with lock:
            alive[name] = up
            svc.peers[name] = up
            lock.notify_all()

    flow = "metrics" if "evaluator" in expect else ("map" if "mapper" in expect else None)
    done_scan = {"k": -1}
    if flow:
        bus.subscribe([flow])
    bus.watch_alive(on_alive)
    bus.declare_alive()
    deadline = time.monotonic() + ready_timeout
    with lock:
        while not all(alive.get(s) for s in expect):
            if svc.stop.is_set() or time.monotonic() > deadline:
                missing = [s for s in expect if not alive.get(s)]
                svc.status("failed", f"services not ready: {missing}")
                log.error("%s: services not ready after %.0f s: %s", svc.name, ready_timeout, ", ".join(missing))
                return 1
            lock.wait(0.1)
    time.sleep(0.3)  # subscriber declarations propagate asynchronously; the tokens came after them
    svc.status("ready")

    def drain(block: bool) -> None:
        while True:
            try:
                topic, data = bus.inbox.get(timeout=0.05) if block else bus.inbox.get_nowait()
            except queue.Empty:
                return
            block = False
            msg = svc.receive(topic, data)
            if msg is not None:
                done_scan["k"] = max(done_scan["k"], msg["scan"])

    start = time.monotonic()
    scans = 0
    finished = False
    try:
        for batch in batches:
            if svc.stop.is_set():
                break
            t_sim = None
            for topic, data, msg in batch:
                bus.publish(topic, data)
                if topic not in svc.c.stamper.sent or svc.c.stamper.sent[topic] <= msg["seq"]:
                    svc.c.stamper.sent[topic] = msg["seq"] + 1
                if topic == "scan":
                    scans += 1
                    svc.scan = msg["scan"]
                if topic == "end":
                    finished = True
                t_sim = msg.get("t", t_sim)
            if rate > 0 and isinstance(t_sim, float):
                lag = start + t_sim / rate - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
            if flow:
                drain(False)
                while scans - 1 - done_scan["k"] > window and not svc.stop.is_set():
                    if any(alive.get(s) is False for s in expect):
                        lost = [s for s in expect if alive.get(s) is False]
                        log.error("%s: service lost: %s; stopping", svc.name, ", ".join(lost))
                        svc.status("failed", f"service lost: {lost}")
                        return 1
                    drain(True)
            svc.maybe_progress()
        if not finished:
            svc.status("stopped", "stopped before the end of the run")
            return 0
        svc.status("done")
        svc.linger()
        return 0
    except Exception as exc:
        log.exception("%s failed", svc.name)
        with contextlib.suppress(Exception):
            svc.status("failed", f"{type(exc).__name__}: {exc}")
        return 1
