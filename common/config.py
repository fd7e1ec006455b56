"""Run configuration: scenario (the world's physics and noise), filter variant, and run settings.

Everything that decides a run's output lives in :class:`RunConfig`, which round-trips through a
plain dict (JSON, msgpack, MCAP metadata) so that a recording carries what is needed to replay it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

SCENARIO_PACKAGE = "swarmslam.common.scenarios"


@dataclass(frozen=True)
class Scenario:
    """Vehicle, sensor and noise parameters (Bailey's defaults unless a preset says otherwise)."""

    name: str = "bailey"
    description: str = ""
    motion_model: str = "bicycle"
    speed: float = 3.0
    wheelbase: float = 4.0
    max_steer_deg: float = 30.0
    steer_rate_deg: float = 20.0
    dt: float = 0.025
    scan_every: int = 8
    max_range: float = 30.0
    fov_deg: float = 180.0
    at_waypoint: float = 1.0
    loops: int = 2
    sigma_v: float = 0.3
    sigma_steer_deg: float = 3.0
    sigma_r: float = 0.1
    sigma_b_deg: float = 1.0
    filter_sigma_r: float | None = None
    filter_sigma_b_deg: float | None = None
    filter_sigma_v: float | None = None
    filter_sigma_steer_deg: float | None = None
    # Odometry noise per unit time, for wheeled robots driven by (v, omega) commands at irregular
    # intervals (MRCLAM): displacement in m/√s and heading in deg/√s, so that the pose error of an
    # interval dt has variance sigma² dt whatever the control rate. When both are set they replace
    # sigma_v and sigma_steer_deg in the filter (see q_rate), applied only while a command is non-zero.
    sigma_displacement: float | None = None
    sigma_turn_deg: float | None = None
    # Calibration of the commanded controls: the filter predicts with (speed_scale · u0, turn_scale · u1
    # + steer_offset_deg), the offset a steering sensor's zero error (car models only).
    speed_scale: float = 1.0
    turn_scale: float = 1.0
    steer_offset_deg: float = 0.0
    # Detections (simulator): each landmark in view is detected with this probability, and each scan
    # adds Poisson(clutter_rate) false detections, uniform over the sensor's field, with id -1.
    detection_probability: float = 1.0
    clutter_rate: float = 0.0
    # The sensor's mount in the vehicle frame (m ahead, m left, and its yaw in degrees left of the
    # vehicle's heading); the simulator observes from there, the filters add the yaw to every bearing.
    sensor_ahead: float = 0.0
    sensor_left: float = 0.0
    sensor_yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.steer_offset_deg != 0.0 and self.motion_model not in ("bicycle", "ackermann"):
            raise ValueError(
                f"scenario {self.name!r}: steer_offset_deg is for the car models (bicycle, ackermann), "
                f"not {self.motion_model!r}"
            )

    def q_true(self) -> np.ndarray:
        """Control noise covariance of the simulator (V, steer)."""
        return np.diag([self.sigma_v**2, np.deg2rad(self.sigma_steer_deg) ** 2])

    def r_true(self) -> np.ndarray:
        """Measurement noise covariance of the simulator (range, bearing)."""
        return np.diag([self.sigma_r**2, np.deg2rad(self.sigma_b_deg) ** 2])

    def q_filter(self) -> np.ndarray:
        """Control noise covariance the filter assumes (the truth unless the preset says not)."""
        sv = self.sigma_v if self.filter_sigma_v is None else self.filter_sigma_v
        sg = self.sigma_steer_deg if self.filter_sigma_steer_deg is None else self.filter_sigma_steer_deg
        return np.diag([sv**2, np.deg2rad(sg) ** 2])

    def q_rate(self) -> np.ndarray | None:
        """Control noise covariance per unit time, diag((m/√s)², (rad/√s)²), or None when not set.

        For an interval dt the filter draws (v, omega) noise with covariance q_rate / dt, so the
        displacement and heading errors it causes have variance q_rate · dt (random walk in √t).
        """
        if self.sigma_displacement is None and self.sigma_turn_deg is None:
            return None
        if self.sigma_displacement is None or self.sigma_turn_deg is None:
            raise ValueError(f"scenario {self.name!r}: set both sigma_displacement and sigma_turn_deg, or neither")
        return np.diag([self.sigma_displacement**2, np.deg2rad(self.sigma_turn_deg) ** 2])

    def r_filter(self) -> np.ndarray:
        """Initial measurement noise covariance of the filter."""
        sr = self.sigma_r if self.filter_sigma_r is None else self.filter_sigma_r
        sb = self.sigma_b_deg if self.filter_sigma_b_deg is None else self.filter_sigma_b_deg
        return np.diag([sr**2, np.deg2rad(sb) ** 2])


@dataclass(frozen=True)
class FilterConfig:
    """The estimator: sampler, R adaptation and their parameters (see README for the defaults)."""

    variant: str = "fastslam1"
    particles: int = 100
    sampler: str = "prior"  # prior | pso | fastslam2
    weighting: str = "paper"  # paper | corrected (PSO only)
    swarms: int = 1
    pso_threshold_quantile: float = 0.99
    pso_max_iter: int = 10
    adapt_r: str = "static"  # static | anfis | covmatch
    window: int = 500  # samples in the R-adaptation window (eq. 33), services/mapper/anfis_r.py
    anfis_learning_rate: float = 0.01
    anfis_gain: float = 0.2  # initial Table 1 singletons: S_q = gain (q - 4) / 2
    r_statistic: str = "paired"  # paired | innovation (services/mapper/anfis_r.py)
    r_min_samples: int = 50  # R adapts once the window holds this many samples
    r_pair_max_gap: int = 1  # paired statistic: pair observations at most this many scans apart
    r_pair_order: int = 2  # paired statistic: 1 = first differences, 2 = second differences
    r_gate: float = 15.0  # paired statistic: drop samples above this many robust scales (0: keep all)
    r_floor_sigma: tuple[float, float] = (0.001, 0.01)
    resample_fraction: float = 0.75
    known_map: bool = False
    gate_probability: float | None = None
    # Data association (common/association.py): "known" uses the scan's landmark ids, "ml" lets each
    # particle decide by maximum likelihood with mutual exclusion, ignoring the ids.
    association: str = "known"
    association_probability: float = 0.999  # p0: the N(0, R) density at this χ²₂ quantile
    new_landmark_probability: float = 0.999999  # new only beyond this χ²₂ quantile of every landmark
    association_pose_spread: bool = True  # associate with the particle set's pose covariance in S
    # how far the vehicle's frame drifts from a landmark's while it is out of sight, m/√s: a landmark
    # last seen Δt ago is associated with Σ + drift² Δt I (a loop closure), not weighted with it
    association_drift: float = 0.3
    # ... and a landmark found again keeps that widening (its age frozen) until an association passes
    # the gate without it: at a loop closure FastSLAM 1.0's particles reach the old landmarks over
    # several scans, not at the first association (off for Victoria Park: docs/results/association.md)
    association_hold_drift: bool = True
    evidence_hit: float = 1.0  # a landmark's existence evidence: + when associated (starts at one hit)
    evidence_miss: float = 2.0  # - when in the sensor's field and not associated; removed at <= 0
    evidence_view_margin_m: float = 1.0  # a miss counts only this far inside the field's edges
    # ... and only within this range (None: the sensor's max range): a detector that rarely reports
    # far landmarks gives no evidence against them there
    evidence_range_m: float | None = None
    evidence_confirm: float = 2.0  # the final map holds the landmarks with at least this evidence
    prior_margin_m: float = 3.0  # the map prior holds landmarks within max range + this of each pose
    # ... widened for a landmark out of sight for Δt by this many drift σ (association_drift · √Δt), at
    # most prior_drift_max_m: at a loop closure the particles may be that far off the old landmarks
    prior_drift_sigmas: float = 3.0
    prior_drift_max_m: float = 15.0


VARIANTS: dict[str, dict[str, Any]] = {
    "fastslam1": {"sampler": "prior", "adapt_r": "static"},
    "fastslam2": {"sampler": "fastslam2", "adapt_r": "static"},
    "pso": {"sampler": "pso", "adapt_r": "static"},
    "anfis": {"sampler": "prior", "adapt_r": "anfis"},
    "nf-pso": {"sampler": "pso", "adapt_r": "anfis"},
    "covmatch": {"sampler": "prior", "adapt_r": "covmatch"},
}


DEFAULT_KEYFRAME_EVERY = 50


@dataclass(frozen=True)
class RunConfig:
    """One run: its id, seed, world source, scenario, filter, and how often state keyframes are taken.

    ``keyframe_every`` K: the pose filter and the mapper publish their whole state after every
    K-th scan (``keyframe/<service>``, common/runtime/resume.py), so that a restarted one resumes there;
    0 publishes none. Keyframes are outputs (replay recomputes them byte for byte), so K is part of
    the configuration. A configuration without the field (recorded before keyframes existed) reads
    as 0, so such recordings still reprocess to the same bytes.
    """

    run_id: str = "run"
    seed: int = 1
    world: str = "default"
    scenario: Scenario = field(default_factory=Scenario)
    filter: FilterConfig = field(default_factory=FilterConfig)
    keyframe_every: int = DEFAULT_KEYFRAME_EVERY

    def __post_init__(self) -> None:
        if self.keyframe_every < 0:
            raise ValueError(f"keyframe_every must be >= 0 (0: no keyframes), not {self.keyframe_every}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunConfig:
        sc = dict(d.get("scenario", {}))
        fc = dict(d.get("filter", {}))
        if "r_floor_sigma" in fc:
            fc["r_floor_sigma"] = tuple(fc["r_floor_sigma"])
        for name, given, kind in (("scenario", sc, Scenario), ("filter", fc, FilterConfig)):
            unknown = sorted(set(given) - {f.name for f in dataclasses.fields(kind)})
            if unknown:
                raise ValueError(f"configuration: unknown {name} field(s) {', '.join(unknown)}")
        return cls(
            run_id=str(d.get("run_id", "run")),
            seed=int(d.get("seed", 1)),
            world=str(d.get("world", "default")),
            scenario=Scenario(**sc),
            filter=FilterConfig(**fc),
            keyframe_every=int(d.get("keyframe_every", 0)),
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def list_scenarios() -> dict[str, str]:
    """Names and descriptions of the presets shipped with the package."""
    out = {}
    for entry in sorted(resources.files(SCENARIO_PACKAGE).iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".json"):
            d = json.loads(entry.read_text())
            out[d["name"]] = d.get("description", "")
    return out


def load_scenario(name_or_path: str, **overrides: Any) -> Scenario:
    """A shipped preset by name, or a user's JSON file of Scenario fields; then ``overrides``."""
    path = Path(name_or_path)
    if path.suffix == ".json" and path.exists():
        d = json.loads(path.read_text())
    else:
        entry = resources.files(SCENARIO_PACKAGE) / f"{name_or_path}.json"
        if not entry.is_file():
            known = ", ".join(list_scenarios())
            raise ValueError(f"unknown scenario {name_or_path!r}: use one of {known} or a .json file")
        d = json.loads(entry.read_text())
    unknown = set(d) - {f.name for f in dataclasses.fields(Scenario)}
    if unknown:
        raise ValueError(f"scenario {name_or_path!r} has unknown fields: {sorted(unknown)}")
    d.update({k: v for k, v in overrides.items() if v is not None})
    return Scenario(**d)


def make_filter_config(variant: str = "fastslam1", **overrides: Any) -> FilterConfig:
    """A named variant's filter settings with explicit options on top (``None`` means unset)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}: use one of {', '.join(VARIANTS)}")
    d: dict[str, Any] = {"variant": variant, **VARIANTS[variant]}
    d.update({k: v for k, v in overrides.items() if v is not None})
    fc = FilterConfig(**d)
    if fc.sampler not in ("prior", "pso", "fastslam2"):
        raise ValueError(f"unknown sampler {fc.sampler!r}: use prior, pso or fastslam2")
    if fc.weighting not in ("paper", "corrected"):
        raise ValueError(f"unknown weighting {fc.weighting!r}: use paper or corrected")
    if fc.association not in ("known", "ml"):
        raise ValueError(f"unknown association {fc.association!r}: use known or ml")
    if fc.association == "ml" and (fc.known_map or fc.evidence_hit <= 0 or fc.evidence_miss < 0):
        raise ValueError("association ml needs evidence_hit > 0, evidence_miss >= 0 and no known map")
    if fc.evidence_range_m is not None and not fc.evidence_range_m > 0.0:
        raise ValueError(f"evidence_range_m must be positive (or None: the sensor's range), not {fc.evidence_range_m}")
    if fc.adapt_r not in ("static", "anfis", "covmatch"):
        raise ValueError(f"unknown adapt_r {fc.adapt_r!r}: use static, anfis or covmatch")
    if fc.particles < 1 or fc.swarms < 1 or fc.swarms > fc.particles:
        raise ValueError("need particles >= 1 and 1 <= swarms <= particles")
    if fc.sampler == "pso" and fc.weighting == "paper" and fc.particles // fc.swarms < 2:
        raise ValueError(
            "under the paper rule every PSO swarm needs at least 2 particles (a one-particle swarm never moves: "
            f"its pbest and gbest are where it stands); {fc.particles} particles allow at most "
            f"{fc.particles // 2} swarms, not {fc.swarms} (or use --weighting corrected)"
        )
    return fc
