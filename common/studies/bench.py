"""Benchmarks: the offline engine, the distributed pipeline, map-size scaling, memory.

Measurement only; ``common/cli/cmd_bench.py`` parses the options and prints. Every number is
one run on one machine, so it is only meaningful beside the others of the same invocation: the
table shows ratios (real-time factor, ratio to target) next to the raw times.

What is measured, and how:

- **Offline engine** (:func:`bench_offline`), reprocess-style: a fresh worker process per case
  (``multiprocessing`` spawn, BLAS and OpenMP at one thread, cases one after another so they do
  not compete) first generates the simulator's messages into a list (its time is reported as the
  simulator's own, ``sim_s``), then times :func:`swarmslam.common.tools.offline.run_offline` on that
  list ``repeat`` times, after one untimed warm-up run on the first tenth of the messages (which
  loads lazily imported modules and fills caches, so that a single repeat is not charged for
  them). ``wall_s`` is the best (minimum) of the repeats, ``wall_median_s`` the median; the peak
  RSS is the worker's ``ru_maxrss`` and so includes the message list. The smoother's variants
  (``isam2``, ``batch``: the factor-graph smoother alone, services/smoother/) are cases of their own,
  once each with particles 0 (their cost does not depend on a particle count): their ms/scan is
  the smoother's per-scan cost (its iSAM2 update per scan, and for ``batch`` the final fit spread
  over the scans) with the evaluator's, as a filter case's includes it.
- **Pipeline** (:func:`bench_pipeline`): the services as separate processes through the
  :class:`~swarmslam.common.runtime.launcher.Launcher`, exactly as ``swarmslam run --rate max`` starts
  them (recorder on). ``wall_s`` runs from starting the first service to the last one's exit,
  like ``swarmslam run``'s wall time (process start-up included); ``stream_s`` from the first
  scan to the last map. Per-scan latency is measured by subscribers on the launcher's own Zenoh
  session on the same loopback bus: the arrival of scan k and of the mapper's map k, both stamped
  with ``time.perf_counter_ns`` in this one process (the recording cannot give it: its log time is
  sim time). At ``--rate max`` the simulator runs up to 20 scans ahead of the evaluator, so that
  end-to-end latency mostly measures queueing behind earlier scans. The per-scan latency the
  targets mean is therefore taken from when scan k was there *and* map k-1 was out (the per-scan
  handshake is serial: the mapper starts scan k only after map k-1) to map k. A paced run
  (``rate`` > 0) that keeps up has no queue, and its end-to-end latency is the same quantity
  measured directly. The inter-arrival time of consecutive maps is the pipeline's time per
  scan. Messages per second: every message in the recording over the wall
  time. Loss: the launcher's accounting (sent by each publisher against received by each
  subscriber). Peak memory: each service process's high-water RSS (``VmHWM`` on Linux, otherwise
  the largest sampled RSS), read every 50 ms while it runs.
- **Map scaling** (:func:`bench_map_scaling`): a generated straight road (:func:`road_world`) with
  N landmarks at constant density in a band as wide as the sensor's range either side, so that
  the number in view stays the same for every N while the map every particle holds grows to N.
  An untimed run on the 35-landmark road comes first (warm-up). The simulator streams (its messages for 10,000 landmarks would not fit in memory as a list);
  the filter's time is the summed time inside the pose filter's, mapper's and evaluator's
  ``handle`` (:class:`TimedNode`), per scan over the whole run and over its last tenth (where the
  map is nearly complete).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing
import os
import platform
import resource
import statistics
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common import bus
from swarmslam.common.config import VARIANTS, RunConfig, load_scenario
from swarmslam.common.studies.experiment import resolve_world, single_threaded_blas
from swarmslam.common.topology import SMOOTHER_VARIANTS, smoother_alone
from swarmslam.common.world import World
from swarmslam.services.smoother.variants import filter_config

DEFAULT_PARTICLES = (5, 20, 100, 1000, 10000)
OFFLINE_VARIANTS = (*VARIANTS, *SMOOTHER_VARIANTS)  # the filters, then the smoother alone
DEFAULT_LANDMARKS = (35, 1000, 10000)
QUICK_OFFLINE = (("fastslam1", 100), ("nf-pso", 20))
QUICK_LANDMARKS = (35, 1000)
DEFAULT_MAX_SECONDS = 120.0
MAP_PARTICLES = 100
PIPELINE_PARTICLES = 100
SCENARIO = "bailey"
SEED = 1
ROAD_IN_VIEW = 10.0  # landmarks in the sensor's half disc on the generated road
ROAD_WAYPOINT_SPACING_M = 20.0
RSS_SAMPLE_S = 0.05
LAST_FRACTION = 0.1  # map scaling: the share of the run, at its end, timed separately
WARMUP_FRACTION = 0.1  # offline: an untimed run on this first share of the messages comes first
WARMUP_LANDMARKS = 35  # map scaling: the untimed warm-up run's road
MB = 1024.0 * 1024.0
BAILEY_DRIVING_S = 434.55  # 2 loops of Bailey's map: the paced run's timeout when nothing ran offline

# The issue's targets: (key, label, case, field, target, unit). A target is met when the
# measurement is below it; ``ratio`` is measured / target.
TARGETS: tuple[tuple[str, str, str, str, float, str], ...] = (
    ("offline_fastslam1_m100", "offline fastslam1, 100 particles", "offline/fastslam1/100", "wall_s", 0.16, "s"),
    ("offline_nf-pso_m20", "offline nf-pso, 20 particles", "offline/nf-pso/20", "wall_s", 0.5, "s"),
    (
        "offline_fastslam1_m10000",
        "offline fastslam1, 10,000 particles",
        "offline/fastslam1/10000",
        "wall_s",
        24.0,
        "s",
    ),
    ("pipeline_wall", "pipeline, 100 particles, wall", "pipeline/fastslam1/100", "wall_s", 5.0, "s"),
    ("pipeline_p99", "pipeline, p99 per-scan latency", "pipeline/fastslam1/100", "service_p99_ms", 5.0, "ms"),
    ("pipeline_startup", "pipeline, start-up to the first scan", "pipeline/fastslam1/100", "startup_s", 1.5, "s"),
    ("pipeline_shutdown", "pipeline, last map to the return", "pipeline/fastslam1/100", "shutdown_s", 0.5, "s"),
    ("map_scaling", "per-scan time, 10,000 vs 35 landmarks", "map_scaling", "ratio", 2.0, "x"),
)


@dataclass
class Case:
    """One measurement: a row of the table and of the JSON's ``cases``.

    ``status`` is ``ok``, ``skipped`` (not started: estimated over --max-seconds), ``aborted``
    (stopped at --max-seconds) or ``failed``; ``note`` says why. ``rtf`` is driving time (sim
    time) over ``wall_s``; ``per_scan_ms`` is ``wall_s`` over ``scans`` (map scaling: the filter's
    time over scans); ``extra`` holds what only one kind of case has.
    """

    case: str
    kind: str
    variant: str
    particles: int
    status: str = "ok"
    note: str = ""
    wall_s: float | None = None
    rtf: float | None = None
    scans: int | None = None
    driving_s: float | None = None
    per_scan_ms: float | None = None
    peak_rss_mb: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.update(d.pop("extra"))
        return d


def bench_config(
    world: str,
    variant: str,
    particles: int,
    loops: int | None = None,
    run_id: str = "bench",
    association: str = "known",
) -> RunConfig:
    """The configuration of a benchmark run: scenario ``bailey`` (``loops`` laps if given), seed 1."""
    sc = load_scenario(SCENARIO)
    if loops is not None:
        sc = dataclasses.replace(sc, loops=int(loops))
    fc = filter_config(variant, particles=max(1, particles), association=association)
    return RunConfig(run_id=run_id, seed=SEED, world=world, scenario=sc, filter=fc)


def peak_rss_mb() -> float:
    """This process's peak resident set size in MiB (``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / MB if sys.platform == "darwin" else r / 1024.0


# ---------------------------------------------------------------------------------------------
# Generated worlds for map scaling


def road_world(n: int, in_view: float = ROAD_IN_VIEW, max_range: float = 30.0, seed: int = 0) -> World:
    """A straight road east from the origin with ``n`` landmarks uniform in a band beside it.

    The band is ``max_range`` wide either side (``|y| <= max_range``), its length is chosen so
    that the density puts ``in_view`` landmarks in the sensor's forward half disc
    (π r² / 2), and the road ends ``max_range`` before the band does, so that the view is full at
    every scan. Every N thus has the same density and the same count in view (up to the random
    placement), while the map grows to N: only its size differs. The vehicle starts at the origin
    heading east, as the simulator's start pose is (0, 0, 0), and needs no steering. Waypoints
    every 20 m; the driving time is proportional to N (2.36 m of road per landmark at the default
    10 in view and 30 m range).
    """
    if n < 1:
        raise ValueError("a generated world needs at least one landmark")
    density = in_view / (math.pi * max_range**2 / 2)
    length = n / (density * 2 * max_range)
    rng = np.random.default_rng(seed)
    lm = np.column_stack([rng.uniform(0.0, length, n), rng.uniform(-max_range, max_range, n)])
    road_end = max(length - max_range, 2 * ROAD_WAYPOINT_SPACING_M)
    xs = np.arange(ROAD_WAYPOINT_SPACING_M, road_end + 1e-9, ROAD_WAYPOINT_SPACING_M)
    if xs[-1] < road_end:
        xs = np.append(xs, road_end)
    wp = np.column_stack([xs, np.zeros_like(xs)])
    return World(f"road-{n}", lm, wp, np.arange(n, dtype=np.int64))


# ---------------------------------------------------------------------------------------------
# Worker processes


class TimedNode:
    """A node wrapper that sums the time spent in ``handle`` (what ``run_offline`` calls)."""

    def __init__(self, node: Any) -> None:
        self.node = node
        self.name: str = node.name
        self.inputs: tuple[str, ...] = node.inputs
        self.seconds = 0.0

    @property
    def finished(self) -> bool:
        return bool(self.node.finished)

    def handle(self, topic: str, msg: dict[str, Any]) -> list[Any]:
        t0 = time.perf_counter()
        try:
            return self.node.handle(topic, msg)
        finally:
            self.seconds += time.perf_counter() - t0


def _offline_worker(conn: Connection, task: dict[str, Any]) -> None:
    """Worker: simulate into a list, then time ``run_offline`` on it ``repeat`` times.

    Sends ``("sim", seconds)``, one ``("run", seconds)`` per repeat, then ``("done", result)``;
    ``("error", text)`` on failure. Repeats stop early once their total would pass the budget.
    """
    try:
        from swarmslam.common.tools.offline import run_offline, sim_source

        cfg = RunConfig.from_dict(task["config"])
        t0 = time.perf_counter()
        msgs = list(sim_source(cfg))
        sim_s = time.perf_counter() - t0
        conn.send(("sim", sim_s))
        with contextlib.suppress(RuntimeError):  # the prefix ends before the nodes finish, by design
            run_offline(cfg, source=iter(msgs[: max(1, int(len(msgs) * WARMUP_FRACTION))]))
        walls: list[float] = []
        summary: dict[str, Any] = {}
        for _ in range(task["repeat"]):
            if walls and sum(walls) + walls[-1] > task["budget_s"]:
                break
            t0 = time.perf_counter()
            summary = run_offline(cfg, source=iter(msgs))
            walls.append(time.perf_counter() - t0)
            conn.send(("run", walls[-1]))
        conn.send(
            (
                "done",
                {
                    "sim_s": sim_s,
                    "walls": walls,
                    "scans": int(summary.get("scans") or 0),
                    "steps": int(summary.get("steps") or 0),
                    "driving_s": float(summary.get("sim_time_s") or 0.0),
                    "messages": len(msgs),
                    "rmse_position_m": summary.get("rmse_position_m"),
                    "peak_rss_mb": peak_rss_mb(),
                },
            )
        )
    except Exception:
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def _map_worker(conn: Connection, task: dict[str, Any]) -> None:
    """Worker: one map-scaling run on a generated road, the simulator streaming, the filter timed.

    Sends ``("done", result)`` (or ``("error", text)``).
    """
    try:
        from swarmslam.common.tools.offline import filter_nodes, run_offline, sim_source

        cfg = RunConfig.from_dict(task["config"])
        warm = road_world(WARMUP_LANDMARKS, task["in_view"], cfg.scenario.max_range)
        run_offline(cfg, source=sim_source(cfg, warm))
        world = road_world(task["landmarks"], task["in_view"], cfg.scenario.max_range)
        nodes = [TimedNode(n) for n in filter_nodes(cfg)]
        in_view: list[int] = []
        map_size: list[int] = []
        at_map: list[float] = []  # the filter's cumulative time at each map message

        def sink(_service: str, topic: str, msg: dict[str, Any]) -> None:
            if topic == "scan":
                in_view.append(len(msg["ids"]))
            elif topic == "map":
                map_size.append(int(msg["stats"]["landmarks"]))
                at_map.append(sum(n.seconds for n in nodes))

        t0 = time.perf_counter()
        summary = run_offline(cfg, source=sim_source(cfg, world), sink=sink, nodes=nodes)
        total = time.perf_counter() - t0
        filter_s = sum(n.seconds for n in nodes)
        scans = len(at_map)
        tail = max(1, int(round(scans * LAST_FRACTION)))
        tail_s = at_map[-1] - at_map[-tail - 1] if scans > tail else at_map[-1]
        conn.send(
            (
                "done",
                {
                    "filter_s": filter_s,
                    "total_s": total,
                    "sim_s": total - filter_s,
                    "node_s": {n.name: n.seconds for n in nodes},
                    "scans": scans,
                    "steps": int(summary.get("steps") or 0),
                    "driving_s": float(summary.get("sim_time_s") or 0.0),
                    "tail_scans": tail,
                    "tail_per_scan_ms": 1e3 * tail_s / tail,
                    "mean_in_view": float(np.mean(in_view)) if in_view else 0.0,
                    "mean_map_size": float(np.mean(map_size)) if map_size else 0.0,
                    "final_map_size": map_size[-1] if map_size else 0,
                    "road_m": float(world.waypoints[-1, 0]),
                    "peak_rss_mb": peak_rss_mb(),
                },
            )
        )
    except Exception:
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def run_worker(
    target: Callable[[Connection, dict[str, Any]], None],
    task: dict[str, Any],
    max_seconds: float,
    on_message: Callable[[tuple[str, Any]], None] | None = None,
) -> tuple[str, dict[str, Any] | str]:
    """Run ``target(conn, task)`` in a fresh spawned process with single-threaded BLAS.

    Returns ``("done", result)``, ``("error", traceback)``, or ``("aborted", note)`` when no
    message came for ``max_seconds`` (the process is then killed). Every message before the last
    is passed to ``on_message``.
    """
    ctx = multiprocessing.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    with single_threaded_blas():
        proc = ctx.Process(target=target, args=(send, task), daemon=True)
        proc.start()
    send.close()
    try:
        while True:
            if not recv.poll(max_seconds):
                return "aborted", f"stopped after --max-seconds {max_seconds:g} s without finishing"
            try:
                kind, payload = recv.recv()
            except EOFError:
                proc.join(5)
                return "error", f"worker process died (exit code {proc.exitcode})"
            if kind in ("done", "error"):
                return kind, payload
            if on_message is not None:
                on_message((kind, payload))
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        recv.close()


# ---------------------------------------------------------------------------------------------
# Offline engine


def offline_plan(variants: Sequence[str], particles: Sequence[int]) -> list[tuple[str, int]]:
    """Every (variant, particles) pair, by variant and then ascending particle count; a smoother
    variant once, with particles 0 (it has none)."""
    unknown = [v for v in variants if v not in OFFLINE_VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {', '.join(unknown)}: use {', '.join(OFFLINE_VARIANTS)}")
    if any(m < 1 for m in particles):
        raise ValueError("particle counts must be positive")
    return [
        (v, int(m)) for v in dict.fromkeys(variants) for m in ([0] if smoother_alone(v) else sorted(set(particles)))
    ]


def bench_offline(
    world: str,
    plan: Sequence[tuple[str, int]],
    repeat: int = 1,
    max_seconds: float = DEFAULT_MAX_SECONDS,
    loops: int | None = None,
    progress: bool = True,
    association: str = "known",
) -> list[Case]:
    """Time the offline engine for each (variant, particles) of ``plan`` (see the module text).

    A case is skipped without being started when the previous, smaller case of the same variant
    scaled linearly by the particle count would take more than ``max_seconds``, or when that case
    was itself skipped or aborted; a running case is aborted when one of its phases (simulation,
    one repeat) takes longer than ``max_seconds``.
    """
    from tqdm import tqdm

    cases: list[Case] = []
    last: dict[str, Case] = {}
    bar = tqdm(total=len(plan), desc="offline", unit="case", disable=not progress, leave=False)
    try:
        for variant, m in plan:
            case = Case(f"offline/{variant}/{m}", "offline", variant, m)
            bar.set_postfix_str(f"{variant} M={m}")
            prev = last.get(variant)
            if prev is not None and prev.status != "ok":
                case.status, case.note = "skipped", f"{prev.particles} particles were already {prev.status}"
            elif prev is not None and prev.wall_s is not None:
                est = prev.wall_s * m / prev.particles
                if est > max_seconds:
                    case.status = "skipped"
                    case.note = f"estimated {est:.0f} s from {prev.particles} particles > --max-seconds {max_seconds:g}"
            if case.status == "ok":
                cfg = bench_config(world, variant, m, loops, association=association)
                task = {"config": cfg.to_dict(), "repeat": repeat, "budget_s": max_seconds}
                kind, res = run_worker(_offline_worker, task, max_seconds)
                _fill_offline(case, kind, res)
            cases.append(case)
            last[variant] = case
            bar.update(1)
    finally:
        bar.close()
    return cases


def _fill_offline(case: Case, kind: str, res: dict[str, Any] | str) -> None:
    if kind != "done":
        case.status, case.note = ("aborted" if kind == "aborted" else "failed"), str(res).strip().splitlines()[-1]
        return
    assert isinstance(res, dict)
    walls = res["walls"]
    case.wall_s = min(walls)
    case.scans = res["scans"]
    case.driving_s = res["driving_s"]
    case.rtf = case.driving_s / case.wall_s if case.wall_s > 0 else None
    case.per_scan_ms = 1e3 * case.wall_s / case.scans if case.scans else None
    case.peak_rss_mb = res["peak_rss_mb"]
    case.extra = {
        "wall_median_s": statistics.median(walls),
        "walls_s": walls,
        "repeats": len(walls),
        "sim_s": res["sim_s"],
        "sim_rtf": case.driving_s / res["sim_s"] if res["sim_s"] > 0 else None,
        "steps": res["steps"],
        "messages": res["messages"],
        "rmse_position_m": res["rmse_position_m"],
    }
    if len(walls) > 1:
        case.note = f"best of {len(walls)}"


def sim_case(offline: Sequence[Case]) -> Case | None:
    """The simulator's own time (message generation, the fastest over the offline workers)."""
    done = [c for c in offline if c.status == "ok" and c.extra.get("sim_s")]
    if not done:
        return None
    best = min(done, key=lambda c: c.extra["sim_s"])
    sims = [c.extra["sim_s"] for c in done]
    sim_s = best.extra["sim_s"]
    return Case(
        "sim",
        "sim",
        "-",
        0,
        wall_s=sim_s,
        rtf=best.driving_s / sim_s if best.driving_s and sim_s > 0 else None,
        scans=best.scans,
        driving_s=best.driving_s,
        per_scan_ms=1e3 * sim_s / best.scans if best.scans else None,
        note=f"fastest of {len(sims)} workers' simulations",
        extra={"sim_median_s": statistics.median(sims), "steps": best.extra["steps"]},
    )


# ---------------------------------------------------------------------------------------------
# Map scaling


def bench_map_scaling(
    landmarks: Sequence[int] = DEFAULT_LANDMARKS,
    particles: int = MAP_PARTICLES,
    variant: str = "fastslam1",
    in_view: float = ROAD_IN_VIEW,
    max_seconds: float = DEFAULT_MAX_SECONDS,
    progress: bool = True,
    association: str = "known",
) -> list[Case]:
    """Per-scan filter time on generated roads with each number of ``landmarks`` (see :func:`road_world`).

    A case is skipped when the previous, smaller one scaled linearly by the landmark count (the
    run's length grows with it) would take more than ``max_seconds``.
    """
    from tqdm import tqdm

    cases: list[Case] = []
    prev: Case | None = None
    bar = tqdm(total=len(landmarks), desc="map scaling", unit="case", disable=not progress, leave=False)
    try:
        for n in sorted(set(landmarks)):
            case = Case(f"map/{n}", "map_scaling", variant, particles, extra={"landmarks": n})
            bar.set_postfix_str(f"{n} landmarks")
            total_prev = prev.extra.get("total_s") if prev is not None else None
            if prev is not None and prev.status != "ok":
                case.status, case.note = "skipped", f"{prev.extra['landmarks']} landmarks were already {prev.status}"
            elif total_prev is not None and total_prev * n / prev.extra["landmarks"] > max_seconds:
                est = total_prev * n / prev.extra["landmarks"]
                case.status = "skipped"
                case.note = (
                    f"estimated {est:.0f} s from {prev.extra['landmarks']} landmarks > --max-seconds {max_seconds:g}"
                )
            else:
                cfg = bench_config(f"road-{n}", variant, particles, loops=1, association=association)
                task = {"config": cfg.to_dict(), "landmarks": n, "in_view": in_view}
                kind, res = run_worker(_map_worker, task, max_seconds)
                _fill_map(case, kind, res)
            cases.append(case)
            prev = case
            bar.update(1)
    finally:
        bar.close()
    return cases


def _fill_map(case: Case, kind: str, res: dict[str, Any] | str) -> None:
    if kind != "done":
        case.status, case.note = ("aborted" if kind == "aborted" else "failed"), str(res).strip().splitlines()[-1]
        return
    assert isinstance(res, dict)
    case.wall_s = res["filter_s"]
    case.scans = res["scans"]
    case.driving_s = res["driving_s"]
    case.rtf = case.driving_s / case.wall_s if case.wall_s > 0 else None
    case.per_scan_ms = 1e3 * case.wall_s / case.scans if case.scans else None
    case.peak_rss_mb = res["peak_rss_mb"]
    case.extra.update({k: res[k] for k in res if k not in ("filter_s", "scans", "driving_s", "peak_rss_mb")})
    case.note = (
        f"{res['mean_in_view']:.1f} in view, map {res['mean_map_size']:.0f} mean / {res['final_map_size']} final; "
        f"last {LAST_FRACTION:.0%}: {res['tail_per_scan_ms']:.3f} ms/scan"
    )


def map_scaling_ratio(cases: Sequence[Case]) -> dict[str, Any] | None:
    """Per-scan time of the largest map over the smallest (whole run, and last tenth of each)."""
    done = [c for c in cases if c.status == "ok" and c.per_scan_ms]
    if len(done) < 2:
        return None
    small = min(done, key=lambda c: c.extra["landmarks"])
    big = max(done, key=lambda c: c.extra["landmarks"])
    return {
        "small": small.extra["landmarks"],
        "large": big.extra["landmarks"],
        "ratio": big.per_scan_ms / small.per_scan_ms,
        "tail_ratio": big.extra["tail_per_scan_ms"] / small.extra["tail_per_scan_ms"],
    }


# ---------------------------------------------------------------------------------------------
# Pipeline


class LatencyProbe:
    """Arrival times (``perf_counter_ns``) of every scan and map message on a run's bus.

    The callbacks only stamp and keep the bytes; decoding waits until the run is over, so the
    probe adds as little as it can to the bus's threads.
    """

    def __init__(self, session: Any, run_id: str) -> None:
        from swarmslam.common.bus import key

        self.arrivals: dict[str, list[tuple[int, bytes]]] = {"scan": [], "map": []}
        self._subs = [session.declare_subscriber(key(run_id, topic), self._callback(topic)) for topic in self.arrivals]

    def _callback(self, topic: str) -> Callable[[Any], None]:
        out = self.arrivals[topic]

        def cb(sample: Any) -> None:
            tag = sample.attachment
            if tag is not None and tag.to_bytes().startswith(bus.PROBE):  # a route probe, not a message
                return
            out.append((time.perf_counter_ns(), sample.payload.to_bytes()))

        return cb

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._subs = []

    def times(self, topic: str) -> dict[int, int]:
        """Scan index -> first arrival time (ns) of ``topic``."""
        from swarmslam.common import messages

        out: dict[int, int] = {}
        for t, data in self.arrivals[topic]:
            out.setdefault(int(messages.decode(topic, data)["scan"]), t)
        return out

    def stats(self) -> dict[str, Any]:
        """Scan-to-map latency and map inter-arrival percentiles (ms), the streaming time (s)."""
        scans, maps = self.times("scan"), self.times("map")
        both = sorted(set(scans) & set(maps))
        lat = np.array([maps[k] - scans[k] for k in both], dtype=np.float64) / 1e6
        # service latency: from when scan k was there and map k-1 was done (the handshake is serial)
        service = np.array([maps[k] - max(scans[k], maps.get(k - 1, scans[k])) for k in both], dtype=np.float64) / 1e6
        order = np.array(sorted(maps.values()), dtype=np.float64)
        gaps = np.diff(order) / 1e6
        first_scan = min(scans.values()) if scans else None
        last_map = max(maps.values()) if maps else None

        def pct(a: np.ndarray, q: float) -> float | None:
            return float(np.percentile(a, q)) if len(a) else None

        return {
            "scans_seen": len(scans),
            "maps_seen": len(maps),
            "latency_p50_ms": pct(lat, 50),
            "latency_p99_ms": pct(lat, 99),
            "latency_max_ms": float(lat.max()) if len(lat) else None,
            "service_p50_ms": pct(service, 50),
            "service_p99_ms": pct(service, 99),
            "map_interval_p50_ms": pct(gaps, 50),
            "map_interval_p99_ms": pct(gaps, 99),
            "stream_s": (last_map - first_scan) / 1e9 if first_scan is not None and last_map is not None else None,
        }


def _read_rss(pid: int) -> tuple[float, float]:
    """(current, peak) RSS of a process in bytes; the peak is the kernel's VmHWM where there is one."""
    import psutil

    rss = float(psutil.Process(pid).memory_info().rss)
    with contextlib.suppress(OSError, ValueError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return rss, float(line.split()[1]) * 1024.0
    return rss, rss


class RssSampler:
    """Samples the peak RSS of every process in ``procs`` (name -> Popen) in a thread until stopped."""

    def __init__(self, procs: dict[str, Any], interval: float = RSS_SAMPLE_S) -> None:
        self.procs = procs
        self.interval = interval
        self.peak: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import psutil

        while not self._stop.is_set():
            for name, proc in list(self.procs.items()):
                if proc.poll() is not None:
                    continue
                try:
                    _, peak = _read_rss(proc.pid)
                except psutil.Error:
                    continue
                self.peak[name] = max(self.peak.get(name, 0.0), peak)
            self._stop.wait(self.interval)

    def stop(self) -> dict[str, float]:
        """Stop sampling; the peak of each service in MiB."""
        self._stop.set()
        self._thread.join(5)
        return {k: v / MB for k, v in sorted(self.peak.items())}


def bench_pipeline(
    world: str,
    particles: int = PIPELINE_PARTICLES,
    variant: str = "fastslam1",
    loops: int | None = None,
    out: str | Path | None = None,
    timeout: float | None = None,
    progress: bool = True,
    rate: float = 0.0,
) -> Case:
    """One ``swarmslam run --rate max`` over Zenoh on loopback, measured (see the module text).

    ``rate`` > 0 paces the simulator at that multiple of real time instead (``--rate FACTOR``): if
    the pipeline keeps up, nothing queues and the scan-to-map latency is that of one scan alone.
    ``out`` keeps the run's folder (recording, logs, summary); by default it goes to a temporary
    folder that is removed afterwards.
    """
    from swarmslam.common.recording import read_recording
    from swarmslam.common.runtime.pipeline import run_pipeline

    label = "pipeline" if rate <= 0 else f"pipeline@{rate:g}x"
    case = Case(f"{label}/{variant}/{particles}", "pipeline", variant, particles, extra={"rate": rate or "max"})
    run_id = f"bench-{os.getpid()}-{int(time.time())}"
    cfg = bench_config(world, variant, particles, loops, run_id)
    probes: dict[str, Any] = {}

    def attach(launcher: Any) -> Any:
        probes["latency"] = LatencyProbe(launcher.hub.session, run_id)
        probes["rss"] = RssSampler(launcher.procs)

        def detach() -> None:
            probes["memory"] = probes["rss"].stop()
            probes["latency"].close()

        return detach

    with contextlib.ExitStack() as stack:
        folder = Path(out) if out else Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="swarmslam-bench-")))
        t_call = time.perf_counter_ns()
        res = run_pipeline(cfg, folder, rate=rate, timeout=timeout, progress=progress, attach=attach)
        t_return = time.perf_counter_ns()
        wall = float(res.summary["wall_s"])
        summary = res.summary
        recording = res.recording
        recorded = len(read_recording(recording, warn=False).messages) if recording and recording.exists() else 0
    probe, memory = probes["latency"], probes["memory"]
    lat = probe.stats()
    scans, maps = probe.times("scan"), probe.times("map")
    lat["startup_s"] = (min(scans.values()) - t_call) / 1e9 if scans else None
    lat["shutdown_s"] = (t_return - max(maps.values())) / 1e9 if maps else None
    case.wall_s = wall
    case.scans = int(summary.get("scans") or lat["maps_seen"])
    case.driving_s = float(summary.get("sim_time_s") or 0.0)
    case.rtf = case.driving_s / wall if wall > 0 else None
    case.per_scan_ms = 1e3 * wall / case.scans if case.scans else None
    case.peak_rss_mb = max(memory.values()) if memory else None
    case.extra = {
        **case.extra,
        **lat,
        "messages_recorded": recorded,
        "messages_per_s": recorded / wall if wall > 0 else None,
        "messages_lost": summary.get("messages_lost"),
        "messages_rejected": summary.get("messages_rejected"),
        "service_peak_rss_mb": memory,
        "service_cpu_s": {k: v for k, v in (summary.get("cpu_s") or {}).items() if v is not None},
        "rmse_position_m": summary.get("rmse_position_m"),
        "kept": str(folder) if out else None,
    }
    if res.code != 0:
        case.status, case.note = "failed", res.reason
    elif summary.get("messages_lost"):
        case.status, case.note = "failed", f"{summary['messages_lost']} messages lost"
    else:
        case.note = f"{summary.get('messages_lost', 0)} lost; stream {lat['stream_s'] or 0:.2f} s of {wall:.2f} s"
    return case


# ---------------------------------------------------------------------------------------------
# Targets and the whole report


def evaluate_targets(cases: Sequence[Case], scaling: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Each target of the issue with its measurement, ratio and verdict (None: not measured)."""
    by_case = {c.case: c for c in cases if c.status == "ok"}
    out = []
    for key, label, case_name, fld, target, unit in TARGETS:
        if case_name == "map_scaling":
            measured = scaling["ratio"] if scaling else None
            if scaling:
                label = f"per-scan time, {scaling['large']:,} vs {scaling['small']:,} landmarks"
        else:
            c = by_case.get(case_name)
            measured = None if c is None else (c.as_dict().get(fld))
        out.append(
            {
                "target": key,
                "label": label,
                "case": case_name,
                "field": fld,
                "limit": target,
                "unit": unit,
                "measured": measured,
                "ratio": measured / target if measured is not None else None,
                "met": None if measured is None else bool(measured < target),
            }
        )
    return out


def machine() -> dict[str, Any]:
    """Where and when the numbers were taken: host, CPUs, load, versions, revision."""
    from swarmslam.common.provenance import git_revision, versions

    return {
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "git_revision": git_revision(),
        "versions": versions(),
    }


@dataclass
class BenchOptions:
    """What one ``swarmslam bench`` invocation measures."""

    world: str | None = None
    plan: list[tuple[str, int]] = field(default_factory=lambda: list(QUICK_OFFLINE))
    repeat: int = 1
    max_seconds: float = DEFAULT_MAX_SECONDS
    loops: int | None = None
    pipeline: bool = True
    pipeline_particles: int = PIPELINE_PARTICLES
    pipeline_out: str | None = None
    latency_rate: float | None = None
    map_scaling: bool = True
    landmarks: tuple[int, ...] = DEFAULT_LANDMARKS
    map_particles: int = MAP_PARTICLES
    in_view: float = ROAD_IN_VIEW
    quick: bool = False
    progress: bool = True
    association: str = "known"


def run_bench(opts: BenchOptions) -> dict[str, Any]:
    """Every measurement of ``opts``; the JSON-ready report (``meta``, ``cases``, ``targets``, ...)."""
    if opts.repeat < 1:
        raise ValueError("--repeat must be at least 1")
    if opts.max_seconds <= 0:
        raise ValueError("--max-seconds must be positive")
    world, note = resolve_world(opts.world)
    t0 = time.perf_counter()
    offline = bench_offline(
        world, opts.plan, opts.repeat, opts.max_seconds, opts.loops, opts.progress, association=opts.association
    )
    cases: list[Case] = []
    sim = sim_case(offline)
    if sim is not None:
        cases.append(sim)
    cases += offline
    if opts.pipeline:
        cases.append(
            bench_pipeline(
                world,
                opts.pipeline_particles,
                loops=opts.loops,
                out=opts.pipeline_out,
                timeout=max(opts.max_seconds, 60.0),
                progress=opts.progress,
            )
        )
        if opts.latency_rate:
            driving = sim.driving_s if sim is not None and sim.driving_s else BAILEY_DRIVING_S
            cases.append(
                bench_pipeline(
                    world,
                    opts.pipeline_particles,
                    loops=opts.loops,
                    timeout=max(opts.max_seconds, 60.0) + driving / opts.latency_rate,
                    progress=opts.progress,
                    rate=opts.latency_rate,
                )
            )
    scaling = None
    if opts.map_scaling:
        mcases = bench_map_scaling(
            opts.landmarks,
            opts.map_particles,
            in_view=opts.in_view,
            max_seconds=opts.max_seconds,
            progress=opts.progress,
            association=opts.association,
        )
        cases += mcases
        scaling = map_scaling_ratio(mcases)
    pipe = next((c for c in cases if c.kind == "pipeline"), None)
    return {
        "meta": {
            **machine(),
            "world": world,
            "world_note": note,
            "scenario": SCENARIO,
            "seed": SEED,
            "loops": opts.loops,
            "quick": opts.quick,
            "repeat": opts.repeat,
            "max_seconds": opts.max_seconds,
            "road_in_view": opts.in_view,
            "bench_s": time.perf_counter() - t0,
        },
        "cases": [c.as_dict() for c in cases],
        "memory_mb": pipe.extra.get("service_peak_rss_mb", {}) if pipe is not None else {},
        "map_scaling": scaling,
        "targets": evaluate_targets(cases, scaling),
    }


# ---------------------------------------------------------------------------------------------
# Text output


def _fmt(v: Any, spec: str = ".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def format_report(report: dict[str, Any]) -> str:
    """The compact table of a report: cases, service memory, targets."""
    meta = report["meta"]
    lines = [
        f"swarmslam bench: world {meta['world']}, scenario {meta['scenario']}, seed {meta['seed']}; "
        f"{meta['cpu_count']} CPUs, load {', '.join(f'{x:.2f}' for x in meta['load_average'] or [])}; "
        f"rev {meta['git_revision']}",
    ]
    if meta.get("world_note"):
        lines.append(f"note: {meta['world_note']}")
    head = f"{'case':26s} {'wall s':>9s} {'RTF':>9s} {'scans':>6s} {'ms/scan':>9s} {'RSS MB':>7s}  note"
    lines += ["", head, "-" * len(head)]
    for c in report["cases"]:
        if c["status"] != "ok":
            lines.append(f"{c['case']:26s} {c['status']:>9s} {'':>9s} {'':>6s} {'':>9s} {'':>7s}  {c['note']}")
            continue
        lines.append(
            f"{c['case']:26s} {_fmt(c['wall_s']):>9s} {_fmt(c['rtf'], '.1f'):>9s} {_fmt(c['scans']):>6s} "
            f"{_fmt(c['per_scan_ms']):>9s} {_fmt(c['peak_rss_mb'], '.0f'):>7s}  {c['note']}"
        )
    for pipe in report["cases"]:
        if pipe["kind"] != "pipeline" or pipe["status"] != "ok":
            continue
        lines += [
            "",
            f"{pipe['case']} (rate {pipe['rate']}): per-scan latency p50 {_fmt(pipe['service_p50_ms'])} ms, "
            f"p99 {_fmt(pipe['service_p99_ms'])} ms; scan->map with queueing p50 {_fmt(pipe['latency_p50_ms'])} ms, "
            f"p99 {_fmt(pipe['latency_p99_ms'])} ms; map interval p50 {_fmt(pipe['map_interval_p50_ms'])} ms, "
            f"p99 {_fmt(pipe['map_interval_p99_ms'])} ms; start-up to the first scan {_fmt(pipe.get('startup_s'))} s, "
            f"last map to the return {_fmt(pipe.get('shutdown_s'))} s",
            f"  {_fmt(pipe['messages_per_s'], '.0f')} messages/s ({pipe['messages_recorded']} recorded); "
            f"lost {pipe['messages_lost']}, rejected {pipe['messages_rejected']}",
        ]
        cpu = pipe.get("service_cpu_s") or {}
        if cpu:
            per = ", ".join(f"{k} {v:.2f}" for k, v in sorted(cpu.items()))
            lines.append(f"  CPU seconds per service (user + system): {per}; {sum(cpu.values()):.2f} in all")
    for c in report["cases"]:
        if c["kind"] == "map_scaling" and c["status"] == "ok":
            nodes = ", ".join(f"{k} {1e3 * v / c['scans']:.3f}" for k, v in sorted(c["node_s"].items()))
            lines.append(
                f"{c['case']} per node (ms/scan): {nodes}; simulator and engine {1e3 * c['sim_s'] / c['scans']:.3f}"
            )
    if report["memory_mb"]:
        lines.append("peak RSS per service (MB): " + ", ".join(f"{k} {v:.0f}" for k, v in report["memory_mb"].items()))
    lines += ["", f"{'target':44s} {'measured':>10s} {'limit':>8s} {'ratio':>7s}  verdict"]
    for t in report["targets"]:
        verdict = "not run" if t["met"] is None else ("met" if t["met"] else "MISSED")
        lines.append(
            f"{t['label']:44s} {_fmt(t['measured']):>10s} {t['limit']:>6g} {t['unit']:1s} {_fmt(t['ratio'], '.2f'):>7s}  {verdict}"
        )
    return "\n".join(lines)
