"""Stand-ins for the bus in service tests: the real interface, a scripted inbox, no network."""

from __future__ import annotations

import queue
from collections.abc import Callable


class _NoQueries:
    """A queryable nobody queries."""

    def try_recv(self) -> None:
        return None


class FakeBus:
    """Bus stand-in: a scripted inbox, captured publications, no network.

    ``alive`` names the services whose liveliness tokens it reports (with history, as Zenoh does);
    route probes succeed at once and are recorded in ``probes``.
    """

    def __init__(self, items: list[tuple[str, bytes]], alive: tuple[str, ...] = (), lossy: bool = False) -> None:
        self.run_id = "fake"
        self.inbox: queue.Queue = queue.Queue()
        for it in items:
            self.inbox.put(it)
        self.published: list[tuple[str, bytes]] = []
        self.alive = set(alive)
        self.lossy = lossy
        self.dropped = 0
        self.probes: list[tuple[str, ...]] = []

    def publish(self, topic: str, data: bytes) -> None:
        self.published.append((topic, data))

    def subscribe(self, topics) -> None:
        pass

    def declare_alive(self, name=None) -> None:
        pass

    def watch_alive(self, on_change: Callable[[str, bool], None], kind: str = "alive") -> None:
        if kind == "alive":
            for name in sorted(self.alive):
                on_change(name, True)

    def declare_starting(self) -> None:
        pass

    def alive_services(self, timeout: float = 5.0) -> set[str]:
        return set(self.alive)

    def probe(self, topics, want, timeout: float, live: bool = False) -> None:
        self.probes.append(tuple(topics))

    def await_routes(self, sources, timeout: float) -> None:
        pass

    def declare_queryable(self, topic: str) -> _NoQueries:
        return _NoQueries()

    def statuses(self) -> list[dict]:
        """Every status this bus published, decoded, in order."""
        from swarmslam.common import messages

        return [messages.decode("status", d) for t, d in self.published if t.startswith("status/")]
