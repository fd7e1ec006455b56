"""Zenoh transport: sessions, lossless publishers, FIFO inboxes and liveliness (docs/architecture.md, "Delivery policy").

- Sessions: multicast scouting off; endpoints on loopback unless the user gives others.
- Publishers: RELIABLE with CongestionControl.BLOCK (Zenoh's default DROP loses messages in
  bursts). A blocked publisher waits up to ``BLOCK_WAIT_US`` before Zenoh closes the link.
- Subscribers: callbacks that push (topic, bytes) into one bounded FIFO queue per service, so a
  slow consumer back-pressures the publisher instead of dropping; ``lossy=True`` (the monitor)
  drops the oldest instead and can never stall the pipeline.
- Keys: ``swarmslam/<run>/<topic>``; service status under ``swarmslam/<run>/status/<service>``;
  liveliness tokens ``swarmslam/<run>/alive/<service>``.
- Queries (request/response, e.g. the recorder's history for a resumed service): a queryable with
  a FIFO handler that its owner polls from its own loop, and ``query`` that collects every reply
  (consolidation off, so replies on the same key are all kept).
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

log = logging.getLogger("swarmslam.bus")

PREFIX = "swarmslam"
BLOCK_WAIT_US = 120_000_000
DEFAULT_LISTEN = "tcp/127.0.0.1:0"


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


class Bus:
    """One service's Zenoh session with its publishers, its inbox and its liveliness token."""

    def __init__(
        self,
        run_id: str,
        service: str,
        connect: Iterable[str] = (),
        listen: Iterable[str] = (),
        inbox_size: int = 100_000,
        lossy: bool = False,
        mode: str = "peer",
        extra: dict[str, Any] | None = None,
    ) -> None:
        self.run_id = run_id
        self.service = service
        self.session = zenoh.open(make_config(connect, listen, mode, extra))
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=inbox_size)
        self.lossy = lossy
        self.dropped = 0
        self._publishers: dict[str, Any] = {}
        self._subscribers: list[Any] = []
        self._tokens: list[Any] = []
        self._lock = threading.Lock()
        self._prefix = f"{PREFIX}/{run_id}/"

    # -- publishing ---------------------------------------------------------------------------
    def publish(self, topic: str, data: bytes) -> None:
        pub = self._publishers.get(topic)
        if pub is None:
            pub = self.session.declare_publisher(
                key(self.run_id, topic),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[topic] = pub
        pub.put(data)

    # -- subscribing --------------------------------------------------------------------------
    def subscribe(self, topics: Iterable[str]) -> None:
        """Deliver every sample on ``topics`` (a trailing ``/**`` allowed) into ``inbox``."""
        for topic in topics:
            sub = self.session.declare_subscriber(key(self.run_id, topic), self._on_sample)
            self._subscribers.append(sub)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        topic = str(sample.key_expr)[len(self._prefix) :]
        item = (topic, sample.payload.to_bytes())
        if not self.lossy:
            self.inbox.put(item)  # blocks when full: back-pressure to the publisher (BLOCK)
            return
        with self._lock:
            while True:
                try:
                    self.inbox.put_nowait(item)
                    return
                except queue.Full:
                    try:
                        self.inbox.get_nowait()
                        self.dropped += 1
                    except queue.Empty:
                        pass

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

    def watch_alive(self, on_change: Callable[[str, bool], None]) -> None:
        """Call ``on_change(service, alive)`` for every liveliness token of the run (with history)."""
        prefix = key(self.run_id, "alive/")

        def cb(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr)[len(prefix) :]
            on_change(name, sample.kind == zenoh.SampleKind.PUT)

        self._subscribers.append(
            self.session.liveliness().declare_subscriber(key(self.run_id, "alive/*"), cb, history=True)
        )

    def close(self) -> None:
        for entity in [*self._subscribers, *self._tokens]:
            with contextlib.suppress(Exception):  # closing is best-effort
                entity.undeclare()
        self.session.close()
