"""Evaluator node: per-scan ``metrics`` and a final ``summary`` from truth, pose and map estimates.

Everything it publishes is a function of the recorded inputs only (no wall clock), so replay
reproduces it byte for byte; wall time and message counts are added to ``summary.json`` by the
launcher, which sees them.

Real data (an importer's truth stream carries ``valid``): steps whose truth is flagged invalid (a
Vicon gap) are not scored, and a scan at such a step gets no ``metrics`` message (its map estimate
still counts); the summary then adds ``steps_without_truth`` and the figures after a rigid
alignment of the map (``step.aligned_errors``). With a measurement gate it adds
``gated_measurements``, the sum of the mapper's per-scan ``gated`` counts. Simulated runs carry
neither, and their summaries are unchanged.

The smoother (``smoother=True``: ``swarmslam run --smoother``) adds its online and smoothed
figures under ``smoother`` in the summary, which then waits for its final path and map. With a
smoother variant (``--variant isam2|batch``) there is no pose filter or mapper: the per-scan
``metrics`` and the summary's top-level figures are the smoother's (``services/evaluator/smoother_eval.py``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from swarmslam.common.association import ML
from swarmslam.common.config import RunConfig
from swarmslam.common.intervals import split_steps
from swarmslam.common.models import sensor_poses
from swarmslam.common.node import InputError, Output
from swarmslam.common.topology import smoother_alone
from swarmslam.services.evaluator.association_eval import AssociationScorer, match_map
from swarmslam.services.evaluator.smoother_eval import SmootherScorer
from swarmslam.services.evaluator.step import (
    ErrorAccumulator,
    MapErrorTracker,
    aligned_errors,
    map_rmse,
    nees,
    pose_errors,
)


class EvaluatorNode:
    name = "evaluator"
    inputs = (
        "world",
        "truth",
        "scan",
        "pose",
        "map",
        "map_final",
        "particles",
        "end",
        "smoother_pose",
        "smoother_path",
        "smoother_map",
    )
    outputs = ("metrics", "summary")

    def __init__(self, cfg: RunConfig, smoother: bool = False) -> None:
        self.cfg = cfg
        self.alone = smoother_alone(cfg.filter.variant)  # the smoother alone: no pose filter, no mapper
        self.with_smoother = smoother or self.alone
        self.smoother: SmootherScorer | None = None
        self.truth_map: dict[int, np.ndarray] | None = None
        self.map_errors: MapErrorTracker | None = None
        self.r_true: list[float] | None = None
        self.truth: dict[int, np.ndarray | None] = {}  # None: the step has no valid truth
        self.truth_flagged = False  # the source says which steps have a valid truth (real data)
        self.steps_without_truth = 0
        self.path: list[tuple[np.ndarray, np.ndarray]] = []  # (estimate, truth) per scored step, real data only
        self.gated = 0
        self.poses: dict[int, dict[str, Any]] = {}
        self.maps: dict[int, dict[str, Any]] = {}
        self.scan_pose: dict[int, dict[str, Any] | None] = {}  # pose errors at each scan's step, by scan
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
        # unknown association (ml): the scans' true ids and the best particle's decisions by scan,
        # the final map's chunks
        self.ml = cfg.filter.association == ML
        self.scorer = AssociationScorer(cfg.filter.particles)
        self.scan_ids: dict[int, np.ndarray] = {}
        self.assoc: dict[int, tuple[int, np.ndarray]] = {}
        self.final_chunks: dict[int, dict[str, Any]] = {}
        self.final_count: int | None = None
        self.landmarks_now = 0
        self.truth_point: np.ndarray | None = None
        self.truth_heading = True

    @property
    def finished(self) -> bool:
        return self.done

    def handle(self, topic: str, msg: dict[str, Any]) -> list[Output]:
        return self.handle_many(topic, [msg])

    def handle_many(self, topic: str, msgs: list[dict[str, Any]]) -> list[Output]:
        """``handle`` of several messages of one topic, then one advance (the offline engine)."""
        for msg in msgs:
            self._take(topic, msg)
        return self._advance()

    def _take(self, topic: str, msg: dict[str, Any]) -> None:
        if topic == "world":
            self.truth_map = {int(i): p for i, p in zip(msg["ids"], msg["landmarks"], strict=True)}
            self.map_errors = MapErrorTracker(self.truth_map)
            r = msg.get("r_true")
            self.r_true = None if r is None else [float(np.sqrt(r[0, 0])), float(np.degrees(np.sqrt(r[1, 1])))]
            self.truth_point = msg.get("truth_point")  # the truth is of this point of the vehicle (GPS antenna)
            self.truth_heading = msg.get("truth_heading") is not False
            if self.with_smoother and self.smoother is None:
                self.smoother = SmootherScorer(self.truth_map, self.truth_point, self.ml)
        elif topic == "truth":
            self.truth_flagged = self.truth_flagged or msg.get("valid") is not None
            for m in split_steps(topic, msg):
                pose = None if m.get("valid") is False else m["pose"]
                if self.smoother is not None:
                    self.smoother.add_truth(m["step"], pose)
                if not self.alone:
                    self.truth[m["step"]] = pose
        elif topic.startswith("smoother_"):
            if self.smoother is None:
                raise InputError(
                    f"{topic} before the world, or from a smoother this evaluator does not score: start the evaluator "
                    "with --smoother (swarmslam run --smoother does)"
                )
            self.smoother.add(topic, msg)
        elif topic == "pose":
            for m in split_steps(topic, msg):
                self.poses[m["step"]] = m
        elif topic == "map":
            self.maps[msg["scan"]] = msg
        elif topic == "scan":
            if self.smoother is not None:
                self.smoother.add_scan(msg["step"])
            if self.ml and not self.alone:
                self._score(msg["scan"], ids=msg["ids"])
        elif topic == "map_final":
            self.final_chunks[msg["chunk"]] = msg
            self.final_count = msg["chunks"]
        elif topic == "particles":
            if len(msg["poses"]) != self.cfg.filter.particles:
                raise InputError(
                    f"particles message has {len(msg['poses'])} particles, this evaluator runs {self.cfg.filter.particles}"
                )
            if self.ml and msg.get("assoc") is not None:
                best = int(np.argmax(msg["logw"]))
                self._score(msg["scan"], assoc=(best, msg["assoc"][best]))
            st = msg["stats"]
            self.pso_fired += int(st.get("pso_iterations", 0) > 0)
            self.pso_iterations += int(st.get("pso_iterations", 0))
            self.resamples += int(msg["resampled"])
            self.particles_seen += 1
        elif topic == "end":
            self.end = msg

    def _advance(self) -> list[Output]:
        out: list[Output] = []
        if self.truth_map is None or self.done:
            return out
        if self.alone:
            return self._advance_smoother()
        if self.smoother is not None:
            self.smoother.score_online()
        while self.next_step in self.truth and self.next_step in self.poses:
            s = self.next_step
            p, t = self.poses.pop(s), self.truth.pop(s)
            if t is None:
                self._skip_step(p)
                continue
            pos, head = pose_errors(self._scored(p["mean"]), t)
            best, _ = pose_errors(self._scored(p["best"]), t)
            if not self.truth_heading:
                head = 0.0  # not scored: the summary reports no heading figures
            self.acc.add(pos, head, best)
            if self.truth_flagged:
                self.path.append((self._scored(p["mean"]), t))
            self.last_t = p["t"]
            self.next_step += 1
            if p["scans"] > self.scans_posed:  # the first pose after a scan is the scan's estimate
                self.scans_posed = p["scans"]
                value = nees(p["mean"], p["cov"], t) if self.truth_heading and self.truth_point is None else None
                self.acc.add_nees(value)
                self.scan_pose[p["scans"] - 1] = {"pos": pos, "head": head, "best": best, "nees": value}
        while self.next_scan in self.maps and self.next_scan in self.scan_pose:
            m, sp = self.maps.pop(self.next_scan), self.scan_pose.pop(self.next_scan)
            # every scan gets its metrics, without pose errors where its step has no truth: the
            # source paces itself on them, so a long gap in the reference must not hold it back
            out.append(("metrics", self._metrics(m, sp)))
            self.next_scan += 1
        e = self.end
        complete = e is not None and self.next_step > e["step"] and self.next_scan >= e["scans"]
        if self.ml:  # the final map, all its chunks, and every scan's association scored
            complete = complete and self.final_count is not None and len(self.final_chunks) == self.final_count
            complete = complete and not self.scan_ids and not self.assoc
        if self.smoother is not None:
            complete = complete and self.smoother.complete(e["scans"])
        if complete and self.particles_seen >= e["scans"]:  # every input counted: no race with the last ones
            self.done = True
            out.append(("summary", {"summary": self.summary()}))
        return out

    def _advance_smoother(self) -> list[Output]:
        """The smoother alone: metrics per online estimate, the summary once its final map is in."""
        sm = self.smoother
        assert sm is not None
        out: list[Output] = []
        for msg, err in sm.score_online():
            pos, head, value = (None, None, None) if err is None else err
            self.last_t = msg["t"]
            self.landmarks_now = msg["landmarks"]
            if err is not None:
                self.acc.add(pos, head, pos)
                self.acc.add_nees(value)
            else:
                self.steps_without_truth += 1
            out.append(
                (
                    "metrics",
                    {
                        "scan": msg["scan"],
                        "step": msg["step"],
                        "t": msg["t"],
                        "pos_err": pos,
                        "head_err_deg": None if head is None or not self.truth_heading else math.degrees(head),
                        "best_pos_err": pos,
                        "nees": value,
                        "map_rmse": None,
                        "landmarks": msg["landmarks"],
                    },
                )
            )
        e = self.end
        if e is not None and sm.complete(e["scans"]):
            self.done = True
            out.append(("summary", {"summary": self.smoother_summary()}))
        return out

    def _smoother_figures(self) -> dict[str, Any]:
        """The smoother's scores; without a true heading (GPS) no heading figure means anything."""
        assert self.smoother is not None
        s = self.smoother.summary()
        if not self.truth_heading:
            for k in ("online_rmse_heading_deg", "smoothed_rmse_heading_deg", "online_nees_pose_mean"):
                if k in s:
                    s[k] = None
        return s

    def smoother_summary(self) -> dict[str, Any]:
        """The summary of a smoother variant: the top-level figures are the smoother's at the scan
        times, online for isam2 and smoothed for batch; ``smoother`` holds all of them."""
        s = self._smoother_figures()
        smoothed = self.cfg.filter.variant == "batch"
        fc, sc = self.cfg.filter, self.cfg.scenario
        out: dict[str, Any] = {
            "rmse_position_m": s["smoothed_rmse_position_m"] if smoothed else s["online_rmse_position_m"],
            "rmse_heading_deg": s["smoothed_rmse_heading_deg"] if smoothed else s["online_rmse_heading_deg"],
            "final_position_error_m": self.acc.last_pos,
            "map_rmse_m": s["map_rmse_m"],
            "landmarks_mapped": s["landmarks_mapped"],
            "nees_pose_mean": s["online_nees_pose_mean"],
            "scans": self.smoother.next_scan,
            "steps": self.acc.n,
            "sim_time_s": self.last_t,
            "particles": None,
            "seed": self.cfg.seed,
            "variant": fc.variant,
            "association": fc.association,
            "scenario": sc.name,
            "world": self.cfg.world,
            "smoother": s,
        }
        if self.truth_flagged:
            out["steps_without_truth"] = self.steps_without_truth
        if not self.truth_heading:
            out["rmse_heading_deg"] = None
            out["truth_heading"] = False
        return out

    def _scored(self, pose: np.ndarray) -> np.ndarray:
        """The pose of the point the truth refers to: the vehicle's, or the truth point's (e.g. a GPS
        antenna mounted off the pose)."""
        return pose if self.truth_point is None else sensor_poses(pose, self.truth_point)

    def _skip_step(self, p: dict[str, Any]) -> None:
        """A step without valid truth: not scored; a scan at it gets no metrics."""
        self.steps_without_truth += 1
        self.last_t = p["t"]
        self.next_step += 1
        if p["scans"] > self.scans_posed:
            self.scans_posed = p["scans"]
            self.scan_pose[p["scans"] - 1] = None

    def _score(self, scan: int, ids: np.ndarray | None = None, assoc: tuple[int, np.ndarray] | None = None) -> None:
        """Score a scan's association once both its true ids and the best particle's decisions are in."""
        if ids is not None:
            self.scan_ids[scan] = ids
        if assoc is not None:
            self.assoc[scan] = assoc
        if scan in self.scan_ids and scan in self.assoc:
            true_ids = self.scan_ids.pop(scan)
            best, decided = self.assoc.pop(scan)
            if len(true_ids) != len(decided):
                raise InputError(
                    f"particles {scan} associate {len(decided)} observations, the scan has {len(true_ids)}"
                )
            self.scorer.add(scan, best, decided, true_ids)

    def _absorb_map(self, m: dict[str, Any]) -> None:
        if m.get("labels") is not None:  # ml: per-scan map errors need the final map (summary)
            self.landmarks_now = int(m["stats"].get("landmarks", len(m["labels"])))
            self.last_r = m["r"]
            return
        for i, mu in zip(m["ids"], m["mean"], strict=True):
            self.map_est[int(i)] = mu
        assert self.map_errors is not None
        self.map_errors.update(m["ids"], m["mean"])
        self.last_r = m["r"]
        self.gated += int(m["stats"].get("gated", 0))

    def _metrics(self, m: dict[str, Any], sp: dict[str, Any] | None) -> dict[str, Any]:
        """A scan's metrics; ``sp`` None (no truth at the scan's step): the pose errors are None."""
        self._absorb_map(m)
        assert self.map_errors is not None
        return {
            "scan": m["scan"],
            "step": m["step"],
            "t": m["t"],
            "pos_err": None if sp is None else sp["pos"],
            "head_err_deg": None if sp is None or not self.truth_heading else float(np.degrees(sp["head"])),
            "best_pos_err": None if sp is None else sp["best"],
            "nees": None if sp is None else sp["nees"],
            "map_rmse": None if self.ml else self.map_errors.rmse(),
            "landmarks": self.landmarks_now if self.ml else len(self.map_est),
        }

    def summary(self) -> dict[str, Any]:
        """The run's figures (deterministic: no wall time, no transport counters)."""
        rp, rh, rb = self.acc.rmse()
        fc, sc = self.cfg.filter, self.cfg.scenario
        nv = self.acc.nees_values
        assert self.truth_map is not None
        mr = map_rmse(self.map_est, self.truth_map)
        r = self.last_r
        out: dict[str, Any] = {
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
        if fc.gate_probability is not None:
            out["gated_measurements"] = self.gated
        if not self.truth_heading:  # GPS-like truth: positions only
            out["rmse_heading_deg"] = out["final_heading_error_deg"] = None
            out["truth_heading"] = False
        if self.ml:
            out.update(self._ml_summary())
        if self.smoother is not None:
            out["smoother"] = self._smoother_figures()
        if self.truth_flagged:
            out["steps_without_truth"] = self.steps_without_truth
            est = np.array([e for e, _ in self.path]).reshape(-1, 3)
            true = np.array([t for _, t in self.path]).reshape(-1, 3)
            out.update(aligned_errors(self.map_est, self.truth_map, est, true) or {})
            if not self.truth_heading and "aligned_rmse_heading_deg" in out:
                out["aligned_rmse_heading_deg"] = None
        return out

    def _ml_summary(self) -> dict[str, Any]:
        """The final map matched to the truth, and where the observations went (true ids known)."""
        assert self.truth_map is not None
        chunks = [self.final_chunks[c] for c in sorted(self.final_chunks)]
        labels = np.concatenate([c["labels"] for c in chunks]) if chunks else np.zeros(0, dtype=np.int64)
        mean = np.concatenate([c["mean"] for c in chunks]) if chunks else np.zeros((0, 2))
        matched = match_map(mean, self.truth_map)
        self.map_est = matched.pop("pairs")  # true id -> its matched estimate, for the aligned figures
        out: dict[str, Any] = {"association": ML, "final_map_labels": len(labels), **matched}
        if self.scorer.observations:
            out.update(self.scorer.summary(self.truth_map, labels))
        return out
