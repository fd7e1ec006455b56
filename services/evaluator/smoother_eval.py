"""Scores the factor-graph smoother against the truth: its online and smoothed poses at the scan
times, and its final map (docs/architecture.md, "The smoother baseline"). No I/O.

The truth is kept only at scan steps (and at steps after the last scan seen, whose scan may still
come), so the store grows with the scans, not the control steps.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from swarmslam.common.models import sensor_poses
from swarmslam.services.evaluator.association_eval import match_map
from swarmslam.services.evaluator.step import map_rmse, nees, pose_errors


class SmootherScorer:
    """Collects the smoother's messages and the truth at its scans; ``summary`` gives the figures."""

    def __init__(self, truth_map: dict[int, np.ndarray], truth_point: np.ndarray | None, ml: bool) -> None:
        self.truth_map = truth_map
        self.truth_point = truth_point
        self.ml = ml
        self.truth: dict[int, np.ndarray | None] = {}  # by step: scan steps, and steps after the last scan seen
        self.scan_steps: set[int] = set()  # the steps scans were taken at
        self.last_scan_step = -1
        self.online: dict[int, dict[str, Any]] = {}  # smoother_pose by scan, not yet scored
        self.next_scan = 0
        self.sq_pos = 0.0
        self.sq_head = 0.0
        self.n = 0
        self.nees_values: list[float] = []
        self.path: dict[int, dict[str, Any]] = {}
        self.path_chunks: int | None = None
        self.map: dict[int, dict[str, Any]] = {}
        self.map_chunks: int | None = None

    # -- inputs ---------------------------------------------------------------------------------
    def add_truth(self, step: int, pose: np.ndarray | None) -> None:
        if step in self.scan_steps or step > self.last_scan_step:
            self.truth[step] = pose

    def add_scan(self, step: int) -> None:
        self.scan_steps.add(step)
        for s in [s for s in self.truth if self.last_scan_step < s < step]:
            del self.truth[s]  # between two scans: never scored
        self.last_scan_step = max(self.last_scan_step, step)

    def add(self, topic: str, msg: dict[str, Any]) -> None:
        if topic == "smoother_pose":
            self.online[msg["scan"]] = msg
        elif topic == "smoother_path":
            self.path[msg["chunk"]] = msg
            self.path_chunks = msg["chunks"]
        elif topic == "smoother_map":
            self.map[msg["chunk"]] = msg
            self.map_chunks = msg["chunks"]

    # -- scoring --------------------------------------------------------------------------------
    def _scored(self, pose: np.ndarray) -> np.ndarray:
        return pose if self.truth_point is None else sensor_poses(pose, self.truth_point)

    def score_online(self) -> list[tuple[dict[str, Any], tuple[float, float, float | None] | None]]:
        """Score the online estimates whose truth is in, in scan order: (message, (position error,
        heading error, NEES) or None where the scan's step has no valid truth)."""
        out = []
        while self.next_scan in self.online:
            msg = self.online[self.next_scan]
            if msg["step"] not in self.truth:
                break
            del self.online[self.next_scan]
            t = self.truth[msg["step"]]
            if t is None:
                out.append((msg, None))
            else:
                pos, head = pose_errors(self._scored(msg["pose"]), t)
                value = nees(msg["pose"], msg["cov"], t) if self.truth_point is None else None
                self.sq_pos += pos * pos
                self.sq_head += head * head
                self.n += 1
                if value is not None:
                    self.nees_values.append(value)
                out.append((msg, (pos, head, value)))
            self.next_scan += 1
        return out

    def complete(self, scans: int) -> bool:
        """Whether every one of ``scans`` online estimates is scored and the final path and map are in."""
        return (
            self.next_scan >= scans
            and self.path_chunks is not None
            and len(self.path) == self.path_chunks
            and self.map_chunks is not None
            and len(self.map) == self.map_chunks
        )

    def summary(self) -> dict[str, Any]:
        """Online and smoothed RMS errors at the scan times, the map's RMS error, the batch fit."""
        paths = [self.path[c] for c in sorted(self.path)]
        maps = [self.map[c] for c in sorted(self.map)]
        sq_pos = sq_head = 0.0
        n = 0
        for chunk in paths:
            for step, pose in zip(chunk["steps"].tolist(), chunk["poses"], strict=True):
                t = self.truth.get(step)
                if t is None:
                    continue
                pos, head = pose_errors(self._scored(pose), t)
                sq_pos += pos * pos
                sq_head += head * head
                n += 1
        ids = np.concatenate([m["ids"] for m in maps]) if maps else np.zeros(0, dtype=np.int64)
        mean = np.concatenate([m["mean"] for m in maps]) if maps else np.zeros((0, 2))
        stats = maps[0]["stats"] if maps else {}
        out: dict[str, Any] = {
            "final": paths[0]["final"] if paths else None,
            "online_rmse_position_m": math.sqrt(self.sq_pos / self.n) if self.n else None,
            "online_rmse_heading_deg": math.degrees(math.sqrt(self.sq_head / self.n)) if self.n else None,
            "online_nees_pose_mean": float(np.mean(self.nees_values)) if self.nees_values else None,
            "smoothed_rmse_position_m": math.sqrt(sq_pos / n) if n else None,
            "smoothed_rmse_heading_deg": math.degrees(math.sqrt(sq_head / n)) if n else None,
            "scans_scored": n,
            "landmarks_mapped": len(ids),
            "chi2": stats.get("chi2"),
            "dof": stats.get("dof"),
            "chi2_per_dof": stats["chi2"] / stats["dof"] if stats.get("dof") else None,
            "batch_iterations": stats.get("iterations"),
        }
        if self.ml:
            matched = match_map(mean, self.truth_map)
            matched.pop("pairs")
            out["map_rmse_m"] = matched.get("map_rmse_m")
            out["map_match"] = matched
        else:
            out["map_rmse_m"] = map_rmse({int(i): m for i, m in zip(ids.tolist(), mean, strict=True)}, self.truth_map)
        return out
