"""Monte Carlo experiments: many seeds of several variants and scenarios, offline, on Dask.

A run is a :class:`RunSpec` (scenario, variant, particles, seed, weighting) on one world (Bailey's
map by default, ``bailey/example_webmap.mat`` in the data folder, ``$SWARMSLAM_DATA``: an error
where it is absent; or each of a family of generated worlds, ``common/studies/worlds.py``). Each
run goes through :func:`swarmslam.common.tools.offline.run_offline` (the services' own nodes, no
bus) as a task on Dask distributed (``common/studies/dask_runner.py``: a LocalCluster started
here, or an existing scheduler's workers). The task carries the configuration and the world's
content, never a path, so a remote worker needs no file of this machine; its result comes back
and this process alone stores two files under the output folder, written atomically and the
record last, so that a record on disk means a finished run:

- ``runs/<key>.json``: the spec, the exact configuration, the per-run metrics (or the error and
  traceback of a failed run), the wall time;
- ``traces/<key>.npz``: per-scan series for the figures (see :data:`TRACE_FIELDS`).

The key names the spec and ends in a hash of the configuration, so a restart skips exactly the
runs already done with the same settings (failed runs are retried). A world file enters the
configuration as the hash of its content (``sha256:<16 hex digits>``, :func:`world_source`), so
the key does not depend on where the file sits; shipped worlds keep their names. After every invocation the
table of all stored runs is rewritten as ``results.parquet`` (pyarrow) and ``results.csv``, one
row per run (:data:`ID_COLUMNS` then :data:`METRICS`).

Paired seeds: the simulator's noise depends on the seed alone (``common.rng``), so for one seed
every variant sees the same noisy controls and scans; comparisons between variants are paired by
seed (:func:`paired_stats`: win rate and Wilcoxon signed-rank test).

Definitions used throughout:

- position and heading errors are those of the evaluator: the weighted particle mean against the
  truth, RMS over every control step of the run (``rmse_*``), and at the last step (``final_*``);
- the 2σ bounds of the traces come from the pose covariance at each scan, per axis
  (``sigma_x``, ``sigma_y``, ``sigma_heading_deg``); the radial bound 2√(Pxx + Pyy) of the
  position error is derived from the first two;
- a run *diverged* when its final position error exceeds the bound (default 10 m);
- the pose NEES at a scan is eᵀP⁻¹e with 3 degrees of freedom; the ANEES of N runs at a scan is
  its mean over the runs, and its two-sided 95 % band is χ²₃ₙ quantiles / N (:func:`chi2_band`);
- the aligned errors move the estimated map onto the true one by the least-squares 2-D rotation
  and translation (Umeyama/Horn without scale, ``evaluator.step.rigid_align_2d``) and apply that
  motion to the whole estimated path: what remains is local accuracy, not map drift;
- the R estimate error is σ̂/σ - 1 of the final R's range and bearing standard deviations, and
  the mean over scans of |ln(σ̂/σ)| averaged over both.

The library never parses arguments; ``common/cli/cmd_experiment.py`` does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common.config import VARIANTS, RunConfig, load_scenario
from swarmslam.common.intervals import split_steps
from swarmslam.common.models import wrap
from swarmslam.common.topology import SMOOTHER_VARIANTS, smoother_alone
from swarmslam.common.world import SHIPPED, World, bailey_map, load_world
from swarmslam.services.evaluator.step import aligned_errors
from swarmslam.services.smoother.variants import filter_config

DEFAULT_WORKERS: int | None = None  # the machine's CPUs
DIVERGENCE_BOUND_M = 10.0
RUNS_DIR, TRACES_DIR, WORLDS_DIR = "runs", "traces", "worlds"
EXPERIMENT_FILE = "experiment.json"
RESULTS_PARQUET, RESULTS_CSV = "results.parquet", "results.csv"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
NEES_DOF = 3

ID_COLUMNS = (
    "key",
    "scenario",
    "variant",
    "weighting",
    "method",
    "particles",
    "seed",
    "world",
    "world_name",
    "loops",
    "ok",
    "error",
    "wall_s",
    "cpu_s",
    "git_revision",
    "diverged",
)
SUMMARY_ERRORS = (
    "rmse_position_m",
    "rmse_heading_deg",
    "best_rmse_position_m",
    "final_position_error_m",
    "final_heading_error_deg",
    "map_rmse_m",
)
ALIGNED_METRICS = (
    "aligned_rmse_position_m",
    "aligned_rmse_heading_deg",
    "aligned_map_rmse_m",
    "alignment_rotation_deg",
    "alignment_shift_m",
)
NEES_SUMMARY = ("nees_pose_mean", "nees_pose_median")
R_METRICS = (
    "r_true_sigma_range_m",
    "r_true_sigma_bearing_deg",
    "r_initial_sigma_range_m",
    "r_initial_sigma_bearing_deg",
    "r_final_sigma_range_m",
    "r_final_sigma_bearing_deg",
    "r_final_rel_err_range",
    "r_final_rel_err_bearing",
    "r_mean_abs_log_err",
)
COUNTS = ("landmarks_mapped", "scans", "steps", "resamples", "pso_fired_scans", "pso_iterations")
WORLD_FEATURES = ("landmarks_in_view_mean", "loop_length_m", "revisit_interval_s")
"""What the run's world and scenario gave the filter, from the simulator's own streams (the same for
every variant of a seed): landmarks observed per scan, the true path's length per lap, and the
median time a landmark was out of view before it was seen again (None when none came back)."""
METRICS = (
    SUMMARY_ERRORS
    + ALIGNED_METRICS
    + NEES_SUMMARY
    + ("nees_outside_band_fraction", "nees_undefined_scans")
    + R_METRICS
    + COUNTS
    + WORLD_FEATURES
)
TRACE_FIELDS = {
    "scan": "scan index",
    "step": "control step of the scan",
    "t": "sim time of the scan (s)",
    "pos_err": "position error of the weighted mean (m)",
    "head_err_deg": "absolute heading error (deg)",
    "best_pos_err": "position error of the highest-weight particle (m)",
    "nees": "pose NEES (NaN where the covariance is not positive definite)",
    "map_rmse": "RMS error of the landmarks mapped so far (m; NaN before the first)",
    "err_x": "signed error of x (m)",
    "err_y": "signed error of y (m)",
    "err_heading_deg": "signed heading error (deg)",
    "sigma_x": "√Pxx of the pose covariance (m)",
    "sigma_y": "√Pyy (m)",
    "sigma_heading_deg": "√Pθθ (deg)",
    "r_sigma_range": "the filter's current range σ, √R₀₀ (m)",
    "r_sigma_bearing_deg": "the filter's current bearing σ, √R₁₁ (deg)",
    "pso_iterations": "PSO iterations at the scan",
    "neff": "effective sample size after the scan",
    "est_pose": "estimated pose at the scan (x, y, θ)",
    "true_pose": "true pose at the scan (x, y, θ)",
    "landmark_ids": "ids of the mapped landmarks at the end",
    "landmarks_est": "their final estimates (K, 2)",
    "landmark_true_ids": "ids of the true landmarks",
    "landmarks_true": "true landmarks (N, 2)",
    "r_true_sigma": "the simulator's (range m, bearing deg) σ",
    "r_initial_sigma": "the filter's initial (range m, bearing deg) σ",
}


# ---------------------------------------------------------------------------------------------
# Runs and presets


@dataclass(frozen=True, order=True)
class RunSpec:
    """One Monte Carlo run. ``weighting`` matters for PSO samplers only (others keep 'paper')."""

    scenario: str
    variant: str
    particles: int
    seed: int
    weighting: str = "paper"


@dataclass(frozen=True)
class Preset:
    """A named suite: the lists its runs are the product of, and the default run count."""

    name: str
    description: str
    scenarios: tuple[str, ...]
    variants: tuple[str, ...]
    particles: tuple[int, ...]
    runs: int
    loops: int | None = None


PRESETS: dict[str, Preset] = {
    "paper-suite": Preset(
        "paper-suite",
        "the paper's section 4: every scenario x FastSLAM 1.0, 2.0 and NF-PSO x 5 and 20 particles, "
        "and the factor-graph smoother (iSAM2 online, batch) once per scenario and seed",
        ("bailey", "paper", "paper-lownoise", "paper-wrong-r"),
        ("fastslam1", "fastslam2", "nf-pso", "isam2", "batch"),
        (5, 20),
        50,
    ),
    "quick": Preset(
        "quick",
        "smoke test: the paper scenario, one loop, FastSLAM 1.0, 2.0 and NF-PSO, 5 particles, 3 seeds",
        ("paper",),
        ("fastslam1", "fastslam2", "nf-pso"),
        (5,),
        3,
        1,
    ),
}


def uses_weighting(variant: str) -> bool:
    """Whether the variant's sampler reads the weighting rule (only the PSO samplers do)."""
    return VARIANTS.get(variant, {}).get("sampler") == "pso"


def method_label(variant: str, weighting: str) -> str:
    """The name a run's filter goes by in tables: the variant, plus a non-default weighting."""
    return f"{variant}/{weighting}" if uses_weighting(variant) and weighting != "paper" else variant


def make_specs(
    scenarios: Sequence[str],
    variants: Sequence[str],
    particles: Sequence[int],
    runs: int,
    seed0: int = 1,
    weightings: Sequence[str] = ("paper",),
) -> list[RunSpec]:
    """The product of the lists over seeds seed0 .. seed0 + runs - 1, seed-major, without repeats.

    Seed-major order completes whole paired sets first, so an interrupted experiment can already
    be compared. A weighting is applied only to variants that use it; the others run once. The
    smoother variants (isam2, batch) do not depend on the particle count: they run once per
    scenario and seed, with particles 0.
    """
    if runs < 1:
        raise ValueError("need at least one run per configuration")
    unknown = [v for v in variants if v not in VARIANTS and not smoother_alone(v)]
    if unknown:
        raise ValueError(f"unknown variant(s) {', '.join(unknown)}: use {', '.join([*VARIANTS, *SMOOTHER_VARIANTS])}")
    bad = [w for w in weightings if w not in ("paper", "corrected")]
    if bad:
        raise ValueError(f"unknown weighting(s) {', '.join(bad)}: use paper or corrected")
    if any(m < 1 for m in particles):
        raise ValueError("particle counts must be positive")
    for sc in scenarios:
        load_scenario(sc)
    specs: list[RunSpec] = []
    seen: set[RunSpec] = set()
    for seed in range(seed0, seed0 + runs):
        for sc in scenarios:
            for v in variants:
                for m in (0,) if smoother_alone(v) else particles:
                    for w in weightings:
                        spec = RunSpec(sc, v, int(m), seed, w if uses_weighting(v) else "paper")
                        if spec not in seen:
                            seen.add(spec)
                            specs.append(spec)
    return specs


def resolve_world(world: str | None) -> tuple[str, str]:
    """The world to run on and a note for the report (empty: kept for the report's format).

    ``None`` means Bailey's map in the data folder (``common.world.bailey_map``: a clear error
    where it is absent, never another world). A path is made absolute so that the configuration
    (and so the run keys) do not depend on the working directory.
    """
    if world is None:
        return str(bailey_map()), ""
    if world in SHIPPED:
        return world, ""
    path = Path(world)
    if not path.exists():
        raise FileNotFoundError(f"world file {world!r} not found: give a .mat or .json path, or {', '.join(SHIPPED)}")
    return str(path.resolve()), ""


@dataclass(frozen=True)
class WorldSource:
    """A world as the runs get it: the configuration's name for it, a display name, its content.

    ``ident`` is what ``RunConfig.world`` holds: a shipped world's name, else ``sha256:`` and the
    hash of the landmarks and waypoints, so that neither the key nor the run depends on a path.
    """

    ident: str
    name: str
    landmarks: tuple[tuple[float, float], ...]
    waypoints: tuple[tuple[float, float], ...]

    def payload(self) -> dict[str, Any]:
        """The world's content as it travels inside a task (plain lists of float64)."""
        return {
            "name": self.name,
            "landmarks": [list(p) for p in self.landmarks],
            "waypoints": [list(p) for p in self.waypoints],
        }


def world_source(world: str | World | Mapping[str, Any]) -> WorldSource:
    """The :class:`WorldSource` of a shipped name, a world file, a loaded World or a generated dict."""
    from swarmslam.common.studies.worlds import world_id

    if isinstance(world, str):
        loaded = load_world(world)
        name = world if world in SHIPPED else Path(world).stem
        lm, wp = loaded.landmarks.tolist(), loaded.waypoints.tolist()
        ident = world if world in SHIPPED else f"sha256:{world_id(lm, wp)}"
    elif isinstance(world, World):
        name, lm, wp = world.name, world.landmarks.tolist(), world.waypoints.tolist()
        ident = f"sha256:{world_id(lm, wp)}"
    else:
        name, lm, wp = str(world["name"]), world["landmarks"], world["waypoints"]
        ident = f"sha256:{world_id(lm, wp)}"
    as_pairs = lambda pts: tuple((float(x), float(y)) for x, y in pts)  # noqa: E731
    return WorldSource(ident, name, as_pairs(lm), as_pairs(wp))


def world_from_payload(payload: Mapping[str, Any]) -> World:
    """The World a task's payload describes (ids 0 .. N - 1, as every world file gets)."""
    lm = np.asarray(payload["landmarks"], dtype=np.float64).reshape(-1, 2)
    wp = np.asarray(payload["waypoints"], dtype=np.float64).reshape(-1, 2)
    return World(str(payload["name"]), lm, wp, np.arange(len(lm), dtype=np.int64))


def resolve_worlds(world: str | None, family: str | None = None, world_seed: int = 1) -> tuple[list[WorldSource], str]:
    """The worlds of an experiment and how its metadata names them.

    ``family`` (``FAMILY:N``, exclusive with ``world``) generates N worlds of a family from
    ``world_seed`` in memory (``common/studies/worlds.py``); otherwise the one world of
    :func:`resolve_world`.
    """
    if family is None:
        path, _ = resolve_world(world)
        return [world_source(path)], path
    if world is not None:
        raise ValueError("give either a world or a world family (--world or --worlds), not both")
    from swarmslam.common.studies.worlds import generate_family, parse_family

    name, count = parse_family(family)
    return [world_source(w) for w in generate_family(name, world_seed, count)], f"{family} (world seed {world_seed})"


def run_config(spec: RunSpec, world: str, loops: int | None = None, key: str = "run") -> RunConfig:
    """The RunConfig of one spec (the scenario preset, with ``loops`` laps when given)."""
    sc = load_scenario(spec.scenario)
    if loops is not None:
        sc = dataclasses.replace(sc, loops=int(loops))
    fields = {} if smoother_alone(spec.variant) else {"particles": spec.particles, "weighting": spec.weighting}
    fc = filter_config(spec.variant, **fields)
    return RunConfig(run_id=key, seed=spec.seed, world=world, scenario=sc, filter=fc)


def run_key(spec: RunSpec, cfg: RunConfig, world_name: str | None = None) -> str:
    """File-name key: scenario, [world,] method, particles, seed and a hash of the configuration.

    The hash covers the whole configuration, whose world is a shipped name or a content hash
    (:class:`WorldSource`), so equal settings give equal keys wherever the world file lies.
    ``world_name`` (several worlds) only makes the key readable.
    """
    d = cfg.to_dict()
    d.pop("run_id")
    digest = hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]
    method = method_label(spec.variant, spec.weighting).replace("/", "-")
    scenario = re.sub(r"[^A-Za-z0-9_.-]", "-", cfg.scenario.name)
    where = "" if world_name is None else re.sub(r"[^A-Za-z0-9_.-]", "-", world_name) + "_"
    return f"{scenario}_{where}{method}_m{spec.particles}_s{spec.seed}_{digest}"


# ---------------------------------------------------------------------------------------------
# One run: a sink that keeps the traces, and the per-run metrics


class TraceCollector:
    """A ``run_offline`` sink that keeps what the traces and the metrics need.

    The pose estimate of scan k is the first ``pose`` message after the scan's update (its
    ``scans`` count goes up), as the evaluator takes it.
    """

    def __init__(self) -> None:
        self.truth_map: dict[int, np.ndarray] = {}
        self.r_true: np.ndarray | None = None
        self.truth: dict[int, np.ndarray] = {}
        self.est: dict[int, np.ndarray] = {}
        self.scan_pose: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.scans_posed = 0
        self.metrics: list[dict[str, Any]] = []
        self.r: dict[int, np.ndarray] = {}
        self.map_est: dict[int, np.ndarray] = {}
        self.pso_iterations: dict[int, int] = {}
        self.neff: dict[int, float] = {}
        self.scan_ids: list[tuple[float, np.ndarray]] = []

    def __call__(self, service: str, topic: str, msg: dict[str, Any]) -> None:
        if topic == "world":
            self.truth_map = {int(i): p for i, p in zip(msg["ids"], msg["landmarks"], strict=True)}
            self.r_true = msg.get("r_true")
        elif topic == "truth":
            for m in split_steps(topic, msg):
                if m.get("valid") is not False:
                    self.truth[m["step"]] = m["pose"]
        elif topic == "pose":
            for m in split_steps(topic, msg):
                self.est[m["step"]] = m["mean"]
                if m["scans"] > self.scans_posed:
                    self.scans_posed = m["scans"]
                    self.scan_pose[m["scans"] - 1] = (m["mean"], m["cov"])
        elif topic == "map":
            self.r[msg["scan"]] = msg["r"]
            for i, mu in zip(msg["ids"], msg["mean"], strict=True):
                self.map_est[int(i)] = mu
        elif topic == "particles":
            self.pso_iterations[msg["scan"]] = int(msg["stats"].get("pso_iterations", 0))
            self.neff[msg["scan"]] = float(msg["neff"])
        elif topic == "metrics":
            self.metrics.append(msg)
        elif topic == "scan" and service == "sim":
            self.scan_ids.append((float(msg["t"]), msg["ids"][msg["ids"] >= 0]))

    def world_features(self, loops: int) -> dict[str, float | None]:
        """The :data:`WORLD_FEATURES` of the run, from the simulator's scans and truth."""
        out: dict[str, float | None] = dict.fromkeys(WORLD_FEATURES)
        if self.scan_ids:
            out["landmarks_in_view_mean"] = float(np.mean([len(ids) for _, ids in self.scan_ids]))
        _, true = self.paths()
        if len(true) > 1:
            out["loop_length_m"] = float(np.sum(np.hypot(*np.diff(true[:, :2], axis=0).T))) / max(loops, 1)
        times = np.array([t for t, _ in self.scan_ids])
        if len(times) > 2:
            period = float(np.median(np.diff(times)))
            seen: dict[int, list[float]] = {}
            for t, ids in self.scan_ids:
                for i in ids.tolist():
                    seen.setdefault(i, []).append(t)
            gaps = [g for ts in seen.values() for g in np.diff(ts) if g > 1.5 * period]
            out["revisit_interval_s"] = float(np.median(gaps)) if gaps else None
        return out

    def paths(self) -> tuple[np.ndarray, np.ndarray]:
        """Estimated and true poses (n, 3) at every step that has both."""
        steps = sorted(s for s in self.est if s in self.truth)
        est = np.array([self.est[s] for s in steps]).reshape(-1, 3)
        true = np.array([self.truth[s] for s in steps]).reshape(-1, 3)
        return est, true

    def trace(self, r_initial: np.ndarray) -> dict[str, np.ndarray]:
        """The per-scan series of :data:`TRACE_FIELDS` (float32, except indices and times)."""
        n = len(self.metrics)
        f32 = np.float32
        out: dict[str, np.ndarray] = {
            "scan": np.array([m["scan"] for m in self.metrics], dtype=np.int32),
            "step": np.array([m["step"] for m in self.metrics], dtype=np.int32),
            "t": np.array([m["t"] for m in self.metrics], dtype=np.float64),
        }
        for name in ("pos_err", "head_err_deg", "best_pos_err", "nees", "map_rmse"):
            out[name] = np.array([np.nan if m.get(name) is None else m[name] for m in self.metrics], dtype=f32)
        est = np.full((n, 3), np.nan)
        true = np.full((n, 3), np.nan)
        sig = np.full((n, 3), np.nan)
        r = np.full((n, 2), np.nan)
        for j, m in enumerate(self.metrics):
            k, s = m["scan"], m["step"]
            if k in self.scan_pose and s in self.truth:
                mean, cov = self.scan_pose[k]
                est[j], true[j] = mean, self.truth[s]
                sig[j] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
            if k in self.r:
                r[j] = np.sqrt(np.diag(self.r[k]))
        err = est - true
        err[:, 2] = wrap(err[:, 2])
        out.update(
            err_x=err[:, 0].astype(f32),
            err_y=err[:, 1].astype(f32),
            err_heading_deg=np.degrees(err[:, 2]).astype(f32),
            sigma_x=sig[:, 0].astype(f32),
            sigma_y=sig[:, 1].astype(f32),
            sigma_heading_deg=np.degrees(sig[:, 2]).astype(f32),
            r_sigma_range=r[:, 0].astype(f32),
            r_sigma_bearing_deg=np.degrees(r[:, 1]).astype(f32),
            pso_iterations=np.array([self.pso_iterations.get(m["scan"], 0) for m in self.metrics], dtype=np.int32),
            neff=np.array([self.neff.get(m["scan"], np.nan) for m in self.metrics], dtype=f32),
            est_pose=est.astype(f32),
            true_pose=true.astype(f32),
        )
        ids = np.array(sorted(self.map_est), dtype=np.int64)
        out["landmark_ids"] = ids
        out["landmarks_est"] = np.array([self.map_est[i] for i in ids]).reshape(-1, 2).astype(f32)
        tids = np.array(sorted(self.truth_map), dtype=np.int64)
        out["landmark_true_ids"] = tids
        out["landmarks_true"] = np.array([self.truth_map[i] for i in tids]).reshape(-1, 2).astype(f32)
        out["r_true_sigma"] = _sigmas(self.r_true)
        out["r_initial_sigma"] = _sigmas(r_initial)
        return out


def _sigmas(r: np.ndarray | None) -> np.ndarray:
    """(range m, bearing deg) standard deviations of a 2x2 R; NaN when unknown."""
    if r is None:
        return np.full(2, np.nan)
    return np.array([math.sqrt(r[0, 0]), math.degrees(math.sqrt(r[1, 1]))])


def _num(v: Any) -> float | None:
    return None if v is None or not np.isfinite(v) else float(v)


def run_metrics(
    summary: Mapping[str, Any], col: TraceCollector, trace: Mapping[str, np.ndarray], loops: int = 1
) -> dict[str, Any]:
    """The per-run figures of :data:`METRICS` from the evaluator's summary and the traces (``loops`` laps)."""
    out: dict[str, Any] = {}
    for k in SUMMARY_ERRORS + NEES_SUMMARY:
        out[k] = _num(summary.get(k))
    for k in ("nees_undefined_scans", *COUNTS):
        out[k] = int(summary.get(k, 0))
    est, true = col.paths()
    aligned = aligned_errors(col.map_est, col.truth_map, est, true) or {}
    for k in ALIGNED_METRICS:
        out[k] = _num(aligned.get(k))
    nees = np.asarray(trace["nees"], dtype=np.float64)
    nees = nees[np.isfinite(nees)]
    lo, hi = chi2_band(1)
    out["nees_outside_band_fraction"] = float(np.mean((nees < lo) | (nees > hi))) if len(nees) else None
    rt, ri = trace["r_true_sigma"], trace["r_initial_sigma"]
    out["r_true_sigma_range_m"], out["r_true_sigma_bearing_deg"] = _num(rt[0]), _num(rt[1])
    out["r_initial_sigma_range_m"], out["r_initial_sigma_bearing_deg"] = _num(ri[0]), _num(ri[1])
    for k in ("r_final_sigma_range_m", "r_final_sigma_bearing_deg", "r_final_rel_err_range"):
        out[k] = None
    out["r_final_rel_err_bearing"] = out["r_mean_abs_log_err"] = None
    out.update(col.world_features(loops))
    if col.r:
        sig = np.array([_sigmas(col.r[k]) for k in sorted(col.r)])  # float64, not the trace's float32
        out["r_final_sigma_range_m"], out["r_final_sigma_bearing_deg"] = _num(sig[-1, 0]), _num(sig[-1, 1])
        if np.isfinite(rt).all():
            out["r_final_rel_err_range"] = _num(sig[-1, 0] / rt[0] - 1.0)
            out["r_final_rel_err_bearing"] = _num(sig[-1, 1] / rt[1] - 1.0)
            out["r_mean_abs_log_err"] = _num(np.mean(np.abs(np.log(sig / rt))))
    return out


def _write_atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _write_json(path: Path, obj: Any) -> None:
    _write_atomic(path, lambda p: p.write_text(json.dumps(obj, indent=1, sort_keys=True)))


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    def write(p: Path) -> None:
        with open(p, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    _write_atomic(path, write)


Task = tuple[str, dict[str, Any], dict[str, Any], dict[str, Any]]  # (key, spec, configuration, world payload)


def compute_run(
    key: str, spec: dict[str, Any], config: dict[str, Any], world: Mapping[str, Any] | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """Run one spec offline; return its record and trace (None for a failed run). No file I/O.

    Top-level (picklable) so that a Dask worker can call it; ``world`` is the world's content
    (:meth:`WorldSource.payload`), None to load ``config["world"]`` here. A failure is the
    record's ``error``, never raised: the experiment goes on.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    record: dict[str, Any] = {"key": key, "spec": spec, "config": config, "metrics": None, "error": None}
    if world is not None:
        record["world_name"] = str(world["name"])
    trace: dict[str, np.ndarray] | None = None
    try:
        from swarmslam.common.tools.offline import run_offline, sim_source  # here: a broken import fails this run only

        cfg = RunConfig.from_dict(config)
        col = TraceCollector()
        source = sim_source(cfg, world_from_payload(world)) if world is not None else None
        summary = run_offline(cfg, source=source, sink=col)
        if not summary:
            raise RuntimeError("the run ended without a summary")
        tr = col.trace(cfg.scenario.r_filter())
        record["metrics"] = run_metrics(summary, col, tr, cfg.scenario.loops)
        trace = tr
    except Exception as exc:  # any failure of a run is its result: the experiment goes on
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc()
    record["wall_s"] = time.perf_counter() - t0
    record["cpu_s"] = time.process_time() - c0  # the worker's CPU time: the load-independent cost
    record["git_revision"] = _revision()
    record["host"] = os.uname().nodename if hasattr(os, "uname") else ""
    return record, trace


def store_run(out: Path, record: dict[str, Any], trace: Mapping[str, np.ndarray] | None) -> dict[str, Any]:
    """Write a run's trace, then its record (a record on disk means a finished run); return the record."""
    if trace is not None:
        _save_npz(out / TRACES_DIR / f"{record['key']}.npz", trace)
    _write_json(out / RUNS_DIR / f"{record['key']}.json", record)
    return record


def execute_run(
    key: str, spec: dict[str, Any], config: dict[str, Any], out_dir: str, world: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Run one spec in this process and store it (:func:`compute_run`, then :func:`store_run`)."""
    return store_run(Path(out_dir), *compute_run(key, spec, config, world))


@functools.lru_cache(maxsize=1)
def _revision() -> str:
    """The source revision this process runs (asked of git once per process)."""
    from swarmslam.common.provenance import git_revision

    return git_revision()


# ---------------------------------------------------------------------------------------------
# The experiment: pending runs, worker pool, progress, results table


@dataclass
class ExperimentResult:
    """What one invocation did, and where the table of every stored run is."""

    out: Path
    world: str
    world_note: str
    ran: int
    skipped: int
    failed: int
    wall_s: float
    records: list[dict[str, Any]]
    results_csv: Path
    results_parquet: Path | None
    failures: list[tuple[str, str]] = dataclasses.field(default_factory=list)


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Set the BLAS/OpenMP thread variables to 1 while inside (workers inherit them on spawn)."""
    saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    os.environ.update({k: "1" for k in THREAD_VARIABLES})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def read_record(out: Path, key: str) -> dict[str, Any] | None:
    """The stored record of a run, or None (absent or unreadable: then it is run again)."""
    path = out / RUNS_DIR / f"{key}.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _failure_record(key: str, spec: dict[str, Any], config: dict[str, Any], error: str) -> dict[str, Any]:
    return {"key": key, "spec": spec, "config": config, "metrics": None, "error": error, "wall_s": None, "cpu_s": None}


Compute = Callable[..., tuple[dict[str, Any], dict[str, np.ndarray] | None]]


def _execute_all(
    tasks: list[Task],
    out: Path,
    workers: int,
    progress: bool,
    *,
    scheduler: str | None = None,
    compute: Compute = compute_run,
    retries: int | None = None,
    allowed_failures: int | None = None,
) -> Iterator[dict[str, Any]]:
    """Run the tasks (in this process with workers=0, else on Dask), storing and yielding each record.

    Records are written here, in the submitting process, once per key; a run lost to repeated
    worker deaths is stored as failed with the reason.
    """
    from tqdm import tqdm

    from swarmslam.common.studies import dask_runner as D

    bar = tqdm(total=len(tasks), unit="run", desc="experiment", disable=not progress or not tasks, smoothing=0.1)
    failed = 0
    by_key = {t[0]: t for t in tasks}

    def lost(key: str, reason: str) -> tuple[dict[str, Any], None]:
        _, spec, cfg, world = by_key[key]
        rec = _failure_record(key, spec, cfg, reason)
        rec["world_name"] = world["name"]
        return rec, None

    try:
        with contextlib.ExitStack() as stack:
            if not tasks:
                results: Iterator[Any] = iter(())
            elif workers == 0 and scheduler is None:
                results = (compute(*t) for t in tasks)
            else:
                client = stack.enter_context(
                    D.dask_client(
                        scheduler, workers, D.DEFAULT_ALLOWED_FAILURES if allowed_failures is None else allowed_failures
                    )
                )
                jobs = [(t[0], t) for t in tasks]
                retry = D.DEFAULT_RETRIES if retries is None else retries
                results = D.run_tasks(client, jobs, compute, lost, retry)
            for rec, trace in results:
                store_run(out, rec, trace)
                failed += rec["error"] is not None
                bar.set_postfix_str(f"{failed} failed" if failed else rec["key"].rsplit("_", 1)[0], refresh=False)
                bar.update(1)
                yield rec
    finally:
        bar.close()


def run_experiment(
    specs: Iterable[RunSpec],
    out: str | Path,
    *,
    world: str | None = None,
    worlds: str | None = None,
    world_seed: int = 1,
    loops: int | None = None,
    workers: int | None = DEFAULT_WORKERS,
    scheduler: str | None = None,
    progress: bool = True,
    divergence_bound_m: float = DIVERGENCE_BOUND_M,
    retry_failed: bool = True,
    label: str = "",
    compute: Compute = compute_run,
    retries: int | None = None,
    allowed_failures: int | None = None,
) -> ExperimentResult:
    """Run every spec not yet stored under ``out`` on every world, and rewrite the results table.

    ``world``: see :func:`resolve_world`; ``worlds``: ``FAMILY:N`` generated worlds from
    ``world_seed`` instead (written to ``out/worlds/`` for the record); ``loops``: laps instead of
    the scenarios' own; ``workers``: LocalCluster worker processes (None: the machine's CPUs; 0:
    in this process, for debugging); ``scheduler``: a Dask scheduler's address (default
    ``$DASK_SCHEDULER_ADDRESS``, else a LocalCluster); a stored failed run is run again unless
    ``retry_failed`` is False. ``label`` (e.g. the preset) goes into ``experiment.json`` beside
    the invocation's settings, counts and wall time. ``compute``, ``retries`` and
    ``allowed_failures`` are for fault tests (:mod:`swarmslam.common.studies.dask_runner`).
    """
    from swarmslam.common.studies.dask_runner import machine_cpus, scheduler_address

    if workers is None:
        workers = machine_cpus()
    if workers < 0:
        raise ValueError("workers must be >= 0")
    if loops is not None and loops < 1:
        raise ValueError("loops must be >= 1")
    scheduler = scheduler_address(scheduler)
    out = Path(out)
    (out / RUNS_DIR).mkdir(parents=True, exist_ok=True)
    (out / TRACES_DIR).mkdir(parents=True, exist_ok=True)
    sources, shown = resolve_worlds(world, worlds, world_seed)
    note = ""
    if worlds is not None:
        from swarmslam.common.studies.worlds import generate_family, parse_family, world_json

        (out / WORLDS_DIR).mkdir(exist_ok=True)
        for w in generate_family(parse_family(worlds)[0], world_seed, len(sources)):
            _write_atomic(out / WORLDS_DIR / f"{w['name']}.json", lambda p, w=w: p.write_text(world_json(w)))
    specs = list(dict.fromkeys(specs))
    tasks: dict[str, Task] = {}
    skipped = 0
    for src in sources:
        for spec in specs:
            key = run_key(spec, run_config(spec, src.ident, loops), src.name if len(sources) > 1 else None)
            stored = read_record(out, key)
            if stored is not None and (stored.get("error") is None or not retry_failed):
                skipped += 1
                continue
            cfg = run_config(spec, src.ident, loops, key).to_dict()
            tasks.setdefault(key, (key, dataclasses.asdict(spec), cfg, src.payload()))
    t0 = time.perf_counter()
    world_list = [{"id": w.ident, "name": w.name} for w in sources]
    n_workers = min(workers, max(len(tasks), 1)) if workers else 0
    log = functools.partial(
        _log_invocation,
        out,
        specs,
        shown,
        note,
        loops,
        n_workers,
        divergence_bound_m,
        label,
        worlds=world_list,
        scheduler=scheduler,
    )
    invocation = log(0, skipped, [], 0.0, finished=False)
    run_kw = {"scheduler": scheduler, "compute": compute, "retries": retries, "allowed_failures": allowed_failures}
    with single_threaded_blas():
        records = list(_execute_all(list(tasks.values()), out, n_workers, progress, **run_kw))
    wall = time.perf_counter() - t0
    failures = [(r["key"], r["error"]) for r in records if r["error"] is not None]
    log(len(records), skipped, failures, wall, finished=True, replace=invocation)
    csv_path, pq_path = write_results(out, divergence_bound_m)
    return ExperimentResult(
        out, shown, note, len(records), skipped, len(failures), wall, records, csv_path, pq_path, failures
    )


def _log_invocation(
    out: Path,
    specs: list[RunSpec],
    world: str,
    note: str,
    loops: int | None,
    workers: int,
    bound: float,
    label: str,
    ran: int,
    skipped: int,
    failures: list[tuple[str, str]],
    wall: float,
    finished: bool,
    replace: str | None = None,
    worlds: list[dict[str, str]] | None = None,
    scheduler: str | None = None,
) -> str:
    """Add an invocation to ``experiment.json``, or update the one with id ``replace``; returns its id.

    An invocation is logged when it starts (``finished`` false) and again when it ends, so one that
    was interrupted stays on record as unfinished.
    """
    from swarmslam.common.provenance import versions

    path = out / EXPERIMENT_FILE
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError):
        meta = {"invocations": []}
    meta.update(world=world, world_note=note, loops=loops, divergence_bound_m=bound)
    known = {w["id"]: w for w in meta.get("worlds", [])}
    known.update({w["id"]: w for w in worlds or []})
    meta["worlds"] = sorted(known.values(), key=lambda w: w["name"])
    ident = replace or f"{time.time():.6f}-{os.getpid()}"
    kept = [i for i in meta["invocations"] if i.get("id") != ident]
    meta["invocations"] = kept
    meta["invocations"].append(
        {
            "id": ident,
            "finished": finished,
            "label": label,
            "scenarios": sorted({s.scenario for s in specs}),
            "variants": sorted({s.variant for s in specs}),
            "particles": sorted({s.particles for s in specs}),
            "weightings": sorted({s.weighting for s in specs}),
            "seeds": [min(s.seed for s in specs), max(s.seed for s in specs)] if specs else [],
            "runs_requested": len(specs),
            "ran": ran,
            "skipped": skipped,
            "failed": len(failures),
            "workers": workers,
            "scheduler": scheduler,
            "wall_s": wall,
            "cpu_count": os.cpu_count(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "git_revision": _revision(),
            "versions": versions(),
        }
    )
    _write_json(path, meta)
    return ident


def load_records(out: str | Path) -> list[dict[str, Any]]:
    """Every stored run record under ``out``, sorted by key."""
    runs = Path(out) / RUNS_DIR
    recs = []
    for p in sorted(runs.glob("*.json")):
        try:
            recs.append(json.loads(p.read_text()))
        except (OSError, ValueError):
            continue
    return recs


def result_row(rec: Mapping[str, Any], divergence_bound_m: float = DIVERGENCE_BOUND_M) -> dict[str, Any]:
    """One table row (:data:`ID_COLUMNS` then :data:`METRICS`, None where unknown) of a record."""
    spec, cfg = rec["spec"], rec["config"]
    m = rec.get("metrics") or {}
    final = m.get("final_position_error_m")
    row: dict[str, Any] = {
        "key": rec["key"],
        "scenario": cfg["scenario"]["name"],
        "variant": spec["variant"],
        "weighting": spec["weighting"],
        "method": method_label(spec["variant"], spec["weighting"]),
        "particles": int(spec["particles"]),
        "seed": int(spec["seed"]),
        "world": cfg["world"],
        "world_name": rec.get("world_name") or _world_name(cfg["world"]),
        "loops": int(cfg["scenario"]["loops"]),
        "ok": rec.get("error") is None,
        "error": rec.get("error"),
        "wall_s": rec.get("wall_s"),
        "cpu_s": rec.get("cpu_s"),
        "git_revision": rec.get("git_revision"),
        "diverged": None if final is None else bool(final > divergence_bound_m),
    }
    row.update({k: m.get(k) for k in METRICS})
    return row


def _world_name(world: str) -> str:
    """A world's display name from the configuration alone (records made before world_name)."""
    return world if "/" not in world and "\\" not in world else Path(world).stem


def load_rows(out: str | Path, divergence_bound_m: float | None = None) -> list[dict[str, Any]]:
    """The table rows of every stored run (the bound defaults to the experiment's own)."""
    if divergence_bound_m is None:
        divergence_bound_m = load_experiment_meta(out).get("divergence_bound_m", DIVERGENCE_BOUND_M)
    return [result_row(r, divergence_bound_m) for r in load_records(out)]


def load_experiment_meta(out: str | Path) -> dict[str, Any]:
    """``experiment.json`` of an output folder (empty when absent)."""
    try:
        return json.loads((Path(out) / EXPERIMENT_FILE).read_text())
    except (OSError, ValueError):
        return {}


def write_results(out: str | Path, divergence_bound_m: float = DIVERGENCE_BOUND_M) -> tuple[Path, Path | None]:
    """Write ``results.csv`` and ``results.parquet`` (None when pyarrow is missing) of all runs."""
    import csv

    out = Path(out)
    rows = load_rows(out, divergence_bound_m)
    columns = list(ID_COLUMNS) + list(METRICS)
    csv_path = out / RESULTS_CSV

    def write_csv(p: Path) -> None:
        with open(p, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=columns)
            w.writeheader()
            for r in rows:
                w.writerow({k: "" if r[k] is None else r[k] for k in columns})

    _write_atomic(csv_path, write_csv)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        warnings.warn("pyarrow is not installed: wrote results.csv only", stacklevel=2)
        return csv_path, None
    ints = {"particles", "seed", "loops", "nees_undefined_scans", "landmarks_mapped", "scans", "steps"}
    ints |= {"resamples", "pso_fired_scans", "pso_iterations"}
    strs = {"key", "scenario", "variant", "weighting", "method", "world", "world_name", "error", "git_revision"}
    bools = {"ok", "diverged"}
    fields = [
        pa.field(
            c, pa.int64() if c in ints else pa.string() if c in strs else pa.bool_() if c in bools else pa.float64()
        )
        for c in columns
    ]
    table = pa.Table.from_pylist([{k: r[k] for k in columns} for r in rows], schema=pa.schema(fields))
    pq_path = out / RESULTS_PARQUET
    _write_atomic(pq_path, lambda p: pq.write_table(table, p))
    return csv_path, pq_path


def load_trace(out: str | Path, key: str) -> dict[str, np.ndarray] | None:
    """A run's per-scan trace, or None when it has none (failed runs)."""
    path = Path(out) / TRACES_DIR / f"{key}.npz"
    if not path.exists():
        return None
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


# ---------------------------------------------------------------------------------------------
# Statistics over runs


@dataclass(frozen=True)
class PairedStats:
    """A against B on one metric (lower is better), over the seeds where both have a value."""

    n: int
    median_a: float
    q1_a: float
    q3_a: float
    median_b: float
    q1_b: float
    q3_b: float
    median_diff: float  # median over seeds of a - b
    win_rate: float  # share of seeds where a < b, ties counting one half
    wilcoxon_p: float  # two-sided Wilcoxon signed-rank p of a - b (NaN below 1 pair, 1 when all equal)


def quartiles(x: Iterable[float]) -> tuple[float, float, float]:
    """(first quartile, median, third quartile) of the finite values; NaN when there are none."""
    a = np.asarray([v for v in x if v is not None and np.isfinite(v)], dtype=np.float64)
    if not len(a):
        return math.nan, math.nan, math.nan
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    return float(q1), float(med), float(q3)


def wilcoxon_p(d: np.ndarray) -> float:
    """Two-sided Wilcoxon signed-rank p of paired differences (exact for small samples without ties)."""
    d = np.asarray(d, dtype=np.float64)
    if not len(d):
        return math.nan
    if np.all(d == 0):
        return 1.0
    from scipy import stats  # here, not at import: the CLI imports this module for every command

    return float(stats.wilcoxon(d).pvalue)


def paired_stats(a: Mapping[int, float | None], b: Mapping[int, float | None]) -> PairedStats:
    """Paired comparison of a metric by seed: medians, quartiles, win rate and Wilcoxon p."""
    seeds = sorted(s for s in a if s in b and _finite(a[s]) and _finite(b[s]))
    x = np.array([a[s] for s in seeds], dtype=np.float64)
    y = np.array([b[s] for s in seeds], dtype=np.float64)
    d = x - y
    qa, qb = quartiles(x), quartiles(y)
    win = float(np.mean((d < 0) + 0.5 * (d == 0))) if len(d) else math.nan
    return PairedStats(
        n=len(seeds),
        median_a=qa[1],
        q1_a=qa[0],
        q3_a=qa[2],
        median_b=qb[1],
        q1_b=qb[0],
        q3_b=qb[2],
        median_diff=float(np.median(d)) if len(d) else math.nan,
        win_rate=win,
        wilcoxon_p=wilcoxon_p(d),
    )


def _finite(v: Any) -> bool:
    return v is not None and bool(np.isfinite(v))


MAD_TO_SIGMA = 1.4826  # σ of a normal distribution per median absolute deviation


def robust_sd(v: np.ndarray) -> float:
    """1.4826 times the median absolute deviation: the s.d. of a sample's Gaussian core, outliers aside."""
    return float(MAD_TO_SIGMA * np.median(np.abs(v - np.median(v))))


def median_ci(x: Iterable[float], conf: float = 0.95) -> tuple[float, float]:
    """Distribution-free confidence interval of the median from order statistics.

    [x₍ₖ₎, x₍ₙ₊₁₋ₖ₎] with the largest k such that P(Binomial(n, ½) < k) <= (1 - conf) / 2;
    (-inf, inf) when n is too small for the level (n < 6 at 95 %).
    """
    from scipy import stats

    a = np.sort(np.asarray([v for v in x if _finite(v)], dtype=np.float64))
    n = len(a)
    k = 0
    while k + 1 <= n and stats.binom.cdf(k, n, 0.5) <= (1 - conf) / 2:
        k += 1
    if k == 0:
        return -math.inf, math.inf
    return float(a[k - 1]), float(a[n - k])


def exact_mcnemar_p(a: Sequence[bool], b: Sequence[bool]) -> float:
    """Two-sided exact McNemar p of paired binary outcomes (binomial test on discordant pairs)."""
    from scipy import stats

    only_a = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    only_b = sum(1 for x, y in zip(a, b, strict=True) if y and not x)
    if only_a + only_b == 0:
        return 1.0
    return float(stats.binomtest(only_a, only_a + only_b, 0.5).pvalue)


def chi2_band(n_runs: int | np.ndarray, dof: int = NEES_DOF, prob: float = 0.95) -> tuple[Any, Any]:
    """Two-sided ``prob`` band of the ANEES of ``n_runs`` runs: χ²(dof·N) quantiles / N."""
    from scipy import stats

    n = np.asarray(n_runs, dtype=np.float64)
    lo = stats.chi2.ppf((1 - prob) / 2, dof * n) / n
    hi = stats.chi2.ppf((1 + prob) / 2, dof * n) / n
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def stack(traces: Sequence[Mapping[str, np.ndarray]], name: str) -> np.ndarray:
    """One trace field of several runs as (runs, scans) float64, cut to the shortest run."""
    if not traces:
        return np.zeros((0, 0))
    n = min(len(t[name]) for t in traces)
    return np.array([np.asarray(t[name][:n], dtype=np.float64) for t in traces])


def anees(nees: np.ndarray) -> dict[str, np.ndarray]:
    """Per-scan ANEES over runs (runs, scans) with its 95 % χ² band for the runs defined there.

    Returns ``anees``, ``lo``, ``hi`` and ``n`` (runs with a finite NEES at each scan); scans
    without any have NaN.
    """
    ok = np.isfinite(nees)
    n = ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        value = np.where(n > 0, np.where(ok, nees, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)
    lo, hi = chi2_band(np.maximum(n, 1))
    lo = np.where(n > 0, lo, np.nan)
    hi = np.where(n > 0, hi, np.nan)
    return {"anees": value, "lo": lo, "hi": hi, "n": n}


def outside_fraction(band: Mapping[str, np.ndarray]) -> float:
    """Share of the scans (with an ANEES) where the ANEES lies outside its band."""
    v, lo, hi = band["anees"], band["lo"], band["hi"]
    ok = np.isfinite(v)
    if not ok.any():
        return math.nan
    return float(np.mean((v[ok] < lo[ok]) | (v[ok] > hi[ok])))


def per_scan_rms(values: np.ndarray) -> np.ndarray:
    """RMS over runs at each scan of a (runs, scans) array (NaN-aware)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.sqrt(np.nanmean(values * values, axis=0))
