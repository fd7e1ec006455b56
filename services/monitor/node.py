"""The Rerun monitor as a node: every topic in, nothing out; and offline conversion of recordings.

``MonitorNode`` follows the Node protocol (``swarmslam.common.node``) so ``serve_node`` drives it
live on a lossy inbox (it must never stall the pipeline); ``convert_recording`` feeds the same node
from an MCAP file as fast as it can, so a saved ``.rrd`` shows the same view as the live viewer.
The monitor is best-effort: a message it cannot draw is logged and skipped, never fatal.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarmslam.common import messages
from swarmslam.common.node import Output
from swarmslam.common.recording import read_recording
from swarmslam.services.monitor.bridge import DEFAULT_VIEWER_PORT, DRAWN_TOPICS, RerunBridge

log = logging.getLogger("swarmslam.monitor")

TOPICS = tuple(t for t in messages.SCHEMAS if t != "status")
IGNORED = frozenset(TOPICS) - DRAWN_TOPICS


def schema_topic(topic: str) -> str:
    """The schema a topic's messages follow (``status/<service>`` -> ``status``, ``keyframe/...`` -> ``keyframe``)."""
    return messages.schema_of(topic)


class MonitorNode:
    """Forwards every message to a :class:`RerunBridge`; finished once the run's summary was seen.

    Live, topics arrive on separate subscriptions, so the summary can overtake the last messages of
    other topics and the services' final statuses: the node stays open ``linger`` seconds (wall
    time, used for nothing but this) after the summary to draw them too.
    """

    name = "monitor"
    inputs = (*TOPICS, "status/*")
    outputs: tuple[str, ...] = ()

    def __init__(self, bridge: RerunBridge, linger: float = 0.0) -> None:
        self.bridge = bridge
        self.linger = linger
        self.summary_at: float | None = None
        self.handled = 0
        self.failures = 0
        self.rejected = 0

    @property
    def finished(self) -> bool:
        return self.summary_at is not None and time.monotonic() - self.summary_at >= self.linger

    def handle(self, topic: str, msg: dict[str, Any]) -> list[Output]:
        """Draw one message; returns no outputs."""
        if topic == "summary" and self.summary_at is None:
            self.summary_at = time.monotonic()
        try:
            self.bridge.handle(topic, msg)
        except Exception:  # a drawing bug must not stop the monitor, let alone the run: log, count, go on
            self.failures += 1
            if self.failures <= 5:
                log.exception("monitor: could not draw a %s message (seq %s)", topic, msg.get("seq"))
        self.handled += 1
        return []

    def reject(self, topic: str, reason: str) -> None:
        """Record a message that failed to decode or validate, in the log and the viewer's events."""
        self.rejected += 1
        log.warning("monitor: rejected a message on %s: %s", topic, reason)
        self.bridge.event(f"monitor: rejected a message on {topic}: {reason}", "WARN")


@dataclass
class ConversionResult:
    """What :func:`convert_recording` did."""

    rrd: Path | None
    messages: int
    rejected: int
    draw_failures: int
    complete: bool
    seconds: float


def convert_recording(
    mcap_path: str | Path,
    rrd_path: str | Path | None,
    *,
    viewer: bool = False,
    connect_url: str | None = None,
    progress: bool = False,
    particles_every: int = 1,
    recording_id: str | None = None,
    viewer_port: int = DEFAULT_VIEWER_PORT,
    batch_series: bool = True,
) -> ConversionResult:
    """Log an MCAP recording to Rerun with the live monitor's view, as fast as it can.

    ``rrd_path`` (an ``.rrd`` file), ``viewer`` (spawn one) and ``connect_url`` (a running viewer)
    are the sinks, any combination. A truncated recording is converted up to its last complete
    chunk, with a warning in the event log. ``progress`` shows a tqdm bar over the messages.
    Topics the view does not draw (``IGNORED``: controls, map priors) are not even decoded.
    ``batch_series`` sends the time series as columns (see :class:`RerunBridge`): the same data.
    """
    t0 = time.monotonic()
    rec = read_recording(mcap_path)
    config = rec.metadata.get("config") if isinstance(rec.metadata.get("config"), dict) else None
    run_id = str(config.get("run_id")) if config and config.get("run_id") else Path(mcap_path).stem
    bridge = RerunBridge(
        rrd_path,
        spawn=viewer,
        connect=connect_url,
        recording_id=recording_id,
        recording_name=run_id,
        particles_every=particles_every,
        viewer_port=viewer_port,
        batch_series=batch_series,
    )
    node = MonitorNode(bridge)
    try:
        if rec.metadata:
            bridge.log_config(rec.metadata)
        items: Any = rec.messages
        if progress:
            from tqdm import tqdm

            items = tqdm(rec.messages, desc="messages", unit="msg", dynamic_ncols=True)
        for m in items:
            if m.topic in IGNORED or m.topic.startswith(messages.KEYFRAME_PREFIX):  # state keyframes draw nothing
                continue
            try:
                msg = messages.decode(schema_topic(m.topic), m.data)
            except messages.MessageError as exc:
                node.reject(m.topic, exc.reason)
                continue
            node.handle(m.topic, msg)
        if not rec.complete:
            bridge.event(
                f"monitor: {rec.path} is truncated; converted the {len(rec.messages)} messages of its complete chunks",
                "WARN",
            )
    finally:
        bridge.close()
    return ConversionResult(
        rrd=Path(rrd_path) if rrd_path is not None else None,
        messages=len(rec.messages),
        rejected=node.rejected,
        draw_failures=node.failures,
        complete=rec.complete,
        seconds=time.monotonic() - t0,
    )
