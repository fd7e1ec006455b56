"""Stand-ins for the bus in service tests: the real interface, a scripted inbox, no network."""

from __future__ import annotations

import queue


class FakeBus:
    """Bus stand-in: a scripted inbox, captured publications, no network."""

    def __init__(self, items: list[tuple[str, bytes]]) -> None:
        self.run_id = "fake"
        self.inbox: queue.Queue = queue.Queue()
        for it in items:
            self.inbox.put(it)
        self.published: list[tuple[str, bytes]] = []

    def publish(self, topic: str, data: bytes) -> None:
        self.published.append((topic, data))

    def subscribe(self, topics) -> None:
        pass

    def declare_alive(self, name=None) -> None:
        pass

    def watch_alive(self, on_change) -> None:
        pass
