"""Simulator step: steer the true vehicle along the waypoints, emit noisy controls and scans.

A port of Tim Bailey's ``compute_steering``, ``vehicle_model``, ``get_observations`` and noise
functions. The vehicle is steered from its true pose with noise-free controls; noise goes only
into what the filter sees. Pure: no I/O, no wall clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common.config import Scenario
from swarmslam.common.models import sensor_poses, turned_poses
from swarmslam.common.rng import SIM_CONTROL, SIM_DETECTION, SIM_SCAN, step_rng
from swarmslam.common.world import World

Output = tuple[str, dict[str, Any]]
ORBIT_LIMIT_M = 2000.0  # driving this far without reaching the next waypoint means the path is unreachable


def _pi_to_pi(a: float) -> float:
    a = math.fmod(a, 2 * math.pi)
    if a < 0:
        a += 2 * math.pi
    return a - 2 * math.pi if a > math.pi else a


def compute_steering(
    x: tuple[float, float, float],
    wp: np.ndarray,
    iwp: int,
    min_d: float,
    g: float,
    rate_g: float,
    max_g: float,
    dt: float,
) -> tuple[float, int]:
    """New steer angle and waypoint index (-1 once the last waypoint is reached), as Bailey's."""
    cx, cy = wp[iwp]
    if (cx - x[0]) ** 2 + (cy - x[1]) ** 2 < min_d**2:
        iwp += 1
        if iwp >= len(wp):
            return g, -1
        cx, cy = wp[iwp]
    dg = _pi_to_pi(math.atan2(cy - x[1], cx - x[0]) - x[2] - g)
    max_delta = rate_g * dt
    if abs(dg) > max_delta:
        dg = math.copysign(max_delta, dg)
    g += dg
    if abs(g) > max_g:
        g = math.copysign(max_g, g)
    return g, iwp


def visible(pose: np.ndarray, lm: np.ndarray, max_range: float, fov_deg: float) -> np.ndarray:
    """Indices of landmarks in the forward field of view within range (Bailey's test at 180°)."""
    dx = lm[:, 0] - pose[0]
    dy = lm[:, 1] - pose[1]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    ok = (np.abs(dx) < max_range) & (np.abs(dy) < max_range) & (dx * dx + dy * dy < max_range**2)
    if fov_deg >= 360.0:
        return np.flatnonzero(ok)
    if fov_deg == 180.0:
        ok &= dx * c + dy * s > 0
    else:
        rel = fm.arctan2(dy, dx) - pose[2]
        rel = np.mod(rel + np.pi, 2 * np.pi) - np.pi
        ok &= np.abs(rel) < np.deg2rad(fov_deg) / 2
    return np.flatnonzero(ok)


@dataclass
class SimState:
    """Everything the simulator carries from one control step to the next."""

    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    steer: float = 0.0
    iwp: int = 0
    loops_left: int = 2
    step: int = 0
    scans: int = 0
    done: bool = False
    since_waypoint: int = 0


class Simulator:
    """Deterministic simulator: ``step()`` advances one control period and returns its messages."""

    def __init__(self, world: World, scenario: Scenario, seed: int) -> None:
        if len(world.waypoints) == 0:
            raise ValueError(f"world {world.name!r} has no waypoints: the simulator needs a path to follow")
        self.world = world
        self.sc = scenario
        self.seed = int(seed)
        self.state = SimState(loops_left=scenario.loops)
        self.sq = np.sqrt(np.diag(scenario.q_true()))
        self.sr = np.sqrt(np.diag(scenario.r_true()))
        mount = (scenario.sensor_ahead, scenario.sensor_left)
        self.mount = None if mount == (0.0, 0.0) else np.array(mount, dtype=np.float64)

    def world_message(self) -> dict[str, Any]:
        w, sc = self.world, self.sc
        return {
            "name": w.name,
            "landmarks": w.landmarks,
            "ids": w.landmark_ids,
            "waypoints": w.waypoints,
            "start_pose": np.zeros(3),
            "motion_model": sc.motion_model,
            "wheelbase": float(sc.wheelbase),
            "r_true": sc.r_true(),
            **({"sensor_offset": self.mount} if self.mount is not None else {}),
        }

    def step(self) -> list[Output]:
        """One control step: move the true vehicle, then emit truth, control and maybe a scan."""
        st, sc = self.state, self.sc
        if st.done:
            raise RuntimeError("simulator already finished")
        g, iwp = compute_steering(
            st.pose,
            self.world.waypoints,
            st.iwp,
            sc.at_waypoint,
            st.steer,
            math.radians(sc.steer_rate_deg),
            math.radians(sc.max_steer_deg),
            sc.dt,
        )
        if iwp == -1 and st.loops_left > 1:
            iwp, st.loops_left = 0, st.loops_left - 1
        st.since_waypoint = 0 if iwp != st.iwp else st.since_waypoint + 1
        if st.since_waypoint * sc.dt * sc.speed > ORBIT_LIMIT_M:
            raise ValueError(
                f"the vehicle has driven {ORBIT_LIMIT_M:.0f} m without reaching waypoint {iwp} of world "
                f"{self.world.name!r}: it is probably circling it (turning radius "
                f"{sc.wheelbase / math.tan(math.radians(sc.max_steer_deg)):.1f} m); space the waypoints further apart"
            )
        x, y, phi = st.pose
        vdt = sc.speed * sc.dt
        st.pose = (
            x + vdt * math.cos(g + phi),
            y + vdt * math.sin(g + phi),
            _pi_to_pi(phi + vdt * math.sin(g) / sc.wheelbase),
        )
        st.steer, st.iwp = g, iwp
        st.step += 1
        st.done = iwp == -1
        t = st.step * sc.dt
        noise = step_rng(self.seed, SIM_CONTROL, st.step).standard_normal(2) * self.sq
        scan_now = st.step % sc.scan_every == 0
        pose = np.array(st.pose)
        out: list[Output] = [
            ("truth", {"step": st.step, "t": t, "pose": pose}),
            (
                "control",
                {
                    "step": st.step,
                    "t": t,
                    "dt": sc.dt,
                    "u": np.array([sc.speed, g]) + noise,
                    "scan_follows": scan_now,
                    "last": st.done,
                },
            ),
        ]
        if scan_now:
            out.append(("scan", self._scan(pose, t)))
        return out

    def _scan(self, pose: np.ndarray, t: float) -> dict[str, Any]:
        st, sc, w = self.state, self.sc, self.world
        pose = turned_poses(sensor_poses(pose, self.mount), sc.sensor_yaw_deg)  # from its mount, facing its yaw
        idx = visible(pose, w.landmarks, sc.max_range, sc.fov_deg)
        lm = w.landmarks[idx]
        dx, dy = lm[:, 0] - pose[0], lm[:, 1] - pose[1]
        n = len(idx)
        rng = step_rng(self.seed, SIM_SCAN, st.step)
        z = np.empty((n, 2))
        z[:, 0] = np.sqrt(dx * dx + dy * dy) + rng.standard_normal(n) * self.sr[0]
        b = fm.arctan2(dy, dx) - pose[2] + rng.standard_normal(n) * self.sr[1]
        z[:, 1] = np.mod(b + np.pi, 2 * np.pi) - np.pi
        ids = w.landmark_ids[idx].astype(np.int64)
        if sc.detection_probability < 1.0 or sc.clutter_rate > 0.0:
            ids, z = self._detections(ids, z, step_rng(self.seed, SIM_DETECTION, st.step))
        msg = {"scan": st.scans, "step": st.step, "t": t, "ids": ids, "z": z}
        st.scans += 1
        return msg

    def _detections(self, ids: np.ndarray, z: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Drop each detection with probability 1 - detection_probability, add Poisson(clutter_rate)
        false ones (id -1) uniform over the sensor's field, and shuffle, so order tells nothing."""
        sc = self.sc
        keep = rng.random(len(ids)) < sc.detection_probability
        n = int(rng.poisson(sc.clutter_rate)) if sc.clutter_rate > 0.0 else 0
        half = math.radians(min(sc.fov_deg, 360.0)) / 2.0
        fake = np.empty((n, 2))
        fake[:, 0] = sc.max_range * np.sqrt(rng.random(n))  # uniform over the field's area
        fake[:, 1] = rng.uniform(-half, half, n)
        all_ids = np.concatenate([ids[keep], np.full(n, -1, dtype=np.int64)])
        all_z = np.concatenate([z[keep], fake])
        order = rng.permutation(len(all_ids))
        return all_ids[order], all_z[order]
