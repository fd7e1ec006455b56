"""Zenoh transport: sessions, lossless and best-effort publishers, bounded inboxes, liveliness and
route probes (docs/architecture.md, "Delivery policy" and "Start handshake and flow control").

- Sessions: multicast scouting off; endpoints on loopback unless the user gives others.
- Publishers: every topic on ``swarmslam/<run>/<topic>`` RELIABLE with CongestionControl.BLOCK
  (Zenoh's default DROP loses messages in bursts): a lossless consumer that does not drain
  back-pressures them. A blocked publisher waits up to ``BLOCK_WAIT_US`` before Zenoh closes
  the link (the lease closes a frozen peer's link first). Each topic also has a best-effort copy
  on ``swarmslam/<run>/@live/<topic>``, published with CongestionControl.DROP and only while a
  subscriber matches it: congestion control is per publisher, so a frozen best-effort consumer
  (the monitor) fills only the queues of these DROP publishers and can never stall the run. A
  best-effort bus announces a long lease (``LOSSY_LEASE_MS``): Zenoh closes an expired TCP link
  with a 10 s SO_LINGER, and closing one full of unsent data blocks a Zenoh thread of the closing
  peer until the frozen reader drains it, which held the run and starved other leases.
  ``@live`` is a verbatim chunk: the recorder's ``**`` never matches it.
- Subscribers: callbacks only push (topic, bytes) into the service's :class:`Inbox`, bounded by
  bytes. A lossless inbox blocks its callback when full, which stops Zenoh reading that link and
  back-pressures the publishers; a lossy one (``lossy=True``: the monitor, reading the ``@live``
  copies) drops its oldest and counts them.
- Keys: service status under ``swarmslam/<run>/status/<service>``; liveliness tokens
  ``swarmslam/<run>/alive/<service>``.
- Route probes (``@handshake``): a sample with a probe attachment never reaches the inbox; the
  receiving bus records it and acknowledges it. :meth:`Bus.probe` repeats probes until the named
  consumers acknowledge them, :meth:`Bus.await_routes` asks publishers to probe until this bus
  sees them: waits on the data path itself instead of a guessed settling time.
- Queries (request/response, e.g. the recorder's history for a resumed service): a queryable with
  a FIFO handler that its owner polls from its own loop, and ``query`` that collects every reply
  (consolidation off, so replies on the same key are all kept).
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import secrets
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Collection, Iterable
from typing import Any

import zenoh

from swarmslam.common import codec

log = logging.getLogger("swarmslam.bus")

PREFIX = "swarmslam"
LIVE = "@live"  # best-effort copies of every topic: swarmslam/<run>/@live/<topic>
HANDSHAKE = "@handshake"  # route probes' acknowledgements and requests
PROBE = b"swarmslam-probe:"  # attachment of a probe sample: the prefix, then the probe's nonce
BLOCK_WAIT_US = 120_000_000
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
LOSSLESS_INBOX_BYTES = 8 * 1024 * 1024
"""A lossless inbox's bound: several scans of the largest messages (map priors at 1,000 particles)."""
LOSSY_INBOX_BYTES = 8 * 1024 * 1024
LOSSY_INBOX_ITEMS = 2_000  # a viewer wants the newest messages: a backlog older than this is dropped
BLOCKED_S = 0.01  # a put that takes longer than this was held back by a full queue
PROBE_EVERY_S = 0.1
LOSSY_LEASE_MS = 3_600_000
"""The lease a best-effort consumer announces: its peers never expire a frozen viewer mid-run (the
teardown of an expired link blocks a Zenoh thread of every peer for up to 10 s, see the class)."""


def key(run_id: str, topic: str) -> str:
    return f"{PREFIX}/{run_id}/{topic}"


def make_config(
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    mode: str = "peer",
    extra: dict[str, Any] | None = None,
    base: zenoh.Config | None = None,
) -> zenoh.Config:
    """A Zenoh config (from ``base`` if given) with multicast scouting off and loopback-only listening by default."""
    conf = base if base is not None else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode != "client":  # clients only connect; peers and routers listen, on loopback by default
        conf.insert_json5("listen/endpoints", json.dumps(list(listen) or [DEFAULT_LISTEN]))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", str(BLOCK_WAIT_US))
    for k, v in (extra or {}).items():
        conf.insert_json5(k, json.dumps(v))
    return conf


class Inbox:
    """A FIFO of ``(topic, bytes)`` bounded by the bytes it holds (and, lossy, by a count).

    Lossless, ``put`` waits while the inbox is full (one message always fits into an empty one,
    however large): the caller is a Zenoh callback, so waiting back-pressures the link. Lossy,
    ``put`` never waits: it drops the oldest messages until the new one fits, counting them in
    ``dropped``. ``get``/``get_nowait``/``qsize``/``empty`` are those of ``queue.Queue``.
    """

    def __init__(self, max_bytes: int, lossy: bool = False, max_items: int | None = None) -> None:
        self.max_bytes = max_bytes
        self.max_items = max_items
        self.lossy = lossy
        self.dropped = 0
        self.nbytes = 0
        self.peak_bytes = 0
        self._items: deque[tuple[str, bytes]] = deque()
        self._cond = threading.Condition()
        self._closed = False

    def _full(self, extra: int) -> bool:
        if not self._items:
            return False
        too_many = self.max_items is not None and len(self._items) >= self.max_items
        return too_many or self.nbytes + extra > self.max_bytes

    def put(self, item: tuple[str, bytes]) -> None:
        n = len(item[1])
        with self._cond:
            if self.lossy:
                while self._full(n):
                    self.nbytes -= len(self._items.popleft()[1])
                    self.dropped += 1
            else:
                while self._full(n) and not self._closed:
                    self._cond.wait(0.5)
                if self._closed:
                    return
            self._items.append(item)
            self.nbytes += n
            self.peak_bytes = max(self.peak_bytes, self.nbytes)
            self._cond.notify_all()

    def get(self, block: bool = True, timeout: float | None = None) -> tuple[str, bytes]:
        with self._cond:
            if block and not self._items:
                self._cond.wait_for(lambda: bool(self._items), timeout)
            if not self._items:
                raise queue.Empty
            item = self._items.popleft()
            self.nbytes -= len(item[1])
            self._cond.notify_all()
            return item

    def get_nowait(self) -> tuple[str, bytes]:
        return self.get(block=False)

    def qsize(self) -> int:
        return len(self._items)

    def empty(self) -> bool:
        return not self._items

    def close(self) -> None:
        """Release a callback waiting on a full inbox (its message is discarded): the bus is closing."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class _LivePublisher:
    """The DROP copy of one topic on ``@live/<topic>``, published only while a subscriber matches it."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.pub = session.declare_publisher(key_expr, congestion_control=zenoh.CongestionControl.DROP)
        self.matching = bool(self.pub.matching_status.matching)
        self.listener = self.pub.declare_matching_listener(self._on_matching)

    def _on_matching(self, status: Any) -> None:
        self.matching = bool(status.matching)

    def put(self, data: bytes) -> None:
        if self.matching:
            self.pub.put(data)


class Bus:
    """One service's Zenoh session with its publishers, its inbox and its liveliness token.

    ``lossy=True`` makes a best-effort consumer: it subscribes to the ``@live`` copies and its
    inbox drops the oldest messages instead of back-pressuring anyone.
    """

    def __init__(
        self,
        run_id: str,
        service: str,
        connect: Iterable[str] = (),
        listen: Iterable[str] = (),
        inbox_bytes: int | None = None,
        lossy: bool = False,
        mode: str = "peer",
        extra: dict[str, Any] | None = None,
        inbox_items: int | None = None,
    ) -> None:
        self.run_id = run_id
        self.service = service
        if lossy:
            extra = {**(extra or {}), "transport/link/tx/lease": LOSSY_LEASE_MS}
        self.session = zenoh.open(make_config(connect, listen, mode, extra))
        if lossy:
            size = LOSSY_INBOX_BYTES if inbox_bytes is None else inbox_bytes
            self.inbox = Inbox(size, lossy=True, max_items=LOSSY_INBOX_ITEMS if inbox_items is None else inbox_items)
        else:
            self.inbox = Inbox(LOSSLESS_INBOX_BYTES if inbox_bytes is None else inbox_bytes, max_items=inbox_items)
        self.lossy = lossy
        self.blocked_s = 0.0  # time spent in puts held back by a full queue (back-pressure)
        self.blocked_max_s = 0.0
        self.blocked_puts = 0
        self.live_blocked_s = 0.0  # the same for the best-effort copies (DROP: should stay near 0)
        self.live_blocked_max_s = 0.0
        self._publishers: dict[str, Any] = {}
        self._live: dict[str, _LivePublisher] = {}
        self._subscribers: list[Any] = []
        self._tokens: list[Any] = []
        self._prefix = f"{PREFIX}/{run_id}/"
        self._live_prefix = f"{self._prefix}{LIVE}/"
        self._probes: OrderedDict[str, set[str]] = OrderedDict()  # nonce -> topics a probe arrived on
        self._probe_cond = threading.Condition()
        self._subscribers.append(
            self.session.declare_subscriber(key(run_id, f"{HANDSHAKE}/probe/{service}"), self._on_probe_request)
        )

    @property
    def dropped(self) -> int:
        """Messages a lossy inbox dropped to make room for newer ones."""
        return self.inbox.dropped

    # -- publishing ---------------------------------------------------------------------------
    def publish(self, topic: str, data: bytes) -> None:
        """Put ``data`` on ``topic`` (BLOCK: waits while a lossless consumer's queue is full), then
        its best-effort copy (DROP) if a best-effort consumer listens."""
        pub = self._publishers.get(topic)
        if pub is None:
            pub = self.session.declare_publisher(
                key(self.run_id, topic),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[topic] = pub
            self._live[topic] = _LivePublisher(self.session, key(self.run_id, f"{LIVE}/{topic}"))
        t0 = time.monotonic()
        pub.put(data)
        took = time.monotonic() - t0
        if took > BLOCKED_S:
            self.blocked_s += took
            self.blocked_puts += 1
            self.blocked_max_s = max(self.blocked_max_s, took)
        t0 = time.monotonic()
        self._live[topic].put(data)
        took = time.monotonic() - t0
        if took > BLOCKED_S:
            self.live_blocked_s += took
            self.live_blocked_max_s = max(self.live_blocked_max_s, took)

    # -- subscribing --------------------------------------------------------------------------
    def subscribe(self, topics: Iterable[str]) -> None:
        """Deliver every sample on ``topics`` (a trailing ``/**`` allowed) into ``inbox``; a lossy bus
        subscribes to their best-effort copies."""
        for topic in topics:
            name = f"{LIVE}/{topic}" if self.lossy else topic
            sub = self.session.declare_subscriber(key(self.run_id, name), self._on_sample)
            self._subscribers.append(sub)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)
        topic = name[len(self._live_prefix) :] if name.startswith(self._live_prefix) else name[len(self._prefix) :]
        att = sample.attachment
        if att is not None:
            tag = att.to_bytes()
            if tag.startswith(PROBE):
                self._on_probe(topic, tag[len(PROBE) :].decode(errors="replace"))
                return
        self.inbox.put((topic, sample.payload.to_bytes()))

    # -- route probes -------------------------------------------------------------------------
    def _on_probe(self, topic: str, nonce: str) -> None:
        with self._probe_cond:
            self._probes.setdefault(nonce, set()).add(topic)
            while len(self._probes) > 64:
                self._probes.popitem(last=False)
            self._probe_cond.notify_all()
        with contextlib.suppress(Exception):  # the prober asks again until it hears back
            self.session.put(
                key(self.run_id, f"{HANDSHAKE}/ack/{nonce}"),
                f"{self.service}\n{topic}".encode(),
                congestion_control=zenoh.CongestionControl.DROP,
            )

    def _on_probe_request(self, sample: zenoh.Sample) -> None:
        try:
            req = codec.unpack(sample.payload.to_bytes())
            nonce, topics, live = str(req["nonce"]), [str(t) for t in req["topics"]], bool(req.get("live"))
        except (codec.DecodeError, KeyError, TypeError) as exc:
            log.warning("%s: ignoring a bad probe request: %s", self.service, exc)
            return
        self._send_probes(topics, nonce, live)

    def _send_probes(self, topics: Iterable[str], nonce: str, live: bool) -> None:
        tag = PROBE + nonce.encode()
        for t in topics:
            name = f"{LIVE}/{t}" if live else t
            self.session.put(
                key(self.run_id, name), b"", attachment=tag, congestion_control=zenoh.CongestionControl.DROP
            )

    def probe(
        self, topics: Collection[str], want: dict[str, Collection[str]], timeout: float, live: bool = False
    ) -> None:
        """Probe ``topics`` until every service in ``want`` has acknowledged a probe on each of its
        topics there: its subscriptions then reach this bus's publications. ``live`` probes the
        best-effort copies instead. Raises TimeoutError naming what is missing after ``timeout``."""
        need = {s: set(t) & set(topics) for s, t in want.items()}
        need = {s: t for s, t in need.items() if t}
        if not need:
            return
        nonce = secrets.token_hex(8)
        heard: dict[str, set[str]] = {}
        cond = threading.Condition()

        def on_ack(sample: zenoh.Sample) -> None:
            service, _, topic = sample.payload.to_bytes().decode(errors="replace").partition("\n")
            with cond:
                heard.setdefault(service, set()).add(topic)
                cond.notify_all()

        def missing() -> dict[str, list[str]]:
            return {s: sorted(t - heard.get(s, set())) for s, t in need.items() if t - heard.get(s, set())}

        sub = self.session.declare_subscriber(key(self.run_id, f"{HANDSHAKE}/ack/{nonce}"), on_ack)
        try:
            deadline = time.monotonic() + timeout
            with cond:
                while missing():
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"{self.service}: no route after {timeout:g} s to {missing()}")
                    self._send_probes(sorted(set().union(*need.values())), nonce, live)
                    cond.wait(PROBE_EVERY_S)
        finally:
            with contextlib.suppress(Exception):
                sub.undeclare()

    def await_routes(self, sources: dict[str, Collection[str]], timeout: float) -> None:
        """Ask each publisher in ``sources`` to probe its topics until a probe on each has arrived on
        this bus's subscriptions: they then deliver to it. Raises TimeoutError after ``timeout``."""
        want = {t for topics in sources.values() for t in topics}
        if not want:
            return
        nonce = secrets.token_hex(8)
        deadline = time.monotonic() + timeout
        with self._probe_cond:
            while want - self._probes.get(nonce, set()):
                if time.monotonic() > deadline:
                    left = sorted(want - self._probes.get(nonce, set()))
                    raise TimeoutError(f"{self.service}: no delivery after {timeout:g} s on {left}")
                for pub, topics in sources.items():
                    req = codec.pack({"nonce": nonce, "topics": list(topics), "live": self.lossy})
                    self.session.put(
                        key(self.run_id, f"{HANDSHAKE}/probe/{pub}"),
                        req,
                        congestion_control=zenoh.CongestionControl.DROP,
                    )
                self._probe_cond.wait(PROBE_EVERY_S)

    # -- queries ------------------------------------------------------------------------------
    def declare_queryable(self, topic: str) -> Any:
        """A queryable on ``swarmslam/<run>/<topic>``; poll it with ``try_recv()``, reply, then ``drop()``."""
        q = self.session.declare_queryable(key(self.run_id, topic))
        self._subscribers.append(q)
        return q

    def query(self, topic: str, payload: bytes, timeout: float) -> list[bytes]:
        """Every reply's payload to a query on ``topic``; [] when nobody answers. Raises RuntimeError
        when a queryable replied with an error."""
        replies = self.session.get(
            key(self.run_id, topic), payload=payload, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout
        )
        out: list[bytes] = []
        for r in replies:
            if r.ok is None:
                raise RuntimeError(f"query {topic}: {r.err.payload.to_bytes().decode(errors='replace')}")
            out.append(r.ok.payload.to_bytes())
        return out

    # -- liveliness ---------------------------------------------------------------------------
    def declare_alive(self, name: str | None = None) -> None:
        """Declare ``swarmslam/<run>/alive/<name>``: others see it vanish if this process dies."""
        tok = self.session.liveliness().declare_token(key(self.run_id, f"alive/{name or self.service}"))
        self._tokens.append(tok)

    def declare_starting(self) -> None:
        """Declare ``swarmslam/<run>/starting/<service>`` while the process loads (and, on a fresh
        install, compiles) before it can be ready: the source then waits for it without a deadline."""
        tok = self.session.liveliness().declare_token(key(self.run_id, f"starting/{self.service}"))
        self._tokens.append(tok)

    def watch_alive(self, on_change: Callable[[str, bool], None], kind: str = "alive") -> None:
        """Call ``on_change(service, present)`` for every ``kind`` token of the run (``alive`` or
        ``starting``), with history."""
        prefix = key(self.run_id, f"{kind}/")

        def cb(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr)[len(prefix) :]
            on_change(name, sample.kind == zenoh.SampleKind.PUT)

        self._subscribers.append(
            self.session.liveliness().declare_subscriber(key(self.run_id, f"{kind}/*"), cb, history=True)
        )

    def alive_services(self, timeout: float = 5.0) -> set[str]:
        """The services whose liveliness tokens are present now (a liveliness query)."""
        prefix = key(self.run_id, "alive/")
        names = set()
        for r in self.session.liveliness().get(key(self.run_id, "alive/*"), timeout=timeout):
            if r.ok is not None:
                names.add(str(r.ok.key_expr)[len(prefix) :])
        return names

    def close(self) -> None:
        """Undeclare everything and close the session. A peer frozen mid-run (SIGSTOP) can make
        Zenoh's close time out; that is logged, never raised: the service's work is done."""
        self.inbox.close()
        for entity in [*self._subscribers, *self._tokens]:
            with contextlib.suppress(Exception):  # closing is best-effort
                entity.undeclare()
        try:
            self.session.close()
        except Exception as exc:  # zenoh.ZError: "close operation timed out"
            log.warning("%s: closing the Zenoh session: %s", self.service, exc)
