"""Recorder service: every topic of the run into one MCAP file (DESIGN.md §4).

One wildcard subscriber keeps the publishers' order; each sample is validated (a malformed one is
counted and logged, not recorded), sequence-checked, and written with log_time = sim time.
The recorder ends when every expected service has reported done (or on SIGINT/SIGTERM), and
always finishes the file so it is complete; a killed recorder leaves chunks flushed at least
every 100 ms, which ``read_recording`` salvages.
"""

from __future__ import annotations

import logging
import queue
from pathlib import Path
from typing import Any

from swarmslam.common.bus import Bus
from swarmslam.common.recording import RecordingWriter
from swarmslam.services.service import Service

log = logging.getLogger("swarmslam.recorder")


def serve_recorder(bus: Bus, path: Path, metadata: dict[str, Any], expect: list[str]) -> int:
    svc = Service(bus, "recorder")
    svc.install_signals()
    writer = RecordingWriter(path, metadata)
    bus.subscribe(["**"])
    bus.declare_alive()
    svc.status("ready")
    log.info("recorder writing %s", path)
    finished: set[str] = set()
    t_ns = 0
    try:
        while not svc.stop.is_set():
            try:
                topic, data = bus.inbox.get(timeout=0.1)
            except queue.Empty:
                svc.maybe_progress()
                continue
            if topic == "status/recorder":
                continue
            msg = svc.receive(topic, data)
            if msg is None:
                continue
            t = msg.get("t")
            if isinstance(t, float):
                t_ns = max(t_ns, int(round(t * 1e9)))
            if "scan" in msg and isinstance(msg["scan"], int) and not topic.startswith("status/"):
                svc.scan = max(svc.scan, msg["scan"])
            writer.write(topic, data, t_ns, msg["seq"])
            if topic.startswith("status/") and msg["state"] in ("done", "failed", "stopped"):
                finished.add(msg["service"])
                if msg["state"] != "done":
                    log.error("recorder: %s reported %s: %s", msg["service"], msg["state"], msg["detail"])
            if expect and finished >= set(expect):
                break
            svc.maybe_progress()
        writer.flush()
        writer.finish()
        svc.status("done" if finished >= set(expect) else "stopped")
        log.info("recorder: %d messages in %s", writer.count, path)
        return 0
    except Exception as exc:
        log.exception("recorder failed")
        writer.finish()
        svc.status("failed", f"{type(exc).__name__}: {exc}")
        return 1
