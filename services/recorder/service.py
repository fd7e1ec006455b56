"""Recorder service: every topic of the run into one MCAP file (docs/architecture.md, "Recording format").

One wildcard subscriber keeps the publishers' order; each sample is validated (a malformed one is
counted and logged, not recorded), sequence-checked, and written with log_time = sim time.
The recorder ends when every expected service has reported done (or on SIGINT/SIGTERM), and
always finishes the file so it is complete; a killed recorder leaves chunks flushed at least
every 100 ms, which ``read_recording`` salvages.

It also answers history queries (``recorder/history``, common/runtime/resume.py) for a pose filter or
mapper resuming from its last keyframe: from its own loop, after writing out every message already
in its inbox, it flushes the file and replies with what ``resume.read_history`` finds in it.
A service that reports ``failed`` and then comes back (restarted) counts as unfinished again.

A sequence gap on a topic of the pipeline (``topology.TOPICS``) means a lost message: the
recorder finishes the file up to there and reports ``failed`` naming the topic, which stops the
run. Gaps in statuses (a first status may precede the recorder's subscription) are only counted.
"""

from __future__ import annotations

import logging
import queue
import time
from pathlib import Path
from typing import Any

from swarmslam.common import messages, topology
from swarmslam.common.bus import Bus
from swarmslam.common.recording import RecordingWriter
from swarmslam.common.runtime.resume import HISTORY_KEY, answer_history_request
from swarmslam.common.runtime.service_loop import Service

log = logging.getLogger("swarmslam.recorder")


def serve_recorder(bus: Bus, path: Path, metadata: dict[str, Any], expect: list[str]) -> int:
    svc = Service(bus, "recorder")
    svc.install_signals()
    writer = RecordingWriter(path, metadata)
    bus.subscribe(["**"])
    history = bus.declare_queryable(HISTORY_KEY)
    bus.declare_alive()
    svc.status("ready")
    log.info("recorder writing %s", path)
    finished: set[str] = set()
    t_ns = 0

    def lost() -> dict[str, int]:
        return {t: n for t, n in svc.c.seq.lost.items() if t in topology.TOPICS}

    def record(topic: str, data: bytes) -> None:
        nonlocal t_ns
        if topic == "status/recorder":
            return
        msg = svc.receive(topic, data)
        if msg is None:
            return
        t = messages.sim_time(msg)
        if t is not None:
            t_ns = max(t_ns, int(round(t * 1e9)))
        if "scan" in msg and isinstance(msg["scan"], int) and not topic.startswith("status/"):
            svc.scan = max(svc.scan, msg["scan"])
        writer.write(topic, data, t_ns, msg["seq"])
        if topic.startswith("status/"):
            if msg["state"] in ("done", "failed", "stopped"):
                finished.add(msg["service"])
                if msg["state"] != "done":
                    log.error("recorder: %s reported %s: %s", msg["service"], msg["state"], msg["detail"])
            else:  # a restarted service is running again
                finished.discard(msg["service"])

    def answer(query: Any) -> None:
        t0 = time.monotonic()
        for _ in range(bus.inbox.qsize()):  # everything received before the query goes in first
            try:
                record(*bus.inbox.get_nowait())
            except queue.Empty:
                break
        writer.flush()
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            parts = answer_history_request(payload, path)
            for part in parts:
                query.reply(query.key_expr, part)
            log.info("recorder: answered a history query (%d parts) in %.2f s", len(parts), time.monotonic() - t0)
        except Exception as exc:  # a bad request must not stop the recording
            log.exception("recorder: history query failed")
            query.reply_err(f"{type(exc).__name__}: {exc}")
        finally:
            query.drop()

    try:
        while not svc.stop.is_set():
            query = history.try_recv()
            if query is not None:
                answer(query)
            try:
                topic, data = bus.inbox.get(timeout=0.1)
            except queue.Empty:
                svc.maybe_progress()
                continue
            record(topic, data)
            if lost():
                detail = f"lost messages: {lost()}"
                log.error("recorder: %s", detail)
                writer.finish()
                svc.status("failed", detail)
                return 1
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
