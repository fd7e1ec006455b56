"""Evaluator node: per-scan ``metrics`` and a final ``summary`` from truth, pose and map estimates.

Everything it publishes is a function of the recorded inputs only (no wall clock), so replay
reproduces it byte for byte; wall time and message counts are added to ``summary.json`` by the
launcher, which sees them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarmslam.common.config import RunConfig
from swarmslam.common.node import Output
from swarmslam.services.evaluator.step import ErrorAccumulator, map_rmse, nees, pose_errors


class EvaluatorNode:
    name = "evaluator"
    inputs = ("world", "truth", "pose", "map", "particles", "end")
    outputs = ("metrics", "summary")

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.truth_map: dict[int, np.ndarray] | None = None
        self.r_true: list[float] | None = None
        self.truth: dict[int, np.ndarray] = {}
        self.poses: dict[int, dict[str, Any]] = {}
        self.maps: dict[int, dict[str, Any]] = {}
        self.scan_pose: dict[int, dict[str, Any]] = {}  # pose estimate at each scan's step, by scan
        self.map_est: dict[int, np.ndarray] = {}
        self.acc = ErrorAccumulator()
        self.next_step = 1
        self.next_scan = 0
        self.scans_posed = 0
        self.end: dict[str, Any] | None = None
        self.last_r: np.ndarray | None = None
        self.pso_fired = 0
        self.pso_iterations = 0
        self.resamples = 0
        self.particles_seen = 0
        self.done = False
        self.last_t = 0.0

    @property
    def finished(self) -> bool:
        return self.done

    def handle(self, topic: str, msg: dict[str, Any]) -> list[Output]:
        if topic == "world":
            self.truth_map = {int(i): p for i, p in zip(msg["ids"], msg["landmarks"], strict=True)}
            r = msg.get("r_true")
            self.r_true = None if r is None else [float(np.sqrt(r[0, 0])), float(np.degrees(np.sqrt(r[1, 1])))]
        elif topic == "truth":
            self.truth[msg["step"]] = msg["pose"]
        elif topic == "pose":
            self.poses[msg["step"]] = msg
        elif topic == "map":
            self.maps[msg["scan"]] = msg
        elif topic == "particles":
            st = msg["stats"]
            self.pso_fired += int(st.get("pso_iterations", 0) > 0)
            self.pso_iterations += int(st.get("pso_iterations", 0))
            self.resamples += int(msg["resampled"])
            self.particles_seen += 1
        elif topic == "end":
            self.end = msg
        return self._advance()

    def _advance(self) -> list[Output]:
        out: list[Output] = []
        if self.truth_map is None or self.done:
            return out
        while self.next_step in self.truth and self.next_step in self.poses:
            s = self.next_step
            p, t = self.poses.pop(s), self.truth.pop(s)
            pos, head = pose_errors(p["mean"], t)
            best, _ = pose_errors(p["best"], t)
            self.acc.add(pos, head, best)
            self.last_t = p["t"]
            self.next_step += 1
            if p["scans"] > self.scans_posed:  # the first pose after a scan is the scan's estimate
                self.scans_posed = p["scans"]
                value = nees(p["mean"], p["cov"], t)
                self.acc.add_nees(value)
                self.scan_pose[p["scans"] - 1] = {"pos": pos, "head": head, "best": best, "nees": value}
        while self.next_scan in self.maps and self.next_scan in self.scan_pose:
            out.append(("metrics", self._metrics(self.maps.pop(self.next_scan), self.scan_pose.pop(self.next_scan))))
            self.next_scan += 1
        e = self.end
        complete = e is not None and self.next_step > e["step"] and self.next_scan >= e["scans"]
        if complete and self.particles_seen >= e["scans"]:  # every input counted: no race with the last ones
            self.done = True
            out.append(("summary", {"summary": self.summary()}))
        return out

    def _metrics(self, m: dict[str, Any], sp: dict[str, Any]) -> dict[str, Any]:
        for i, mu in zip(m["ids"], m["mean"], strict=True):
            self.map_est[int(i)] = mu
        self.last_r = m["r"]
        assert self.truth_map is not None
        return {
            "scan": m["scan"],
            "step": m["step"],
            "t": m["t"],
            "pos_err": sp["pos"],
            "head_err_deg": float(np.degrees(sp["head"])),
            "best_pos_err": sp["best"],
            "nees": sp["nees"],
            "map_rmse": map_rmse(self.map_est, self.truth_map),
            "landmarks": len(self.map_est),
        }

    def summary(self) -> dict[str, Any]:
        """The run's figures (deterministic: no wall time, no transport counters)."""
        rp, rh, rb = self.acc.rmse()
        fc, sc = self.cfg.filter, self.cfg.scenario
        nv = self.acc.nees_values
        assert self.truth_map is not None
        mr = map_rmse(self.map_est, self.truth_map)
        r = self.last_r
        return {
            "rmse_position_m": rp,
            "rmse_heading_deg": float(np.degrees(rh)),
            "best_rmse_position_m": rb,
            "final_position_error_m": self.acc.last_pos,
            "final_heading_error_deg": float(np.degrees(self.acc.last_head)),
            "map_rmse_m": mr,
            "landmarks_mapped": len(self.map_est),
            "nees_pose_mean": float(np.mean(nv)) if nv else None,
            "nees_pose_median": float(np.median(nv)) if nv else None,
            "nees_undefined_scans": self.acc.nees_undefined,
            "scans": self.next_scan,
            "steps": self.acc.n,
            "sim_time_s": self.last_t,
            "particles": fc.particles,
            "seed": self.cfg.seed,
            "variant": fc.variant,
            "sampler": fc.sampler,
            "weighting": fc.weighting,
            "adapt_r": fc.adapt_r,
            "known_map": fc.known_map,
            "scenario": sc.name,
            "world": self.cfg.world,
            "resamples": self.resamples,
            "pso_fired_scans": self.pso_fired,
            "pso_iterations": self.pso_iterations,
            "r_final_sigma": None if r is None else [float(np.sqrt(r[0, 0])), float(np.degrees(np.sqrt(r[1, 1])))],
            "r_true_sigma": self.r_true,
        }
