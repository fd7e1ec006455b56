"""UTIAS MRCLAM datasets (Leung, Halpern, Barfoot, Liu, IJRR 2011) as recordings the pipeline runs.

One robot of a dataset folder becomes the input topics of a simulated run (world, control, truth,
scan, end: ``common/messages.py``), so ``swarmslam reprocess``, ``replay`` and ``monitor`` work on
it unchanged. The files (whitespace-separated, ``#`` header lines, times in Unix seconds):

- ``RobotN_Odometry.dat``: t, v (m/s), ω (rad/s), the commanded controls, about 70 Hz, irregular;
- ``RobotN_Measurement.dat``: t, barcode, range (m), bearing (rad); rows sharing a timestamp are
  one camera image;
- ``RobotN_Groundtruth.dat``: t, x, y, θ from Vicon, about 65 Hz, starting before the odometry,
  with gaps;
- ``Landmark_Groundtruth.dat``: subject, x, y, σx, σy;
- ``Barcodes.dat``: subject, barcode. Subjects 1-5 are the robots, 6-20 the landmarks; which
  barcode a subject wears differs between datasets, so measurements are mapped through this file.

How the stream is built
-----------------------
Times are integer microseconds inside (the files hold milliseconds), so equal timestamps compare
exactly; message times ``t`` are seconds since the first odometry record.

- **Controls.** A command holds until the next odometry record: record i gives the interval
  (Tᵢ, Tᵢ₊₁] with u = (vᵢ, ωᵢ); the last record only ends the last interval. Records that share a
  timestamp (a zero-length interval) are merged into the last of them, the command in force from
  then on (``duplicate_odometry`` counts the ones merged away).
- **Scans.** The measurements of one timestamp τ form one scan, published after the control step
  that ends at τ, so the filter predicts to τ exactly. When τ falls inside an interval (Tᵢ, Tᵢ₊₁)
  the interval is split at τ into two steps with the same command and their own dt (τ - Tᵢ and
  Tᵢ₊₁ - τ; ``split_steps`` counts the extra steps); several scans in one interval split it
  several times; a scan at an odometry time follows that step. No step has dt = 0. Measurements at
  or before the first odometry time, or after the last, have no control to follow and are dropped
  (``measurements_outside``), as are those of robots (subjects 1-5, ``dropped_robot``), of barcodes
  in no table or subjects without a ground-truth position (``dropped_unknown``), and a second
  sighting of one landmark in one scan (``dropped_repeat``). A timestamp left empty is no scan.
- **Truth.** Vicon interpolated linearly (heading along the shorter arc) at every control step's
  time. A step in a Vicon gap longer than ``max_truth_gap`` seconds, or outside the Vicon record,
  gets ``valid = False`` and a placeholder pose (the interpolated or nearest sample), which the
  evaluator does not score. The filter starts from the truth at the first odometry time.
- **World.** The landmark ground truth (ids = subject numbers), no waypoints, motion model
  ``unicycle``, no ``r_true`` (the sensor's noise is only estimated: scenario ``utias``).

``odometry_delay`` shifts every odometry time later by that many seconds: the logged commands lead
the Vicon motion by 0.15-0.25 s (a cross-correlation of commanded and Vicon speed and turn rate
gives 0.15-0.225 s on dataset 6; 0.20-0.25 s is the figure often quoted for datasets 6 and 7), so the
default 0.2 s puts each command where the robot executes it. Without it the predicted heading
at a scan leads the true one by up to 0.2 s of turning (0.08 rad at 0.4 rad/s, four times the
bearing noise). FastSLAM 1.0 with 100 particles on dataset 6, robots 2, 3 and 5, seeds 1-3
(scenario ``utias``, gate 0.999): median RMS position error 1.34 m with the recorded times and
0.77 m with the delay (0.52 and 0.33 m after the rigid alignment), better in 8 of the 9 paired
runs. 0 keeps the recorded times.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.intervals import interval_stream
from swarmslam.common.messages import validate
from swarmslam.common.models import wrap
from swarmslam.common.node import Stamper

TICKS_PER_S = 1_000_000
ROBOT_SUBJECTS = frozenset(range(1, 6))
DEFAULT_MAX_TRUTH_GAP = 0.3  # s: Vicon gaps up to this long are interpolated across
DEFAULT_ODOMETRY_DELAY = 0.2  # s: module docstring
UTIAS_ASSOCIATION_DRIFT = 0.02  # m/√s (docs/results/association.md)
UTIAS_EVIDENCE_MISS = 0.5
DEFAULT_GATE = 0.999  # χ²₂ gate of the recorded configuration: about 2 % of the ranges are gross outliers

Message = tuple[str, dict[str, Any]]


def read_table(path: Path, columns: int) -> np.ndarray:
    """A whitespace-separated numeric table (n, columns) with ``#`` comment lines."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (is {path.parent} an MRCLAM dataset folder?)")
    try:
        a = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise ValueError(f"{path}: not a whitespace-separated table of numbers ({exc})") from None
    if a.size == 0:
        return np.zeros((0, columns))
    if a.shape[1] != columns:
        raise ValueError(f"{path}: expected {columns} columns, found {a.shape[1]}")
    if not np.isfinite(a).all():
        raise ValueError(f"{path}: holds NaN or infinite values")
    return a


def to_ticks(t: np.ndarray) -> np.ndarray:
    """Seconds (Unix time, millisecond resolution in the files) to integer microseconds."""
    return np.rint(np.asarray(t, dtype=np.float64) * TICKS_PER_S).astype(np.int64)


@dataclass(frozen=True)
class MrclamRobot:
    """One robot's files as arrays; times in integer microseconds of Unix time, each sorted."""

    dataset: str
    robot: int
    odometry_ticks: np.ndarray  # (n,)
    odometry: np.ndarray  # (n, 2): v, ω
    measurement_ticks: np.ndarray  # (m,)
    barcodes: np.ndarray  # (m,) int64
    z: np.ndarray  # (m, 2): range, bearing
    truth_ticks: np.ndarray  # (g,)
    truth: np.ndarray  # (g, 3): x, y, θ
    landmark_ids: np.ndarray  # (N,) subject numbers
    landmarks: np.ndarray  # (N, 2)
    subject_of_barcode: dict[int, int]


def _sorted(ticks: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    order = np.argsort(ticks, kind="stable")
    return (ticks[order], *(a[order] for a in arrays))


def load_robot(folder: str | Path, robot: int) -> MrclamRobot:
    """Read robot ``robot``'s odometry, measurements and ground truth, the landmarks and barcodes."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such dataset folder")
    if robot not in ROBOT_SUBJECTS:
        raise ValueError(f"robot must be one of 1-5, not {robot}")
    odo = read_table(folder / f"Robot{robot}_Odometry.dat", 3)
    meas = read_table(folder / f"Robot{robot}_Measurement.dat", 4)
    gt = read_table(folder / f"Robot{robot}_Groundtruth.dat", 4)
    lm = read_table(folder / "Landmark_Groundtruth.dat", 5)
    bc = read_table(folder / "Barcodes.dat", 2)
    if len(odo) < 2:
        raise ValueError(f"{folder}: robot {robot} has {len(odo)} odometry records, at least 2 are needed")
    if len(gt) < 2:
        raise ValueError(f"{folder}: robot {robot} has {len(gt)} ground-truth records, at least 2 are needed")
    ot, ou = _sorted(to_ticks(odo[:, 0]), odo[:, 1:3])
    mt, mb, mz = _sorted(to_ticks(meas[:, 0]), meas[:, 1].astype(np.int64), meas[:, 2:4])
    gtt, gtp = _sorted(to_ticks(gt[:, 0]), gt[:, 1:4])
    gtt, first = np.unique(gtt, return_index=True)  # a repeated Vicon time: keep its first sample
    return MrclamRobot(
        dataset=folder.name,
        robot=int(robot),
        odometry_ticks=ot,
        odometry=np.ascontiguousarray(ou),
        measurement_ticks=mt,
        barcodes=mb,
        z=np.ascontiguousarray(mz),
        truth_ticks=gtt,
        truth=np.ascontiguousarray(gtp[first]),
        landmark_ids=lm[:, 0].astype(np.int64),
        landmarks=np.ascontiguousarray(lm[:, 1:3]),
        subject_of_barcode={int(b): int(s) for s, b in bc},
    )


def interpolate_truth(
    truth_ticks: np.ndarray, truth: np.ndarray, ticks: np.ndarray, max_gap_ticks: int
) -> tuple[np.ndarray, np.ndarray]:
    """Poses (n, 3) at ``ticks`` (n,) interpolated from the samples (g,), (g, 3), and their validity (n,).

    Valid: at a sample's time, or between two samples at most ``max_gap_ticks`` apart. Invalid
    times get the interpolated or the nearest sample as a placeholder (finite, not a measurement).
    """
    g = len(truth_ticks)
    j = np.searchsorted(truth_ticks, ticks, side="right") - 1  # truth_ticks[j] <= tick
    j0 = np.clip(j, 0, g - 2)
    j1 = j0 + 1
    t0, t1 = truth_ticks[j0], truth_ticks[j1]
    gap = t1 - t0
    alpha = np.clip((ticks - t0) / gap, 0.0, 1.0)
    exact = (ticks == t0) | (ticks == t1)
    valid = exact | ((j >= 0) & (j < g - 1) & (gap <= max_gap_ticks))
    p0, p1 = truth[j0], truth[j1]
    out = np.empty((len(ticks), 3))
    out[:, :2] = p0[:, :2] + alpha[:, None] * (p1[:, :2] - p0[:, :2])
    out[:, 2] = wrap(p0[:, 2] + alpha * wrap(p1[:, 2] - p0[:, 2]))
    return out, valid


@dataclass
class ImportStats:
    """What the import kept and dropped (module docstring). Measurement counts are rows of the file:
    ``measurements`` = ``measurements_outside`` (outside the imported odometry's span) +
    ``dropped_robot`` + ``dropped_unknown`` + ``dropped_repeat`` + ``measurements_used``."""

    dataset: str
    robot: int
    t0_unix: float  # the first odometry time (after the delay): t = 0 of the recording
    duration_s: float
    odometry_records: int
    duplicate_odometry: int
    control_steps: int
    split_steps: int
    measurements: int
    dropped_robot: int
    dropped_unknown: int
    dropped_repeat: int
    measurements_outside: int
    measurements_used: int
    scans: int
    truth_records: int
    steps_without_truth: int
    landmarks: int
    odometry_delay_s: float
    max_truth_gap_s: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class ImportedRun:
    """The input stream of one robot: S control steps and K scans, and the world message.

    ``step_t`` (S,) seconds since the first odometry time, ``dt`` (S,), ``u`` (S, 2), ``truth``
    (S, 3) with ``valid`` (S,); scan k follows step ``scan_step[k]`` (1-based) and holds
    ``scan_ids[k]`` (n,) and ``scan_z[k]`` (n, 2).
    """

    world: dict[str, Any]
    step_t: np.ndarray
    dt: np.ndarray
    u: np.ndarray
    truth: np.ndarray
    valid: np.ndarray
    scan_step: np.ndarray
    scan_ids: list[np.ndarray]
    scan_z: list[np.ndarray]
    stats: ImportStats

    def messages(self) -> Iterator[Message]:
        """(topic, payload) in publication order, as the simulator emits them: the world, then per
        scan interval its truth, controls and scan, and ``end`` after the last step; no ``seq`` yet."""
        return interval_stream(
            self.world, self.step_t, self.dt, self.u, self.truth, self.valid, self.scan_step, self.scan_ids, self.scan_z
        )


def world_name(dataset: str, robot: int) -> str:
    """The world name of an imported run, e.g. ``utias:MRCLAM_Dataset6:robot2``."""
    return f"utias:{dataset}:robot{robot}"


def build_run(
    data: MrclamRobot,
    *,
    duration: float | None = None,
    max_truth_gap: float = DEFAULT_MAX_TRUTH_GAP,
    odometry_delay: float = DEFAULT_ODOMETRY_DELAY,
    wheelbase: float = 0.3,
) -> ImportedRun:
    """The input stream of ``data`` (module docstring); ``duration`` keeps the first seconds only.

    ``wheelbase`` goes into the world message for viewers (the arrow length); the unicycle model
    does not use it.
    """
    # odometry: the first ``duration`` seconds; records sharing a timestamp merge into the last of them
    ot, ou = data.odometry_ticks + int(round(odometry_delay * TICKS_PER_S)), data.odometry
    if duration is not None:
        if duration <= 0:
            raise ValueError(f"duration must be positive, not {duration}")
        keep = ot - ot[0] <= int(round(duration * TICKS_PER_S))
        ot, ou = ot[keep], ou[keep]
    records = len(ot)
    last_of_run = np.append(ot[1:] != ot[:-1], True)
    ot, ou = ot[last_of_run], ou[last_of_run]
    if len(ot) < 2:
        raise ValueError(f"{data.dataset} robot {data.robot}: fewer than 2 distinct odometry times to import")
    start, end = ot[0], ot[-1]

    # measurements inside (start, end]: landmark sightings only, one per landmark and timestamp
    span = (data.measurement_ticks > start) & (data.measurement_ticks <= end)
    subjects = np.array([data.subject_of_barcode.get(int(b), -1) for b in data.barcodes[span]], dtype=np.int64)
    of_robot = np.isin(subjects, list(ROBOT_SUBJECTS))
    landmark = np.isin(subjects, data.landmark_ids)
    mt, ms, mz = data.measurement_ticks[span][landmark], subjects[landmark], data.z[span][landmark]
    _, first = np.unique(np.stack([mt, ms], axis=1).reshape(-1, 2), axis=0, return_index=True)
    once = np.zeros(len(mt), dtype=bool)
    once[first] = True
    order = np.flatnonzero(once)  # file order (stable in time) of the first sighting of each (time, id)
    mt, ms, mz = mt[order], ms[order], mz[order]
    scan_times = np.unique(mt)

    # control steps: every odometry time after the first, and every scan time
    bounds = np.union1d(ot[1:], scan_times)
    interval = np.searchsorted(ot, bounds, side="left") - 1  # ot[i] < bound <= ot[i + 1]
    prev = np.concatenate([[start], bounds[:-1]])
    step_t = (bounds - start) / TICKS_PER_S
    dt = (bounds - prev) / TICKS_PER_S
    u = np.ascontiguousarray(ou[interval])
    scan_step = np.searchsorted(bounds, scan_times) + 1

    max_gap = int(round(max_truth_gap * TICKS_PER_S))
    truth, valid = interpolate_truth(data.truth_ticks, data.truth, bounds, max_gap)
    start_pose, start_valid = interpolate_truth(data.truth_ticks, data.truth, np.array([start]), max_gap)
    if not start_valid[0]:
        raise ValueError(
            f"{data.dataset} robot {data.robot}: no ground truth at the first odometry time "
            f"{start / TICKS_PER_S:.3f}: the filter has no start pose"
        )
    groups = np.split(np.arange(len(mt)), np.flatnonzero(np.diff(mt)) + 1) if len(mt) else []
    scan_ids = [np.ascontiguousarray(ms[g]) for g in groups]
    scan_z = [np.ascontiguousarray(mz[g]) for g in groups]

    stats = ImportStats(
        dataset=data.dataset,
        robot=data.robot,
        t0_unix=float(start / TICKS_PER_S),
        duration_s=float((end - start) / TICKS_PER_S),
        odometry_records=int(records),
        duplicate_odometry=int(records - len(ot)),
        control_steps=int(len(bounds)),
        split_steps=int(len(bounds) - (len(ot) - 1)),
        measurements=int(len(data.barcodes)),
        dropped_robot=int(np.sum(of_robot)),
        dropped_unknown=int(np.sum(~of_robot & ~landmark)),
        dropped_repeat=int(np.sum(~once)),
        measurements_outside=int(np.sum(~span)),
        measurements_used=int(len(mt)),
        scans=int(len(scan_times)),
        truth_records=int(len(data.truth_ticks)),
        steps_without_truth=int(np.sum(~valid)),
        landmarks=int(len(data.landmark_ids)),
        odometry_delay_s=float(odometry_delay),
        max_truth_gap_s=float(max_truth_gap),
    )
    world = {
        "name": world_name(data.dataset, data.robot),
        "landmarks": data.landmarks.copy(),
        "ids": data.landmark_ids.copy(),
        "waypoints": np.zeros((0, 2)),
        "start_pose": start_pose[0],
        "motion_model": "unicycle",
        "wheelbase": float(wheelbase),
    }
    return ImportedRun(world, step_t, dt, u, truth, valid, scan_step, scan_ids, scan_z, stats)


def import_config(
    run: ImportedRun, scenario: str = "utias", gate_probability: float | None = DEFAULT_GATE
) -> RunConfig:
    """The configuration an imported recording carries: FastSLAM 1.0 on the ``scenario`` preset."""
    st = run.stats
    return RunConfig(
        run_id=f"utias-{st.dataset}-robot{st.robot}",
        seed=1,
        world=run.world["name"],
        scenario=dataclasses.replace(load_scenario(scenario), loops=1),
        # with --association ml: slow robots, so little drift while a landmark is out of sight, and a
        # camera that misses landmarks in its field often, so a modest penalty for a miss; a landmark's
        # age restarts at every association (held until agreement, 93.0 % went to their own cluster
        # instead of 95.0 %: docs/results/association.md)
        filter=make_filter_config(
            "fastslam1",
            gate_probability=gate_probability,
            association_drift=UTIAS_ASSOCIATION_DRIFT,
            evidence_miss=UTIAS_EVIDENCE_MISS,
            association_hold_drift=False,
        ),
    )


def stamped(run: Any) -> Iterator[Message]:
    """The messages of an imported run (anything with ``messages()``: this module's, the table
    importer's, Victoria Park's) with sequence numbers, each checked against its topic's schema."""
    st = Stamper()
    for topic, payload in run.messages():
        yield topic, validate(topic, st.stamp(topic, payload))


def import_utias(
    folder: str | Path,
    robot: int,
    out: str | Path,
    *,
    duration: float | None = None,
    max_truth_gap: float = DEFAULT_MAX_TRUTH_GAP,
    odometry_delay: float = DEFAULT_ODOMETRY_DELAY,
    scenario: str = "utias",
    gate_probability: float | None = DEFAULT_GATE,
) -> ImportStats:
    """Convert robot ``robot`` of the MRCLAM dataset in ``folder`` into the recording ``out``.

    The recording's metadata holds the configuration (``import_config``) and, under ``import``,
    the :class:`ImportStats`. Returns the stats.
    """
    from swarmslam.common.tools.replay import write_offline_recording

    run = build_run(
        load_robot(folder, robot),
        duration=duration,
        max_truth_gap=max_truth_gap,
        odometry_delay=odometry_delay,
        wheelbase=load_scenario(scenario).wheelbase,
    )
    if run.stats.scans == 0:
        raise ValueError(f"{folder} robot {robot}: no landmark measurement within the imported time span")
    cfg = import_config(run, scenario, gate_probability)
    meta = {"created_by": "swarmslam import utias", "import": {**run.stats.to_dict(), "source": str(Path(folder))}}
    write_offline_recording(out, cfg, stamped(run), metadata=meta)
    return run.stats
