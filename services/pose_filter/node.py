"""Pose filter node: buffers controls, scans and map priors by number and runs the filter in order.

Per control step it publishes ``pose``; at each scan, once the scan and the mapper's map prior for
it are both in, it publishes ``particles`` (poses before resampling, log-weights, ancestors) and
then the step's ``pose`` (DESIGN.md §2, step 3).
"""

from __future__ import annotations

from typing import Any

from swarmslam.common.config import RunConfig
from swarmslam.common.models import MotionModel
from swarmslam.common.node import InputError, Output
from swarmslam.services.pose_filter.likelihood import ScanObservation
from swarmslam.services.pose_filter.step import PoseFilter, pose_estimate


class PoseFilterNode:
    name = "pose_filter"
    inputs = ("world", "control", "scan", "map_prior")
    outputs = ("particles", "pose")

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.pf: PoseFilter | None = None
        self.controls: dict[int, dict[str, Any]] = {}
        self.scans: dict[int, dict[str, Any]] = {}
        self.priors: dict[int, dict[str, Any]] = {}
        self.next_step = 1
        self.pending: dict[str, Any] | None = None  # control whose scan we wait for
        self.done = False

    @property
    def finished(self) -> bool:
        return self.done

    def handle(self, topic: str, msg: dict[str, Any]) -> list[Output]:
        if topic == "world":
            if self.pf is None:
                if msg["motion_model"] not in ("bicycle", "unicycle") or msg["wheelbase"] <= 0:
                    raise InputError(f"world names an unknown motion model {msg['motion_model']!r} or a bad wheelbase")
                motion = MotionModel(msg["motion_model"], msg["wheelbase"])
                self.pf = PoseFilter(self.cfg.filter, self.cfg.scenario, self.cfg.seed, msg["start_pose"], motion)
        elif topic == "control":
            _accept(self.controls, msg["step"], self.next_step, "control for step")
            self.controls[msg["step"]] = msg
        elif topic == "scan":
            _accept(self.scans, msg["scan"], self.pf.scans if self.pf else 0, "scan")
            self.scans[msg["scan"]] = msg
        elif topic == "map_prior":
            m = msg["mean"].shape[0]
            if m != self.cfg.filter.particles:
                raise InputError(f"map prior has {m} particles, this pose filter runs {self.cfg.filter.particles}")
            _accept(self.priors, msg["scan"], self.pf.scans if self.pf else 0, "map prior for scan")
            self.priors[msg["scan"]] = msg
        return self._advance()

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
                out.extend(self._scan(self.pending, self.scans.pop(k), self.priors.pop(k)))
                self.pending = None
                continue
            c = self.controls.pop(self.next_step, None)
            if c is None:
                break
            pf.predict(c["u"], c["dt"])
            self.next_step += 1
            if c["scan_follows"]:
                self.pending = c
                continue
            out.append(self._pose(c, pose_estimate(pf.poses, pf.logw)))
        return out

    def _pose(self, c: dict[str, Any], est: dict[str, Any]) -> Output:
        if c["last"]:
            self.done = True
        assert self.pf is not None
        return ("pose", {"step": c["step"], "t": c["t"], **est, "scans": self.pf.scans, "last": c["last"]})

    def _scan(self, c: dict[str, Any], scan: dict[str, Any], prior: dict[str, Any]) -> list[Output]:
        pf = self.pf
        assert pf is not None
        # inputs that passed every check on receipt but disagree with each other: the run is broken
        if scan["step"] != c["step"]:
            raise RuntimeError(f"scan {scan['scan']} is at step {scan['step']}, the control flagged step {c['step']}")
        if prior["step"] != scan["step"]:
            raise RuntimeError(f"map prior {prior['scan']} is for step {prior['step']}, scan is at {scan['step']}")
        index = {int(i): j for j, i in enumerate(scan["ids"])}
        try:
            rows = [index[int(i)] for i in prior["ids"]]
        except KeyError as exc:
            raise RuntimeError(f"map prior {prior['scan']} names landmark {exc} that the scan does not hold") from None
        obs = ScanObservation(scan["z"][rows], prior["mean"], prior["cov"], prior["r"])
        res = pf.update(obs, n_new=len(scan["ids"]) - len(rows))
        est = pose_estimate(res.poses, res.logw)
        particles = {
            "scan": scan["scan"],
            "step": scan["step"],
            "t": scan["t"],
            "poses": res.poses,
            "logw": res.logw,
            "ancestors": res.ancestors,
            "resampled": res.resampled,
            "neff": res.neff,
            "stats": res.stats,
        }
        return [("particles", particles), self._pose(c, est)]


def _accept(buffer: dict[int, Any], index: int, done_below: int, what: str) -> None:
    """Reject an input whose number was already processed or is already waiting."""
    if index < done_below or index in buffer:
        raise InputError(f"{what} {index} is a repeat (already processed or buffered)")
