"""Smoother node: the factor-graph baseline over the same world, controls and scans the filters get.

It buffers controls and scans by number and consumes them in order: each control is integrated
into the current interval's odometry; at each scan it adds the scan's pose and factors, runs one
iSAM2 update and publishes ``smoother_pose`` (the online estimate, causal like a filter's). Once
``end`` says the run is complete and every scan is in, it computes the final estimate and
publishes it as ``smoother_path`` and ``smoother_map`` chunks of at most ``SMOOTHER_CHUNK`` poses
or landmarks (docs/architecture.md, "The smoother baseline").

The final estimate is the variant's (``isam2``: iSAM2's own; ``batch``: Levenberg-Marquardt from
it) when the smoother runs alone, and ``batch`` beside a filter (``swarmslam run --smoother``).
Single-threaded (GTSAM's wheel is built without TBB) and fed in a fixed order, so replay and
reprocess give the same bytes. No keyframes: a restarted smoother is not resumed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarmslam.common.association import ML, filter_scan
from swarmslam.common.config import RunConfig
from swarmslam.common.intervals import last_step
from swarmslam.common.messages import SMOOTHER_CHUNK
from swarmslam.common.models import MOTION_MODELS, MotionModel
from swarmslam.common.node import InputError, Output
from swarmslam.common.topology import SMOOTHER_VARIANTS
from swarmslam.services.smoother.step import BATCH, HUBER_K, Smoother


def huber_of(world: dict[str, Any]) -> float | None:
    """The Huber threshold of the range-bearing factors: ``HUBER_K`` for a source without a simulator
    (no ``r_true`` in its world: real data, with outliers no noise model describes), else none."""
    return HUBER_K if world.get("r_true") is None else None


def build_smoother(cfg: RunConfig, world: dict[str, Any], final: str, huber: float | None | str = "auto") -> Smoother:
    """The smoother of a run over the source ``world`` describes; ``huber`` "auto" is ``huber_of(world)``."""
    if world["motion_model"] not in MOTION_MODELS or world["wheelbase"] <= 0:
        raise InputError(f"world names an unknown motion model {world['motion_model']!r} or a bad wheelbase")
    motion = MotionModel(world["motion_model"], world["wheelbase"], world.get("encoder_offset") or 0.0)
    fc = cfg.filter
    k = huber_of(world) if huber == "auto" else huber
    return Smoother(fc, cfg.scenario, world["start_pose"], motion, final, fc.association, k, world.get("sensor_offset"))


def final_of(cfg: RunConfig) -> str:
    """The final estimate a run's smoother gives: its variant's alone, batch beside a filter."""
    v = cfg.filter.variant
    return v if v in SMOOTHER_VARIANTS else BATCH


class SmootherNode:
    name = "smoother"
    inputs = ("world", "control", "scan", "end")
    outputs = ("smoother_pose", "smoother_path", "smoother_map")

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.final = final_of(cfg)
        self.ml = cfg.filter.association == ML
        self.sm: Smoother | None = None
        self.controls: dict[int, dict[str, Any]] = {}
        self.scans: dict[int, dict[str, Any]] = {}
        self.next_step = 1
        self.pending: dict[str, Any] | None = None  # the controls whose scan we wait for
        self.end: dict[str, Any] | None = None
        self.scan_steps: list[tuple[int, float]] = []  # (step, t) of every scan done, for the path
        self.done = False

    @property
    def finished(self) -> bool:
        return self.done

    def handle(self, topic: str, msg: dict[str, Any]) -> list[Output]:
        if topic == "world":
            if self.sm is None:
                self.sm = self._smoother(msg)
        elif topic == "control":
            if msg["step"] < self.next_step or msg["step"] in self.controls:
                raise InputError(f"controls from step {msg['step']} are a repeat (already processed or buffered)")
            self.controls[msg["step"]] = msg
        elif topic == "scan":
            done = self.sm.scans if self.sm else 0
            if msg["scan"] < done or msg["scan"] in self.scans:
                raise InputError(f"scan {msg['scan']} is a repeat (already processed or buffered)")
            self.scans[msg["scan"]] = filter_scan(msg, self.cfg.filter.association, self.cfg.scenario.sensor_yaw_deg)
        elif topic == "end":
            self.end = msg
        return self._advance()

    def _smoother(self, world: dict[str, Any]) -> Smoother:
        return build_smoother(self.cfg, world, self.final)

    def _advance(self) -> list[Output]:
        out: list[Output] = []
        sm = self.sm
        if sm is None or self.done:
            return out
        while True:
            if self.pending is not None:
                scan = self.scans.pop(sm.scans, None)
                if scan is None:
                    break
                c = self.pending
                if scan["step"] != last_step(c):
                    raise RuntimeError(
                        f"scan {scan['scan']} is at step {scan['step']}, the controls flagged step {last_step(c)}"
                    )
                res = sm.update(scan["ids"], scan["z"])
                self.scan_steps.append((scan["step"], scan["t"]))
                msg: dict[str, Any] = {
                    "scan": scan["scan"],
                    "step": scan["step"],
                    "t": scan["t"],
                    "pose": res.pose,
                    "cov": res.cov,
                    "landmarks": len(sm.landmarks),
                    "new": res.new,
                }
                if self.ml:
                    msg["assoc"] = res.assoc
                out.append(("smoother_pose", msg))
                self.pending = None
                continue
            c = self.controls.pop(self.next_step, None)
            if c is None:
                break
            for u, dt in zip(c["u"], c["dt"], strict=True):
                sm.predict(u, float(dt))
            self.next_step = last_step(c) + 1
            if c["scan_follows"]:
                self.pending = c
        e = self.end
        if e is not None and self.pending is None and self.next_step > e["step"] and sm.scans >= e["scans"]:
            out.extend(self._final())
            self.done = True
        return out

    def _final(self) -> list[Output]:
        """The smoothed path and map, in chunks of at most SMOOTHER_CHUNK rows (at least one each)."""
        sm = self.sm
        assert sm is not None
        f = sm.finish()
        stats = {"chi2": f.chi2, "dof": f.dof, "iterations": f.iterations, "factors": sm.graph.size()}
        steps = np.array([s for s, _ in self.scan_steps], dtype=np.int64)
        times = np.array([t for _, t in self.scan_steps], dtype=np.float64)
        out: list[Output] = []
        for c, chunks, a, b in _chunks(len(f.path)):
            out.append(
                (
                    "smoother_path",
                    {
                        "chunk": c,
                        "chunks": chunks,
                        "final": self.final,
                        "scans": np.arange(a, b, dtype=np.int64),
                        "steps": steps[a:b],
                        "times": times[a:b],
                        "poses": f.path[a:b],
                    },
                )
            )
        for c, chunks, a, b in _chunks(len(f.ids)):
            out.append(
                (
                    "smoother_map",
                    {
                        "chunk": c,
                        "chunks": chunks,
                        "final": self.final,
                        "ids": f.ids[a:b],
                        "mean": f.means[a:b],
                        "stats": stats,
                    },
                )
            )
        return out


def _chunks(n: int) -> list[tuple[int, int, int, int]]:
    """(index, count, first row, end row) of each chunk of ``n`` rows: at most SMOOTHER_CHUNK rows
    a chunk, and one (empty) chunk when there are none, so a reader always sees the count."""
    chunks = max(1, -(-n // SMOOTHER_CHUNK))
    return [(c, chunks, c * SMOOTHER_CHUNK, min(n, (c + 1) * SMOOTHER_CHUNK)) for c in range(chunks)]
