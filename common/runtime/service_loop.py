"""The thin adapters between the bus and the pure nodes: one loop per service process.

``serve_node`` drives any consuming node: decode and validate each sample, check its sequence
number, hand it to ``node.handle``, stamp and publish the outputs. Bad input is rejected, logged
with topic and reason, counted, and never stops the service. ``serve_sim`` drives the simulator
with the start handshake and flow control. Statuses (ready, progress, done, failed) go to
``status/<service>`` with the service's counters, so the launcher can account for every message.

``serve_node`` with a history source (``--resume``, common/runtime/resume.py) first restores the node
from its last keyframe and feeds it the recorded inputs after it, publishing only the outputs the
recording does not already hold, then goes on live; its statuses then say ``resumed`` once it has
caught up. ``serve_source`` given ``restartable`` services waits for one of them that is lost
(for the launcher to restart it) instead of stopping the run. Best-effort services
(``topology.BEST_EFFORT``: the monitor) are never fatal to anyone: the source may wait for them
to start, and goes on without them.

No loop sleeps for subscriptions to propagate: the source probes its topics until every expected
consumer acknowledges (``Bus.probe``), a service probes each output topic before its first
message on it, and a resumed service asks its publishers to probe it (``Bus.await_routes``)
before it cuts its history (docs/architecture.md, "Start handshake and flow control").
"""

from __future__ import annotations

import contextlib
import logging
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Collection, Iterable, Iterator
from typing import Any

from swarmslam.common import messages, topology
from swarmslam.common.bus import Bus
from swarmslam.common.messages import MessageError
from swarmslam.common.node import InputError, SequenceError, SequenceTracker, Stamper

log = logging.getLogger("swarmslam.service")

PROGRESS_EVERY_S = 0.5
LINGER_S = 120.0  # longest a finished service waits for the recorder to drain its messages
ROUTE_TIMEOUT_S = 30.0  # longest a route probe waits for consumers (or publishers) to answer
STARTING_LIMIT_S = 1800.0  # longest the source waits for a service that says it is still starting
BEST_EFFORT_READY_S = 10.0  # longest the source waits for a best-effort service before it starts without
RESTART_GRACE_S = 60.0  # longest the source waits for a restartable service to come back
SLOW_PUBLISH_S = 1.0  # a publication blocked longer than this is logged


def schema_topic(topic: str) -> str:
    """The schema of ``topic`` (``status/<service>`` and ``keyframe/<service>`` share one each)."""
    return messages.schema_of(topic)


class Counters:
    """Per-topic counts a service reports in its statuses."""

    def __init__(self) -> None:
        self.seq = SequenceTracker()
        self.stamper = Stamper()
        self.rejected: dict[str, int] = {}
        self.reasons: list[str] = []
        self.resume: dict[str, Any] | None = None  # a resumed service's figures (keyframe, replayed, ...)
        self.repaired: dict[str, int] = {}  # per topic: missed messages filled from the recorder
        self.duplicates = 0  # repeats dropped silently (history overlapping live delivery, a restart)

    def reject(self, topic: str, reason: str) -> None:
        self.rejected[topic] = self.rejected.get(topic, 0) + 1
        if len(self.reasons) < 20:
            self.reasons.append(f"{topic}: {reason}")
        log.error("rejected a message on %s: %s", topic, reason)

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "sent": dict(self.stamper.sent),
            "received": dict(self.seq.received),
            "lost": dict(self.seq.lost),
            "rejected": dict(self.rejected),
        }
        if self.resume is not None:
            out["resume"] = dict(self.resume)
        if self.repaired or self.duplicates:  # after a peer's restart (Service.watch_peers)
            out["repaired"], out["duplicates"] = dict(self.repaired), self.duplicates
        return out


class Stalls:
    """How long a source was held at each control step beyond its own pacing: in blocked
    publications (back-pressure) and at the flow-control window. A stall of seconds means a
    consumer stopped draining and the run paused for it."""

    LONG_S = 1.0

    def __init__(self) -> None:
        self.longest_s = 0.0
        self.long = 0
        self.long_s = 0.0

    def add(self, held: float) -> None:
        self.longest_s = max(self.longest_s, held)
        if held > self.LONG_S:
            self.long += 1
            self.long_s += held

    def as_dict(self) -> dict[str, Any]:
        return {"longest_s": round(self.longest_s, 3), "over_1s": self.long, "over_1s_total_s": round(self.long_s, 3)}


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
        # a resumed service: outputs whose seq is below these counts are recorded already (not
        # published again), and input repeats are history overlapping live delivery (dropped silently)
        self.recorded: dict[str, int] = {}
        self.restarted: set[str] = set()  # peers that were lost and came back
        self.skip_repeats = False
        self.suppressed = 0
        self._probed: set[str] = set()  # output topics whose route has been probed
        self.stalls: Stalls | None = None  # a source's stalls (serve_source)

    def watch_peers(self) -> None:
        """Track the run's liveliness tokens (call before publishing, so the history is in).

        A peer whose token comes back after it was lost has been restarted (and resumed): from
        then on repeats are dropped silently and gaps are filled from the recorder, because a
        killed publisher's last messages may have reached some subscribers and not others (the
        resumed one publishes again what the recorder lacks and suppresses what it holds).
        """

        def on_change(name: str, up: bool) -> None:
            if name in topology.BEST_EFFORT:  # a best-effort consumer coming and going changes nothing here
                return
            if up and self.peers.get(name) is False:
                self.restarted.add(name)
                self.skip_repeats = True
            self.peers[name] = up

        self.bus.watch_alive(on_change)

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

    def counters(self) -> dict[str, Any]:
        """The counters a status carries: the per-topic counts, plus the time this service's
        publications were held back (back-pressure) and, on a lossy bus, the inbox's drops."""
        out = self.c.as_dict()
        bus = self.bus
        if getattr(bus, "blocked_puts", 0):
            out["blocked"] = {
                "seconds": round(bus.blocked_s, 3),
                "longest_s": round(bus.blocked_max_s, 3),
                "puts": bus.blocked_puts,
            }
        if getattr(bus, "live_blocked_s", 0.0):
            out["live_blocked"] = {
                "seconds": round(bus.live_blocked_s, 3),
                "longest_s": round(bus.live_blocked_max_s, 3),
            }
        if getattr(bus, "lossy", False):
            out["dropped"] = bus.dropped
        if self.stalls is not None:
            out["stalls"] = self.stalls.as_dict()
        return out

    def status(self, state: str, detail: str = "") -> None:
        msg = self.c.stamper.stamp(
            f"status/{self.name}",
            {
                "service": self.name,
                "state": state,
                "scan": self.scan,
                "counters": self.counters(),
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
        if msg["seq"] < self.recorded.get(topic, 0):  # recomputed by a resumed service, recorded already
            self.suppressed += 1
            return msg
        if topic not in self._probed:
            self.probe_route(topic)
        t0 = time.monotonic()
        self.bus.publish(topic, messages.encode(schema_topic(topic), msg))
        blocked = time.monotonic() - t0
        if blocked > SLOW_PUBLISH_S:  # back-pressure from a subscriber that does not drain
            log.warning("%s: publishing %s %d blocked for %.1f s", self.name, topic, msg["seq"], blocked)
        if "scan" in payload and isinstance(payload["scan"], int):
            self.scan = max(self.scan, payload["scan"])
        return msg

    def probe_route(self, topic: str) -> None:
        """Before the first message on ``topic``: probe it until every live lossless consumer of it
        has acknowledged, so that no consumer misses a first message to a subscription still on its
        way (raises TimeoutError naming the consumer after ``ROUTE_TIMEOUT_S``)."""
        self._probed.add(topic)
        if getattr(self.bus, "lossy", False) or topic not in topology.TOPICS:
            return
        consumers = [s for s in self.bus.alive_services() if s != self.name and topic in topology.inputs_of(s)]
        self.bus.probe([topic], {s: [topic] for s in consumers}, timeout=ROUTE_TIMEOUT_S)

    def receive(self, topic: str, data: bytes, commit: bool = True) -> dict[str, Any] | None:
        """Decode, validate and sequence-check one sample; None (counted, logged) if rejected.

        With ``commit=False`` the sequence number is only checked; the caller commits it once the
        node has accepted the message, so a rejected message never takes a valid one's number.
        """
        st = schema_topic(topic)
        try:
            msg = messages.decode(st, data)
            if self.skip_repeats and msg["seq"] < self.c.seq.next.get(topic, 0):
                self.c.duplicates += 1
                return None
            self.c.seq.peek(topic, msg["seq"])
        except (MessageError, SequenceError) as exc:
            self.c.reject(topic, str(exc))
            return None
        if commit:
            self.c.seq.commit(topic, msg["seq"])
        return msg


def serve_node(node: Any, bus: Bus, idle_timeout: float | None = None, resume: Any = None) -> int:
    """Run a consuming node until it finishes or is stopped; return the process exit code.

    On a lossless bus a sequence gap fails the service (a lost message is a broken run); on a
    lossy one (the monitor) gaps are only counted and reported in the statuses. ``resume`` (a
    ``resume.HistorySource``) restores the node from its last keyframe first (module docstring).
    """
    svc = Service(bus, node.name)
    svc.install_signals()
    lossless = not getattr(bus, "lossy", False)
    if lossless:
        svc.watch_peers()
    bus.subscribe(node.inputs)
    bus.declare_alive()
    backlog: deque[tuple[str, bytes]] = deque()  # recorded history, fed before the inbox
    if resume is not None:
        try:
            _await_live_inputs(node, bus)  # live delivery must have begun before the history is cut
            backlog.extend(_restore(node, svc, resume))
        except Exception as exc:  # no recorder, a damaged keyframe, ...: this service cannot resume
            log.exception("%s could not resume", node.name)
            with contextlib.suppress(Exception):
                svc.status("failed", f"cannot resume: {type(exc).__name__}: {exc}")
            return 1
    svc.status("ready", "" if resume is None else f"resuming: {svc.c.resume}")
    t_ready = time.monotonic()
    log.info("%s ready on run %s, inputs %s", node.name, bus.run_id, ", ".join(node.inputs))
    last_input = time.monotonic()
    catching_up = resume is not None
    gap_tries: dict[str, int] = {}
    try:
        while not svc.stop.is_set() and not node.finished:
            if backlog:
                topic, data = backlog.popleft()
            else:
                if catching_up:  # the history is replayed: from here on the node is live
                    catching_up = False
                    _caught_up(svc, t_ready)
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
            want = svc.c.seq.next.get(topic, 0)
            repair = resume if resume is not None else _repair_source(svc, node, lossless)
            if repair is not None and msg["seq"] > want and gap_tries.get(topic, 0) < 3:
                # a gap after a restart: the recorder has the messages between (a hole between
                # the history and live delivery, or what a resumed peer did not publish again
                # because it was recorded); ask for them, then take this one
                from swarmslam.common.runtime.resume import wait_for_gap

                gap_tries[topic] = gap_tries.get(topic, 0) + 1
                filled = wait_for_gap(repair, topic, want, msg["seq"])
                svc.c.repaired[topic] = svc.c.repaired.get(topic, 0) + len(filled)
                log.info(
                    "%s: filled %d of %d %s messages from the history", node.name, len(filled), msg["seq"] - want, topic
                )
                backlog.appendleft((topic, data))
                backlog.extendleft((m.topic, m.data) for m in reversed(filled))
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
        if catching_up and node.finished:
            _caught_up(svc, t_ready)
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


def _await_live_inputs(node: Any, bus: Bus) -> None:
    """Until the running publishers of ``node``'s inputs deliver to this service (route probes)."""
    alive = bus.alive_services()
    sources: dict[str, list[str]] = {}
    for topic in node.inputs:
        pub = topology.publisher(topic)
        if pub in alive:
            sources.setdefault(pub, []).append(topic)
    bus.await_routes(sources, ROUTE_TIMEOUT_S)


def _repair_source(svc: Service, node: Any, lossless: bool) -> Any:
    """The recorder as a source of missed messages, once a peer has been restarted; else None."""
    if not (lossless and svc.restarted):
        return None
    from swarmslam.common.runtime.resume import RecorderHistory

    return RecorderHistory(svc.bus, node.name, node.inputs, ())


def _restore(node: Any, svc: Service, source: Any) -> list[tuple[str, bytes]]:
    """Fetch the history, restore the node, seed the counters; return the recorded inputs to feed."""
    from swarmslam.common.runtime.resume import restore_node

    t0 = time.monotonic()
    hist = source.fetch()
    r = restore_node(node, hist)
    svc.recorded = dict(hist.recorded)
    svc.skip_repeats = True
    svc.c.stamper.sent.update(r.sent)
    status_topic = f"status/{node.name}"
    svc.c.stamper.sent[status_topic] = hist.recorded.get(status_topic, 0)
    for topic, nxt in r.next_inputs.items():  # what the node had consumed counts as received
        svc.c.seq.next[topic] = nxt
        svc.c.seq.received[topic] = nxt
    svc.c.resume = {
        "source": source.description,
        "keyframe_scan": r.keyframe_scan,
        "history_messages": len(r.remaining),
        "fetch_s": round(time.monotonic() - t0, 3),
    }
    log.info(
        "%s: resuming from %s, %d recorded inputs to replay",
        node.name,
        "the start" if r.keyframe_scan is None else f"the keyframe of scan {r.keyframe_scan}",
        len(r.remaining),
    )
    return [(m.topic, m.data) for m in r.remaining]


def _caught_up(svc: Service, t_ready: float) -> None:
    """The history is replayed: report it (the launcher times restarts by this status)."""
    assert svc.c.resume is not None
    svc.c.resume.update(
        suppressed=svc.suppressed,
        duplicates=svc.c.duplicates,
        replay_s=round(time.monotonic() - t_ready, 3),
        outputs_recorded={t: n for t, n in svc.recorded.items() if not t.startswith("status/")},
    )
    svc.status("resumed", f"caught up: {svc.c.resume}")
    log.info("%s resumed: %s", svc.name, svc.c.resume)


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
    node: Any,
    bus: Bus,
    expect: list[str],
    rate: float = 0.0,
    window: int = 20,
    ready_timeout: float = 60.0,
    restartable: Collection[str] = (),
    restart_grace: float = RESTART_GRACE_S,
    best_effort: Collection[str] = (),
) -> int:
    """Run the simulator as the run's source (see :func:`serve_source`)."""
    svc = Service(bus, "sim")
    return serve_source(
        svc, sim_batches(node, svc), expect, rate, window, ready_timeout, restartable, restart_grace, best_effort
    )


def _wait_ready(
    svc: Service,
    lock: threading.Condition,
    alive: dict[str, bool],
    names: list[str],
    until: float,
    starting: dict[str, bool] | None = None,
) -> list[str]:
    """Wait (holding ``lock``) until every one of ``names`` has its liveliness token, or ``until``;
    return those still missing. Past ``until``, a service whose ``starting`` token is present (it is
    loading or compiling its kernels) is waited for still, up to ``STARTING_LIMIT_S`` in all."""
    t0, said = time.monotonic(), 0.0
    while True:
        missing = [s for s in names if not alive.get(s)]
        now = time.monotonic()
        if not missing or svc.stop.is_set():
            return missing
        if now > until:
            loading = [s for s in missing if starting and starting.get(s)]
            if len(loading) < len(missing) or now - t0 > STARTING_LIMIT_S:
                return missing
            if now - said > 30.0:
                log.info("%s: waiting for %s: still starting (compiling kernels?)", svc.name, ", ".join(loading))
                said = now
        lock.wait(0.1)


def serve_source(
    svc: Service,
    batches: Iterable[Batch],
    expect: list[str],
    rate: float = 0.0,
    window: int = 20,
    ready_timeout: float = 60.0,
    restartable: Collection[str] = (),
    restart_grace: float = RESTART_GRACE_S,
    best_effort: Collection[str] = (),
) -> int:
    """Publish a run's input streams once every expected service is ready.

    ``batches`` yields one control step's messages at a time (the simulator, or a recording
    being replayed). ``rate`` 0 runs as fast as the consumers allow, at most ``window`` scans
    ahead of the slowest flow-control topic (the evaluator's metrics if expected, else the
    mapper's map); a positive rate paces sim time at that multiple of real time. Before the first
    message the source probes its topics until every expected service has acknowledged them
    (its subscriptions reach the source). Waiting at the window, a lost expected service stops
    the run, unless it is ``restartable``: then the source waits up to ``restart_grace`` seconds
    for it to come back (``swarmslam run --restart-on-failure`` restarts it with ``--resume``;
    everything published meanwhile is in the recording, which the resumed service reads).

    ``best_effort`` services (and any of ``topology.BEST_EFFORT`` named in ``expect``) are waited
    for up to ``BEST_EFFORT_READY_S`` so that they see the first message, and are never fatal:
    the source starts without them and ignores their loss.
    """
    bus = svc.bus
    svc.install_signals()
    best_effort = list(dict.fromkeys([*best_effort, *(s for s in expect if s in topology.BEST_EFFORT)]))
    expect = [s for s in expect if s not in best_effort]
    alive: dict[str, bool] = {}
    lock = threading.Condition()

    def on_alive(name: str, up: bool) -> None:
        with lock:
            alive[name] = up
            svc.peers[name] = up
            lock.notify_all()

    starting: dict[str, bool] = {}

    def on_starting(name: str, up: bool) -> None:
        with lock:
            starting[name] = up
            lock.notify_all()

    flow = topology.flow_topic(expect)
    done_scan = {"k": -1}
    if flow:
        bus.subscribe([flow])
    bus.watch_alive(on_starting, kind="starting")
    bus.watch_alive(on_alive)
    bus.declare_alive()
    with lock:
        missing = _wait_ready(svc, lock, alive, expect, time.monotonic() + ready_timeout, starting)
        if missing:
            svc.status("failed", f"services not ready: {missing}")
            log.error("%s: services not ready after %.0f s: %s", svc.name, ready_timeout, ", ".join(missing))
            return 1
        late = _wait_ready(svc, lock, alive, best_effort, time.monotonic() + BEST_EFFORT_READY_S)
    topics = topology.outputs_of(topology.SOURCE)
    try:  # the tokens came after the subscriptions, but may have travelled faster: probe the routes
        bus.probe(topics, {s: topology.inputs_of(s) for s in expect}, timeout=ROUTE_TIMEOUT_S)
    except TimeoutError as exc:
        svc.status("failed", str(exc))
        log.error("%s", exc)
        return 1
    ready = [s for s in best_effort if s not in late]
    try:
        bus.probe(topics, {s: topics for s in ready}, timeout=BEST_EFFORT_READY_S, live=True)
    except TimeoutError as exc:
        late.append(str(exc))
    if late:
        log.warning("%s: starting without best-effort %s", svc.name, ", ".join(late))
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
    lost_since: dict[str, float] = {}  # restartable services gone, since when
    svc.stalls = Stalls()
    try:
        for batch in batches:
            if svc.stop.is_set():
                break
            t_batch, slept = time.monotonic(), 0.0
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
                t_msg = messages.sim_time(msg)
                t_sim = t_sim if t_msg is None else t_msg
            if rate > 0 and t_sim is not None:
                lag = start + t_sim / rate - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
                    slept = lag
            if flow:
                drain(False)
                while scans - 1 - done_scan["k"] > window and not svc.stop.is_set():
                    lost = [s for s in expect if alive.get(s) is False]
                    now = time.monotonic()
                    for s in list(lost_since):
                        if s not in lost:
                            log.info("%s: %s is back after %.1f s", svc.name, s, now - lost_since.pop(s))
                    for s in lost:
                        lost_since.setdefault(s, now)
                    fatal = [s for s in lost if s not in restartable or now - lost_since[s] > restart_grace]
                    if fatal:
                        log.error("%s: service lost: %s; stopping", svc.name, ", ".join(fatal))
                        svc.status("failed", f"service lost: {fatal}")
                        return 1
                    drain(True)
                if svc.c.seq.lost:
                    detail = f"lost messages: {svc.c.seq.lost}"
                    log.error("%s: %s", svc.name, detail)
                    svc.status("failed", detail)
                    return 1
            svc.stalls.add(time.monotonic() - t_batch - slept)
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
