"""Mapper node: publishes the map prior for each scan, then updates the maps with the particles.

Scan k: once the maps hold scan k-1's update, publish ``map_prior`` k (every particle's EKFs of
the landmarks scan k re-observes, and the current R); when ``particles`` k arrives, update those
EKFs from each particle's pose, add new landmarks, adapt R, reorder by the ancestors, and publish
``map`` k (docs/architecture.md, "The per-scan handshake", steps 2 and 4).

Keyframes (common/runtime/resume.py): right after every K-th scan's ``map`` (``RunConfig.keyframe_every``)
it also publishes ``keyframe/mapper``, its whole state at that point: every particle's landmark
means (M, N, 2) and covariances (M, N, 2, 2) with the landmark ids (N,) in slot order and the
arrays' capacity, the R adaptation's state (``adapter.state()``: R, the innovation window and
pairing memory, the ANFIS parameters), the prior weights (M,) and the next scan. Left out: the
inputs not yet consumed (timing-dependent; a resumed mapper is fed every message after the
``inputs`` sequence numbers again) and the run's length from ``end`` (replayed whole).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common import state as saved
from swarmslam.common.association import ML, filter_scan
from swarmslam.common.config import RunConfig
from swarmslam.common.messages import MAP_CHUNK, keyframe_topic
from swarmslam.common.models import gate_threshold, sensor_poses
from swarmslam.common.node import InputError, Output, count_outputs, resumed_counts, sent_with
from swarmslam.services.mapper.adapt_r import make_adapter
from swarmslam.services.mapper.associated_maps import AssociatedMaps, Prior
from swarmslam.services.mapper.ekf import EkfUpdate
from swarmslam.services.mapper.step import LandmarkMaps, gate_counts


class MapperNode:
    name = "mapper"
    inputs = ("world", "scan", "particles", "end")
    outputs = ("map_prior", "map", "map_final", keyframe_topic("mapper"))

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.maps: LandmarkMaps | None = None
        self.adapter = make_adapter(cfg.filter.adapt_r, cfg.scenario.r_filter(), cfg.filter)
        self.gate = gate_threshold(cfg.filter.gate_probability)
        self.scans: dict[int, dict[str, Any]] = {}
        self.particles: dict[int, dict[str, Any]] = {}
        self.k = 0
        self.prior_sent = False
        m = cfg.filter.particles
        self.w_prior = np.full(m, 1.0 / m)  # particle weights before the next scan's likelihood
        self.total_scans: int | None = None
        self.consumed: dict[str, int] = {}  # input topic -> seq of the last message the state includes
        self.sent: dict[str, int] = {}  # output topic -> messages produced
        # unknown association (ml): per-particle maps, each particle's pose after the last scan,
        # the prior sent for the scan in progress, the particle whose map the final map is
        self.ml = cfg.filter.association == ML
        self.amaps: AssociatedMaps | None = None
        self.last_poses: np.ndarray | None = None
        self.prior: Prior | None = None
        self.best = 0
        self.final_sent = False
        self.sensor_offset: np.ndarray | None = None  # the sensor's mount (world message); None: at the pose

    @property
    def finished(self) -> bool:
        return self.total_scans is not None and self.k >= self.total_scans

    def handle(self, topic: str, msg: dict[str, Any]) -> list[Output]:
        if topic == "world":
            if self.maps is None:
                self.maps = LandmarkMaps(self.cfg.filter.particles)
                if self.cfg.filter.known_map:
                    self.maps.add_known(msg["ids"], msg["landmarks"])
                off = msg.get("sensor_offset")
                self.sensor_offset = None if off is None or not np.any(off != 0.0) else off
                if self.ml:
                    self.amaps = AssociatedMaps(self.cfg.filter.particles)
                    self.last_poses = np.tile(msg["start_pose"], (self.cfg.filter.particles, 1))
        elif topic == "scan":
            if msg["scan"] < self.k or msg["scan"] in self.scans:
                raise InputError(f"scan {msg['scan']} is a repeat (already processed or buffered)")
            self.scans[msg["scan"]] = filter_scan(msg, self.cfg.filter.association, self.cfg.scenario.sensor_yaw_deg)
        elif topic == "particles":
            m = msg["poses"].shape[0]
            if m != self.cfg.filter.particles:
                raise InputError(f"particles message has {m} particles, this mapper runs {self.cfg.filter.particles}")
            if msg["scan"] < self.k or msg["scan"] in self.particles:
                raise InputError(f"particles for scan {msg['scan']} are a repeat (already processed or buffered)")
            if np.any(msg["ancestors"] < 0) or np.any(msg["ancestors"] >= m):
                raise InputError("particles message has ancestor indices out of range")
            if self.ml and msg.get("assoc") is None:
                raise InputError("particles message has no association, and this mapper runs --association ml")
            self.particles[msg["scan"]] = msg
        elif topic == "end":
            self.total_scans = msg["scans"]
        return count_outputs(self.sent, self._advance())

    def _advance(self) -> list[Output]:
        out: list[Output] = []
        maps = self.maps
        if maps is None:
            return out
        while True:
            scan = self.scans.get(self.k)
            if scan is None:
                break
            if not self.prior_sent and self.ml:
                out.append(("map_prior", self._ml_prior(scan)))
                self.prior_sent = True
            if not self.prior_sent:
                known, _ = maps.split(scan["ids"])
                ids = scan["ids"][known]
                mean, cov = maps.gather(ids)
                out.append(
                    (
                        "map_prior",
                        {
                            "scan": self.k,
                            "step": scan["step"],
                            "t": scan["t"],
                            "ids": ids,
                            "mean": mean,
                            "cov": cov,
                            "r": self.adapter.r.copy(),
                        },
                    )
                )
                self.prior_sent = True
            p = self.particles.pop(self.k, None)
            if p is None:
                break
            scan = self.scans.pop(self.k)
            out.append(("map", self._ml_update(scan, p) if self.ml else self._update(scan, p)))
            self.consumed.update(scan=scan["seq"], particles=p["seq"])
            self.k += 1
            self.prior_sent = False
            every = self.cfg.keyframe_every
            if every and self.k % every == 0:
                out.append((keyframe_topic(self.name), self._keyframe(scan, sent_with(self.sent, out))))
        if self.ml and self.finished and not self.final_sent:
            out.extend(("map_final", chunk) for chunk in self._final_map())
            self.final_sent = True
        return out

    # -- unknown association ------------------------------------------------------------------
    def _prior_radius(self) -> float:
        mount = 0.0 if self.sensor_offset is None else float(np.hypot(*self.sensor_offset))
        return self.cfg.scenario.max_range + mount + self.cfg.filter.prior_margin_m

    def _ml_prior(self, scan: dict[str, Any]) -> dict[str, Any]:
        """Every particle's landmarks near its pose after the last scan: max range plus a margin, plus
        the drift a landmark out of sight for Δt may have accumulated (``prior_drift_sigmas`` times
        ``association_drift`` · √Δt, at most ``prior_drift_max_m``), so that a loop closure finds it."""
        assert self.amaps is not None and self.last_poses is not None
        f = self.cfg.filter
        self.prior = self.amaps.prior(
            self.last_poses,
            self._prior_radius(),
            t=float(scan["t"]),
            grow=f.prior_drift_sigmas * f.association_drift,
            cap=f.prior_drift_max_m,
        )
        return {
            "scan": self.k,
            "step": scan["step"],
            "t": scan["t"],
            "labels": self.prior.labels,
            "mean": self.prior.mean,
            "cov": self.prior.cov,
            "seen": self.prior.seen,
            "r": self.adapter.r.copy(),
        }

    def _ml_update(self, scan: dict[str, Any], p: dict[str, Any]) -> dict[str, Any]:
        """Apply the pose filter's association, adapt R on the best particle's pairs, publish its map."""
        amaps, prior = self.amaps, self.prior
        assert amaps is not None and prior is not None
        if p["step"] != scan["step"]:
            raise RuntimeError(f"particles {p['scan']} are for step {p['step']}, scan is at {scan['step']}")
        f, sc = self.cfg.filter, self.cfg.scenario
        r = self.adapter.r.copy()
        assoc, poses = p["assoc"], p["poses"]
        if assoc.shape[1] != len(scan["z"]):
            raise RuntimeError(
                f"particles {p['scan']} associate {assoc.shape[1]} observations, the scan has {len(scan['z'])}"
            )
        try:
            applied = amaps.apply(
                prior,
                assoc,
                sensor_poses(poses, self.sensor_offset),
                scan["z"],
                r,
                scan["scan"],
                t=float(scan["t"]),
                hit=f.evidence_hit,
                miss=f.evidence_miss,
                max_range=sc.max_range if f.evidence_range_m is None else min(sc.max_range, f.evidence_range_m),
                fov_deg=sc.fov_deg,
                fov_yaw_deg=sc.sensor_yaw_deg,
                view_margin=f.evidence_view_margin_m,
                agreed=p.get("agreed"),
            )
        except ValueError as exc:
            raise RuntimeError(f"particles {p['scan']}: {exc}") from None
        best = int(np.argmax(p["logw"]))
        stats: dict[str, Any] = {
            "reobserved": int(applied.associated[best]),
            "new": int(applied.new[best]),
            "rejected": int(applied.rejected[best]),
            "removed": int(applied.removed[best]),
            "associated_total": int(applied.associated.sum()),
            "new_total": int(applied.new.sum()),
            "rejected_total": int(applied.rejected.sum()),
            "removed_total": int(applied.removed.sum()),
        }
        # the R adaptation sees one particle's associated pairs: the one of highest weight before this
        # scan (the best after it would be chosen for its small innovations, and bias R low)
        mine = applied.rows == int(np.argmax(self.w_prior))
        if mine.any():
            n = int(mine.sum())
            upd = EkfUpdate(
                np.zeros((1, n, 2)),
                np.zeros((1, n, 2, 2)),
                applied.innovation[mine][None],
                applied.s[mine][None],
                applied.hph[mine][None],
            )
            set_context = getattr(self.adapter, "set_context", None)
            if set_context is not None:
                set_context(scan["scan"], applied.labels[mine], np.ones(1))
            _, astats = self.adapter.update(upd, np.ones(1))
            stats.update(astats)
        near = amaps.particle_map(best, poses, self._prior_radius())
        stats["landmarks"] = int(amaps.sizes()[best])
        w = fm.exp(p["logw"])
        self.w_prior = np.full_like(w, 1.0 / len(w)) if p["resampled"] else w
        if p["resampled"]:
            amaps.reorder(p["ancestors"])
            self.last_poses = poses[p["ancestors"]]
            self.best = int(np.flatnonzero(p["ancestors"] == best)[0]) if np.any(p["ancestors"] == best) else 0
        else:
            self.last_poses = poses.copy()
            self.best = best
        return {
            "scan": scan["scan"],
            "step": scan["step"],
            "t": scan["t"],
            "labels": near["labels"],
            "particle": best,
            "mean": near["mean"],
            "cov": near["cov"],
            "r": self.adapter.r.copy(),
            "stats": stats,
        }

    def _final_map(self) -> list[dict[str, Any]]:
        """The final map: the last best particle's confirmed landmarks (evidence at least
        ``evidence_confirm``), in chunks of at most MAP_CHUNK landmarks."""
        assert self.amaps is not None
        whole = self.amaps.particle_map(self.best)
        keep = whole["evidence"] >= self.cfg.filter.evidence_confirm  # tentative landmarks are not the map
        whole = {k: v[keep] for k, v in whole.items()}
        n = len(whole["labels"])
        chunks = max(1, -(-n // MAP_CHUNK))
        out = []
        for c in range(chunks):
            sl = slice(c * MAP_CHUNK, (c + 1) * MAP_CHUNK)
            out.append(
                {
                    "scan": self.k - 1,
                    "chunk": c,
                    "chunks": chunks,
                    "particle": self.best,
                    "labels": whole["labels"][sl],
                    "mean": whole["mean"][sl],
                    "cov": whole["cov"][sl],
                    "evidence": whole["evidence"][sl],
                }
            )
        return out

    def _update(self, scan: dict[str, Any], p: dict[str, Any]) -> dict[str, Any]:
        maps = self.maps
        assert maps is not None
        if p["step"] != scan["step"]:  # both passed their checks on receipt: the run is broken
            raise RuntimeError(f"particles {p['scan']} are for step {p['step']}, scan is at {scan['step']}")
        r = self.adapter.r.copy()
        known, new = maps.split(scan["ids"])
        w = fm.exp(p["logw"])
        sensor = sensor_poses(p["poses"], self.sensor_offset)
        stats: dict[str, Any] = {"reobserved": int(len(known)), "new": int(len(new)), "landmarks": maps.size}
        if len(known):
            kid = scan["ids"][known]
            upd = maps.update(kid, sensor, scan["z"][known], r, self.gate)
            if upd.fused is not None:
                stats.update(gate_counts(upd, w))
            set_context = getattr(self.adapter, "set_context", None)
            if set_context is not None:  # rules that pair a landmark's innovations across scans (anfis_r)
                set_context(scan["scan"], kid, self.w_prior)
            # the R adaptation sees every innovation, gated or not: choosing its samples by a gate
            # that depends on R would feed back (a shrinking R gates more, which shrinks R); the
            # paired statistic drops outliers by its own robust scale (anfis_r)
            _, astats = self.adapter.update(upd, w)
            stats.update(astats)
        if len(new):
            maps.add_observed(scan["ids"][new], sensor, scan["z"][new], r)
        stats["landmarks"] = maps.size
        ids = scan["ids"]
        mean, cov = maps.estimate(ids, w) if len(ids) else (np.zeros((0, 2)), np.zeros((0, 2, 2)))
        if p["resampled"]:
            maps.reorder(p["ancestors"])
        self.w_prior = np.full_like(w, 1.0 / len(w)) if p["resampled"] else w
        return {
            "scan": scan["scan"],
            "step": scan["step"],
            "t": scan["t"],
            "ids": ids,
            "mean": mean,
            "cov": cov,
            "r": self.adapter.r.copy(),
            "stats": stats,
        }

    # -- keyframes ----------------------------------------------------------------------------
    def _keyframe(self, scan: dict[str, Any], sent: dict[str, int]) -> dict[str, Any]:
        """The state right after the map update of ``scan`` (see the module docstring)."""
        maps = self.maps
        assert maps is not None
        st = maps.state()
        return {
            "service": self.name,
            "scan": scan["scan"],
            "step": scan["step"],
            "t": scan["t"],
            "inputs": dict(self.consumed),
            "sent": sent,
            "state": {
                "landmark_ids": st["ids"],
                "means": st["means"],
                "covs": st["covs"],
                "capacity": maps.capacity,
                "adapter": self.adapter.state(),
                "w_prior": self.w_prior.copy(),
                "next_scan": self.k,
                **(self._ml_state() if self.ml else {}),
            },
        }

    def _ml_state(self) -> dict[str, Any]:
        assert self.amaps is not None and self.last_poses is not None
        return {"associated": self.amaps.state(), "last_poses": self.last_poses.copy(), "best": self.best}

    def restore(self, keyframe: dict[str, Any]) -> dict[str, int]:
        """Continue from ``keyframe`` (after the world message); return the output counts to stamp on from.

        Inputs still buffered are dropped: the resumed node is fed again every message after the
        keyframe's ``inputs``. Raises StateError (a ValueError) for a state that does not fit.
        """
        if self.maps is None:
            raise InputError("a mapper restores a keyframe only after the world message")
        st, m = keyframe["state"], self.cfg.filter.particles
        sizes: dict[str, int] = {}
        ids = saved.array(st, "landmark_ids", "i8", "N", sizes=sizes)
        means = saved.array(st, "means", "f8", m, "N", 2, sizes=sizes)
        covs = saved.array(st, "covs", "f8", m, "N", 2, 2, sizes=sizes)
        capacity = saved.integer(st, "capacity", max(1, len(ids)))
        w_prior = saved.array(st, "w_prior", "f8", m)
        next_scan = saved.integer(st, "next_scan")
        if next_scan != keyframe["scan"] + 1 or len(set(ids.tolist())) != len(ids):
            raise saved.StateError(f"keyframe of scan {keyframe['scan']} is inconsistent (next scan, landmark ids)")
        self.adapter.load_state(saved.field(st, "adapter"))
        maps = LandmarkMaps(m, capacity)
        maps.insert(ids, means, covs)
        self.maps = maps
        if self.ml:
            a = saved.field(st, "associated")
            labels = saved.array(a, "labels", "i8", m, "C", sizes=sizes)
            amaps = AssociatedMaps(m, max(1, labels.shape[1]))
            amaps.load(
                labels,
                saved.array(a, "means", "f8", m, "C", 2, sizes=sizes),
                saved.array(a, "covs", "f8", m, "C", 2, 2, sizes=sizes),
                saved.array(a, "evidence", "f8", m, "C", sizes=sizes),
                saved.array(a, "seen", "f8", m, "C", sizes=sizes),
                saved.optional_number(a, "last_t"),
            )
            self.amaps = amaps
            self.last_poses = saved.array(st, "last_poses", "f8", m, 3)
            self.best = saved.integer(st, "best")
            self.prior, self.final_sent = None, False
        self.w_prior, self.k, self.prior_sent = w_prior, next_scan, False
        self.scans, self.particles = {}, {}
        self.consumed, self.sent = resumed_counts(keyframe, self)
        return dict(self.sent)
