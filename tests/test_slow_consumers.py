"""Slow consumers: a lossless inbox bounded by bytes back-pressures its publishers at bounded memory;
the monitor's lossy inbox keeps the newest messages and counts what it drops; a stalled monitor
(best-effort, on the DROP copies) never holds the filters back. The frozen recorder that pauses the
simulator is in tests/test_faults.py."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from swarmslam.common.bus import Bus, Inbox
from swarmslam.common.recording import read_recording
from swarmslam.common.runtime.launcher import free_port
from swarmslam.common.runtime.processes import find_service
from tests.waiting import wait_for_data, wait_until


def test_lossless_inbox_waits_when_full_and_bounds_its_bytes():
    box = Inbox(1000)
    box.put(("a", b"x" * 600))
    done = threading.Event()

    def producer() -> None:
        box.put(("b", b"y" * 600))  # does not fit beside the first: waits for the consumer
        done.set()

    t = threading.Thread(target=producer, daemon=True)
    t.start()
    assert not done.wait(0.3), "a full lossless inbox must hold its producer back"
    assert box.nbytes == 600
    assert box.get(timeout=1) == ("a", b"x" * 600)
    assert done.wait(5)
    assert box.get(timeout=1)[0] == "b" and box.peak_bytes == 600
    big = ("c", b"z" * 5000)
    box.put(big)  # one message always fits into an empty inbox, however large
    assert box.get_nowait() == big


def test_lossy_inbox_keeps_the_newest_and_counts_drops():
    box = Inbox(10_000, lossy=True, max_items=100)
    for i in range(250):
        box.put(("t", i.to_bytes(4, "little")))
    assert box.qsize() == 100 and box.dropped == 150
    assert [int.from_bytes(box.get_nowait()[1], "little") for _ in range(100)] == list(range(150, 250))
    small = Inbox(1000, lossy=True)
    for _ in range(10):
        small.put(("t", b"x" * 300))
    assert small.nbytes <= 1000 and small.dropped == 7


def _pair(sub_lossy: bool = False) -> tuple[Bus, Bus]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    pub = Bus("slow", "sim", listen=[ep])
    sub = Bus("slow", "recorder", connect=[ep], lossy=sub_lossy)
    sub.subscribe(["scan"])
    pub.probe(["scan"], {"recorder": ["scan"]}, timeout=30, live=sub_lossy)
    return pub, sub


CONSUMER = """
import json, sys
from swarmslam.common.bus import Bus
bound, n = int(sys.argv[2]), int(sys.argv[3])
bus = Bus("slow", "recorder", connect=[sys.argv[1]], inbox_bytes=bound)
bus.subscribe(["scan"])
bus.declare_alive()
print("ready", flush=True)
sys.stdin.readline()  # a consumer that does not drain until told to
got = [int.from_bytes(bus.inbox.get(timeout=60)[1][:4], "little") for _ in range(n)]
print(json.dumps({"in_order": got == list(range(n)), "peak_bytes": bus.inbox.peak_bytes}), flush=True)
bus.close()
"""


@pytest.mark.zenoh
def test_a_slow_lossless_consumer_back_pressures_the_publisher_at_bounded_memory():
    """The consumer is its own process (two sessions in one process do not back-pressure each
    other): its callbacks wait on a full 256 KiB inbox, Zenoh stops reading the link, and the
    publisher's BLOCK puts wait once the transport's buffers are full. Measured here, those hold
    between 0.5 and 18 MB (the kernel's loopback buffers autotune up to tens of MB), so 64 MB are
    sent: without back-pressure all of it would be out. Every message arrives, in order, and the
    inbox never holds more than its bound."""
    bound, size, n = 256 * 1024, 4096, 16000
    ep = f"tcp/127.0.0.1:{free_port()}"
    pub = Bus("slow", "sim", listen=[ep])
    args = [ep, str(bound), str(n)]
    consumer = subprocess.Popen(
        [sys.executable, "-c", CONSUMER, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    sent = [0]

    def produce() -> None:
        for i in range(n):
            pub.publish("scan", i.to_bytes(4, "little") * (size // 4))
            sent[0] += 1

    t = threading.Thread(target=produce, daemon=True)
    try:
        assert consumer.stdout is not None and consumer.stdin is not None
        assert consumer.stdout.readline().strip() == "ready"
        pub.probe(["scan"], {"recorder": ["scan"]}, timeout=30)
        t.start()
        last = [-1, time.monotonic()]

        def stalled() -> bool:  # no publication for half a second
            if sent[0] != last[0]:
                last[:] = [sent[0], time.monotonic()]
            return time.monotonic() - last[1] > 0.5

        wait_until(stalled, 30, "the publisher to be held back")
        assert sent[0] < n / 2, f"the publisher got {sent[0]} of {n} out to a consumer that does not drain"
        consumer.stdin.write("go\n")
        consumer.stdin.flush()
        result = json.loads(consumer.stdout.readline())
        t.join(30)
        assert sent[0] == n and result["in_order"], "lossless: every message, in order"
        assert result["peak_bytes"] <= bound
        assert pub.blocked_s > 0.5 and pub.blocked_max_s > 0.5
    finally:
        if consumer.poll() is None:
            consumer.kill()
        pub.close()


@pytest.mark.zenoh
def test_the_monitor_inbox_drops_its_oldest_and_counts_them():
    pub, sub = _pair(sub_lossy=True)
    try:
        n = 3000  # the monitor's inbox keeps 2,000
        for i in range(n):
            pub.publish("scan", i.to_bytes(4, "little"))
        wait_until(lambda: sub.dropped + sub.inbox.qsize() >= n, 30, "every message at the monitor")
        kept = [int.from_bytes(sub.inbox.get_nowait()[1], "little") for _ in range(sub.inbox.qsize())]
        assert kept == list(range(n - 2000, n)) and sub.dropped == n - 2000
        assert pub.blocked_puts == 0
    finally:
        sub.close()
        pub.close()


@pytest.mark.zenoh
def test_stalled_monitor_never_holds_back_the_filters(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "swarmslam.common.cli.main", "run", "--world", "small", "--loops", "1"]
    cmd += [
        "--particles",
        "10",
        "--out",
        str(out),
        "--quiet",
        "--run",
        "stallmon",
        "--save-rrd",
        str(tmp_path / "v.rrd"),
    ]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    mon = find_service(p.pid, "monitor", timeout=90)
    recorder = find_service(p.pid, "recorder", timeout=90)
    wait_for_data(out, 20_000, timeout=90)
    os.kill(mon.pid, signal.SIGSTOP)
    try:
        recorder.wait(timeout=120)  # the whole run (recorder included) finishes while the monitor is frozen
    finally:
        os.kill(mon.pid, signal.SIGCONT)
    text, _ = p.communicate(timeout=120)
    s = json.loads((out / "summary.json").read_text())
    assert s["messages_lost"] == 0 and s["steps"] == 1737, text
    assert read_recording(out / "run.mcap").topics()["metrics"] == 217
