"""Pose filter node: buffers controls, scans and map priors by number and runs the filter in order.

Controls come one scan interval per message (common/intervals.py); it predicts through them in one
kernel call. At the scan, once the scan and the mapper's map prior for it are both in, it publishes
``particles`` (poses before resampling, log-weights, ancestors) and then the interval's ``pose``,
the estimate after each of its steps, the last one's after the scan (docs/architecture.md, "The
per-scan handshake", step 3). An interval no scan follows (the run's last) gets its ``pose`` at once.

Keyframes (common/runtime/resume.py): right after every K-th scan (``RunConfig.keyframe_every``) it also
publishes ``keyframe/pose_filter``, its whole state at that point: the particles' poses (M, 3),
log-weights (M,) and accumulated motion covariance (M, 3, 3), the scans done, the next control
step, and whether the run is finished. Nothing else carries over: the per-interval prediction
generator is created afresh after each scan (PoseFilter.update resets it) and the buffers of
inputs not yet consumed are left out, since their contents depend on arrival timing; a resumed
node gets those inputs again, every message after the ``inputs`` sequence numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmslam.common import state as saved
from swarmslam.common.association import ML, NEW, REJECTED, filter_scan
from swarmslam.common.config import RunConfig
from swarmslam.common.intervals import join_steps, last_step, steps_in
from swarmslam.common.messages import keyframe_topic
from swarmslam.common.models import MOTION_MODELS, MotionModel
from swarmslam.common.node import InputError, Output, count_outputs, resumed_counts, sent_with
from swarmslam.services.pose_filter.likelihood import ScanObservation
from swarmslam.services.pose_filter.step import PoseFilter, ScanResult, pose_estimate


@dataclass
class _Interval:
    """A scan interval's controls, predicted: the estimates of its steps so far, the scans done before it."""

    control: dict[str, Any]
    estimates: list[dict[str, Any]]
    scans: int


class PoseFilterNode:
    name = "pose_filter"
    inputs = ("world", "control", "scan", "map_prior")
    outputs = ("particles", "pose", keyframe_topic("pose_filter"))

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.pf: PoseFilter | None = None
        self.controls: dict[int, dict[str, Any]] = {}
        self.scans: dict[int, dict[str, Any]] = {}
        self.priors: dict[int, dict[str, Any]] = {}
        self.next_step = 1
        self.pending: _Interval | None = None  # the controls whose scan we wait for
        self.done = False
        self.consumed: dict[str, int] = {}  # input topic -> seq of the last message the state includes
        self.sent: dict[str, int] = {}  # output topic -> messages produced

    @property
    def finished(self) -> bool:
        return self.done

    def handle(self, topic: str, msg: dict[str, Any]) -> list[Output]:
        return self.handle_many(topic, [msg])

    def handle_many(self, topic: str, msgs: list[dict[str, Any]]) -> list[Output]:
        """``handle`` of several messages of one topic, then one advance: the offline engine hands
        over a scan interval's controls at once, and their prediction runs in one kernel call."""
        for msg in msgs:
            self._take(topic, msg)
        return count_outputs(self.sent, self._advance())

    def _take(self, topic: str, msg: dict[str, Any]) -> None:
        if topic == "world":
            if self.pf is None:
                if msg["motion_model"] not in MOTION_MODELS or msg["wheelbase"] <= 0:
                    raise InputError(f"world names an unknown motion model {msg['motion_model']!r} or a bad wheelbase")
                motion = MotionModel(msg["motion_model"], msg["wheelbase"], msg.get("encoder_offset") or 0.0)
                self.pf = PoseFilter(
                    self.cfg.filter,
                    self.cfg.scenario,
                    self.cfg.seed,
                    msg["start_pose"],
                    motion,
                    msg.get("sensor_offset"),
                )
        elif topic == "control":
            _accept(self.controls, msg["step"], self.next_step, "controls from step")
            self.controls[msg["step"]] = msg
        elif topic == "scan":
            _accept(self.scans, msg["scan"], self.pf.scans if self.pf else 0, "scan")
            self.scans[msg["scan"]] = filter_scan(msg, self.cfg.filter.association, self.cfg.scenario.sensor_yaw_deg)
        elif topic == "map_prior":
            m = msg["mean"].shape[0]
            if m != self.cfg.filter.particles:
                raise InputError(f"map prior has {m} particles, this pose filter runs {self.cfg.filter.particles}")
            _accept(self.priors, msg["scan"], self.pf.scans if self.pf else 0, "map prior for scan")
            self.priors[msg["scan"]] = msg

    def _advance(self) -> list[Output]:
        out: list[Output] = []
        pf = self.pf
        if pf is None:
            return out
        while not self.done:
            if self.pending is not None:
                k = pf.scans
                if k not in self.scans or k not in self.priors:
                    break
                scan, prior = self.scans.pop(k), self.priors.pop(k)
                out.extend(self._scan(self.pending, scan, prior))
                self.consumed.update(scan=scan["seq"], map_prior=prior["seq"])
                every = self.cfg.keyframe_every
                if every and pf.scans % every == 0:
                    out.append((keyframe_topic(self.name), self._keyframe(self.pending, sent_with(self.sent, out))))
                self.pending = None
                continue
            c = self.controls.pop(self.next_step, None)
            if c is None:
                break
            self.consumed["control"] = c["seq"]
            self.next_step = last_step(c) + 1
            estimate = np.ones(steps_in(c), dtype=bool)
            estimate[-1] = not c["scan_follows"]
            ests = pf.predict_steps(c["u"], c["dt"], estimate)
            if c["scan_follows"]:
                self.pending = _Interval(c, ests[:-1], pf.scans)  # the last estimate comes after the scan
            else:
                out.append(self._pose(_Interval(c, ests, pf.scans), None))
        return out

    def _pose(self, run: _Interval, after_scan: dict[str, Any] | None) -> Output:
        """The interval's ``pose`` message: the estimates of its steps, the last one's after the scan."""
        c = run.control
        if c["last"]:
            self.done = True
        assert self.pf is not None
        ests = run.estimates if after_scan is None else [*run.estimates, after_scan]
        scans = [run.scans] * len(ests)
        if after_scan is not None:
            scans[-1] = self.pf.scans
        steps = [
            {"step": c["step"] + i, "t": float(c["t"][i]), **e, "scans": n, "last": False}
            for i, (e, n) in enumerate(zip(ests, scans, strict=True))
        ]
        steps[-1]["last"] = c["last"]
        return ("pose", join_steps("pose", steps))

    def _scan(self, run: _Interval, scan: dict[str, Any], prior: dict[str, Any]) -> list[Output]:
        pf = self.pf
        assert pf is not None
        # inputs that passed every check on receipt but disagree with each other: the run is broken
        if scan["step"] != last_step(run.control):
            raise RuntimeError(
                f"scan {scan['scan']} is at step {scan['step']}, the controls flagged step {last_step(run.control)}"
            )
        if prior["step"] != scan["step"]:
            raise RuntimeError(f"map prior {prior['scan']} is for step {prior['step']}, scan is at {scan['step']}")
        if self.cfg.filter.association == ML:
            return self._ml_scan(run, scan, prior)
        rows = scan_rows(scan["ids"], prior["ids"])
        if rows is None:
            missing = sorted(set(prior["ids"].tolist()) - set(scan["ids"].tolist()))
            raise RuntimeError(f"map prior {prior['scan']} names landmark {missing[0]} that the scan does not hold")
        obs = ScanObservation(scan["z"][rows], prior["mean"], prior["cov"], prior["r"])
        res = pf.update(obs, n_new=len(scan["ids"]) - len(rows))
        return [
            ("particles", particles_message(scan, res, res.stats)),
            self._pose(run, pose_estimate(res.poses, res.logw)),
        ]

    def _ml_scan(self, run: _Interval, scan: dict[str, Any], prior: dict[str, Any]) -> list[Output]:
        """A scan with unknown association: each particle associates, then samples and weights."""
        pf = self.pf
        assert pf is not None
        if prior.get("labels") is None:
            raise RuntimeError(
                f"map prior {prior['scan']} names landmark ids, and this pose filter runs --association ml"
            )
        seen = prior.get("seen")
        age = None if seen is None else scan["t"] - seen
        obs, assoc, agreed = pf.associate(scan["z"], prior["labels"], prior["mean"], prior["cov"], prior["r"], age)
        res = pf.update(obs, n_new=0)
        best = int(np.argmax(res.logw))
        stats = {
            **res.stats,
            "reobserved": int(np.sum(assoc[best] >= 0)),
            "new": int(np.sum(assoc[best] == NEW)),
            "rejected": int(np.sum(assoc[best] == REJECTED)),
        }
        particles = {**particles_message(scan, res, stats), "assoc": assoc}
        if agreed is not None:
            particles["agreed"] = agreed
        return [("particles", particles), self._pose(run, pose_estimate(res.poses, res.logw))]

    # -- keyframes ----------------------------------------------------------------------------
    def _keyframe(self, run: _Interval, sent: dict[str, int]) -> dict[str, Any]:
        """The state right after the scan that ends ``run`` (see the module docstring)."""
        pf = self.pf
        assert pf is not None
        return {
            "service": self.name,
            "scan": pf.scans - 1,
            "step": last_step(run.control),
            "t": float(run.control["t"][-1]),
            "inputs": dict(self.consumed),
            "sent": sent,
            "state": {
                "poses": pf.poses.copy(),
                "logw": pf.logw.copy(),
                "pv": pf.pv.copy(),
                "scans": pf.scans,
                "next_step": self.next_step,
                "done": self.done,
            },
        }

    def restore(self, keyframe: dict[str, Any]) -> dict[str, int]:
        """Continue from ``keyframe`` (after the world message); return the output counts to stamp on from.

        Inputs still buffered are dropped: the resumed node is fed again every message after the
        keyframe's ``inputs``. Raises StateError (a ValueError) for a state that does not fit.
        """
        if self.pf is None:
            raise InputError("a pose filter restores a keyframe only after the world message")
        st, m = keyframe["state"], self.cfg.filter.particles
        poses = saved.array(st, "poses", "f8", m, 3)
        logw = saved.array(st, "logw", "f8", m)
        pv = saved.array(st, "pv", "f8", m, 3, 3)
        scans, next_step, done = saved.integer(st, "scans"), saved.integer(st, "next_step", 1), saved.flag(st, "done")
        if scans != keyframe["scan"] + 1:
            raise saved.StateError(f"keyframe of scan {keyframe['scan']} holds a state after {scans} scans")
        self.pf.poses, self.pf.logw, self.pf.pv, self.pf.scans = poses, logw, pv, scans
        self.next_step, self.done, self.pending = next_step, done, None
        self.controls, self.scans, self.priors = {}, {}, {}
        self.consumed, self.sent = resumed_counts(keyframe, self)
        return dict(self.sent)


def particles_message(scan: dict[str, Any], res: ScanResult, stats: dict[str, Any]) -> dict[str, Any]:
    """The ``particles`` payload of a scan's result (without ``assoc``)."""
    return {
        "scan": scan["scan"],
        "step": scan["step"],
        "t": scan["t"],
        "poses": res.poses,
        "logw": res.logw,
        "ancestors": res.ancestors,
        "resampled": res.resampled,
        "neff": res.neff,
        "stats": stats,
    }


def scan_rows(scan_ids: np.ndarray, prior_ids: np.ndarray) -> np.ndarray | None:
    """Row of the scan holding each landmark of the prior (the last one if repeated); None if one is missing."""
    order = np.argsort(scan_ids, kind="stable")
    ordered = scan_ids[order]
    pos = np.searchsorted(ordered, prior_ids, side="right") - 1
    if len(prior_ids) and (len(ordered) == 0 or np.any(pos < 0) or np.any(ordered[np.maximum(pos, 0)] != prior_ids)):
        return None
    return order[pos]


def _accept(buffer: dict[int, Any], index: int, done_below: int, what: str) -> None:
    """Reject an input whose number was already processed or is already waiting."""
    if index < done_below or index in buffer:
        raise InputError(f"{what} {index} is a repeat (already processed or buffered)")
