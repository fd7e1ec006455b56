"""A user's own robot data as a recording: plain CSV files and a small YAML file (docs/formats.md).

The folder holds ``robot.yaml`` (or ``robot.json``: the motion model, wheelbase, sensor noise,
range and field of view, the filter's settings), ``odometry.csv`` (t, v, turn rate or steer),
``detections.csv`` (t, range, bearing, optionally the landmark id) and optionally ``truth.csv``
(t, x, y, optionally the heading) and ``landmarks.csv`` (id, x, y). It becomes the input topics of
a simulated run, as the UTIAS importer makes them (``common/tools/importers/utias.py``, whose
helpers it uses): a command holds until the next odometry row; the detections of one timestamp
are one scan, after a control step that ends at that time (an odometry interval holding scan
times is split there); the truth is interpolated at every step and flagged invalid in gaps longer
than ``max_truth_gap`` (or everywhere, without ``truth.csv``). Detections without ids run the
filter with unknown data association (``association: ml``).

Truth without a heading column gets heading 0 as a placeholder, and the recording's metadata says
``truth_heading: false``: heading errors in the summary are then meaningless, and ``export --to
tum`` writes the true trajectory with the identity orientation (compare translation only).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarmslam.common.config import FilterConfig, RunConfig, Scenario, make_filter_config
from swarmslam.common.intervals import interval_stream
from swarmslam.common.tools.importers.utias import TICKS_PER_S, interpolate_truth, stamped, to_ticks

ROBOT_FILES = ("robot.yaml", "robot.yml", "robot.json")
DEFAULT_MAX_TRUTH_GAP = 1.0  # s: truth samples up to this far apart are interpolated across
UNICYCLE_WHEELBASE = 0.5  # m: only the viewers' arrow length when the unicycle model needs none
# robot.yaml keys that are Scenario fields (the filter's model of the robot and sensor)
SCENARIO_KEYS = (
    "motion_model",
    "wheelbase",
    "max_range",
    "fov_deg",
    "sigma_r",
    "sigma_b_deg",
    "sigma_v",
    "sigma_steer_deg",
    "sigma_displacement",
    "sigma_turn_deg",
    "speed_scale",
    "turn_scale",
    "steer_offset_deg",
    "sensor_yaw_deg",
)
REQUIRED_KEYS = ("motion_model", "max_range", "fov_deg", "sigma_r", "sigma_b_deg")
OTHER_KEYS = ("name", "start_pose", "variant", "particles", "gate")
CONTROL_COLUMN = {"unicycle": "turn_rate", "bicycle": "steer"}

Message = tuple[str, dict[str, Any]]


@dataclass
class TableStats:
    """What the import kept and dropped; ``detections`` = ``outside`` + ``dropped_repeat`` + ``used``."""

    name: str
    t0: float  # the first odometry time, in the files' clock: t = 0 of the recording
    duration_s: float
    odometry_rows: int
    duplicate_odometry: int
    control_steps: int
    split_steps: int
    detections: int
    detections_outside: int
    dropped_repeat: int
    detections_used: int
    scans: int
    with_ids: bool
    truth_rows: int
    truth_heading: bool
    steps_without_truth: int
    landmarks: int
    max_truth_gap_s: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def read_csv(path: Path, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Named numeric columns of a CSV file with a header row (``#`` lines are comments).

    Raises FileNotFoundError, or ValueError naming the file and the row for a missing column, an
    unknown one, a value that is not a finite number.
    """
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (docs/formats.md lists the files of the table format)")
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(line for line in f if line.strip() and not line.lstrip().startswith("#"))]
    if not rows:
        raise ValueError(f"{path}: empty; the first line must name the columns: {','.join(required)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    unknown = [c for c in header if c not in required + optional]
    if missing or unknown:
        want = ",".join(required) + "".join(f"[,{c}]" for c in optional)
        raise ValueError(f"{path}: the header must name the columns {want}; found {','.join(header)}")
    if len(set(header)) != len(header):
        raise ValueError(f"{path}: a column is named twice in the header")
    data = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ValueError(f"{path}: data row {i + 1} has {len(row)} values, the header names {len(header)}")
        try:
            data[i] = [float(v) for v in row]
        except ValueError:
            raise ValueError(f"{path}: data row {i + 1} holds a value that is not a number: {','.join(row)}") from None
    if not np.isfinite(data).all():
        raise ValueError(f"{path}: holds NaN or infinite values")
    return {name: data[:, j].copy() for j, name in enumerate(header)}


def read_robot(folder: Path) -> dict[str, Any]:
    """``robot.yaml`` (or ``.yml``, ``.json``) as a dict, its keys checked."""
    for name in ROBOT_FILES:
        path = folder / name
        if path.is_file():
            break
    else:
        raise FileNotFoundError(f"{folder}: no robot.yaml (or robot.json): docs/formats.md says what it holds")
    text = path.read_text()
    if path.suffix == ".json":
        d = json.loads(text)
    else:
        import yaml

        d = yaml.safe_load(text)
    if not isinstance(d, dict):
        raise ValueError(f"{path}: must be a mapping of parameter names to values")
    unknown = sorted(set(d) - set(SCENARIO_KEYS) - set(OTHER_KEYS))
    if unknown:
        raise ValueError(f"{path}: unknown keys {unknown}; allowed: {', '.join(SCENARIO_KEYS + OTHER_KEYS)}")
    missing = [k for k in REQUIRED_KEYS if k not in d]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(missing)}")
    if d["motion_model"] not in CONTROL_COLUMN:
        raise ValueError(f"{path}: motion_model must be unicycle or bicycle, not {d['motion_model']!r}")
    if d["motion_model"] == "bicycle" and "wheelbase" not in d:
        raise ValueError(f"{path}: the bicycle model needs a wheelbase (m)")
    per_command = "sigma_v" in d and "sigma_steer_deg" in d
    per_time = "sigma_displacement" in d and "sigma_turn_deg" in d
    if not (per_command or per_time):
        raise ValueError(
            f"{path}: give the odometry noise, per command (sigma_v, sigma_steer_deg) or per unit time "
            "(sigma_displacement, sigma_turn_deg)"
        )
    for k in SCENARIO_KEYS:
        if k in d and k != "motion_model" and not (isinstance(d[k], (int, float)) and not isinstance(d[k], bool)):
            raise ValueError(f"{path}: {k} must be a number, not {d[k]!r}")
    for k in ("max_range", "sigma_r", "sigma_b_deg", "wheelbase"):
        if k in d and d[k] <= 0:
            raise ValueError(f"{path}: {k} must be positive")
    if not 0 < d["fov_deg"] <= 360:
        raise ValueError(f"{path}: fov_deg must be in (0, 360]")
    return d


@dataclass(frozen=True)
class TableRun:
    """The input stream: S control steps (``step_t``, ``dt``, ``u``, ``truth``, ``valid``) and K scans."""

    world: dict[str, Any]
    step_t: np.ndarray
    dt: np.ndarray
    u: np.ndarray
    truth: np.ndarray
    valid: np.ndarray
    scan_step: np.ndarray  # (K,) the 1-based step each scan follows
    scan_ids: list[np.ndarray]
    scan_z: list[np.ndarray]
    stats: TableStats

    def messages(self) -> Iterator[Message]:
        """(topic, payload) in publication order, as the simulator emits them: the world, then per
        scan interval its truth, controls and scan, and ``end`` after the last step; no ``seq`` yet."""
        return interval_stream(
            self.world, self.step_t, self.dt, self.u, self.truth, self.valid, self.scan_step, self.scan_ids, self.scan_z
        )


def build_run(
    folder: str | Path, *, duration: float | None = None, max_truth_gap: float = DEFAULT_MAX_TRUTH_GAP
) -> tuple[TableRun, dict[str, Any]]:
    """Read the folder and build the input stream (module docstring); returns it and robot.yaml's dict."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder")
    robot = read_robot(folder)
    model = robot["motion_model"]
    odo = read_csv(folder / "odometry.csv", ("t", "v", CONTROL_COLUMN[model]))
    det = read_csv(folder / "detections.csv", ("t", "range", "bearing"), ("id",))
    truth_cols = (
        read_csv(folder / "truth.csv", ("t", "x", "y"), ("heading",)) if (folder / "truth.csv").is_file() else None
    )
    lm = read_csv(folder / "landmarks.csv", ("id", "x", "y")) if (folder / "landmarks.csv").is_file() else None

    # odometry: sorted, the first ``duration`` seconds, rows sharing a time merged into the last of them
    ot = to_ticks(odo["t"])
    order = np.argsort(ot, kind="stable")
    ot, ou = ot[order], np.stack([odo["v"], odo[CONTROL_COLUMN[model]]], axis=1)[order]
    if duration is not None:
        if duration <= 0:
            raise ValueError(f"duration must be positive, not {duration}")
        keep = ot - ot[0] <= int(round(duration * TICKS_PER_S)) if len(ot) else np.zeros(0, dtype=bool)
        ot, ou = ot[keep], ou[keep]
    rows = len(ot)
    last_of_run = np.append(ot[1:] != ot[:-1], True) if rows else np.zeros(0, dtype=bool)
    ot, ou = ot[last_of_run], ou[last_of_run]
    if len(ot) < 2:
        raise ValueError(f"{folder / 'odometry.csv'}: fewer than 2 distinct odometry times to import")
    start, end = ot[0], ot[-1]

    # detections inside (start, end]; with ids, one sighting per landmark and timestamp
    with_ids = "id" in det
    mt = to_ticks(det["t"])
    ids = det["id"] if with_ids else np.full(len(mt), -1.0)
    if with_ids and (np.any(ids < 0) or np.any(ids != np.round(ids))):
        raise ValueError(f"{folder / 'detections.csv'}: ids must be integers >= 0 (or leave the id column out)")
    if np.any(det["range"] <= 0):
        raise ValueError(f"{folder / 'detections.csv'}: ranges must be positive")
    order = np.argsort(mt, kind="stable")
    mt, mid, mz = mt[order], ids[order].astype(np.int64), np.stack([det["range"], det["bearing"]], axis=1)[order]
    span = (mt > start) & (mt <= end)
    mt, mid, mz = mt[span], mid[span], mz[span]
    once = np.ones(len(mt), dtype=bool)
    if with_ids and len(mt):
        _, first = np.unique(np.stack([mt, mid], axis=1), axis=0, return_index=True)
        once[:] = False
        once[first] = True
    mt, mid, mz = mt[once], mid[once], mz[once]
    mz[:, 1] = np.mod(mz[:, 1] + math.pi, 2.0 * math.pi) - math.pi
    scan_times = np.unique(mt)
    if len(scan_times) == 0:
        raise ValueError(f"{folder}: no detection within the odometry's time span")

    # control steps: every odometry time after the first, and every scan time
    bounds = np.union1d(ot[1:], scan_times)
    interval = np.searchsorted(ot, bounds, side="left") - 1
    prev = np.concatenate([[start], bounds[:-1]])
    step_t = (bounds - start) / TICKS_PER_S
    dt = (bounds - prev) / TICKS_PER_S
    u = np.ascontiguousarray(ou[interval])
    scan_step = np.searchsorted(bounds, scan_times) + 1

    heading = truth_cols is None or "heading" in truth_cols
    if truth_cols is not None and len(truth_cols["t"]) >= 2:
        tt = to_ticks(truth_cols["t"])
        tp = np.stack([truth_cols["x"], truth_cols["y"], truth_cols.get("heading", np.zeros(len(tt)))], axis=1)
        order = np.argsort(tt, kind="stable")
        tt, tp = tt[order], tp[order]
        tt, first = np.unique(tt, return_index=True)
        tp = np.ascontiguousarray(tp[first])
        gap = int(round(max_truth_gap * TICKS_PER_S))
        truth, valid = interpolate_truth(tt, tp, bounds, gap)
        start_truth, start_valid = interpolate_truth(tt, tp, np.array([start]), gap)
    elif truth_cols is not None:
        raise ValueError(f"{folder / 'truth.csv'}: needs at least 2 rows (or leave the file out)")
    else:
        truth, valid = np.zeros((len(bounds), 3)), np.zeros(len(bounds), dtype=bool)
        start_truth, start_valid = np.zeros((1, 3)), np.zeros(1, dtype=bool)

    if "start_pose" in robot:
        start_pose = np.asarray(robot["start_pose"], dtype=np.float64)
        if start_pose.shape != (3,) or not np.isfinite(start_pose).all():
            raise ValueError(f"{folder}: robot.yaml start_pose must be [x, y, heading in rad]")
    elif start_valid[0] and heading:
        start_pose = start_truth[0]
    else:
        why = "there is no truth at the first odometry time" if not start_valid[0] else "the truth has no heading"
        raise ValueError(f"{folder}: give start_pose: [x, y, heading] in robot.yaml ({why})")
    if truth_cols is None:
        truth[:] = start_pose  # placeholders, flagged invalid: not scored

    landmarks = np.zeros((0, 2)) if lm is None else np.stack([lm["x"], lm["y"]], axis=1)
    lm_ids = np.zeros(0, dtype=np.int64) if lm is None else lm["id"].astype(np.int64)
    if len(np.unique(lm_ids)) != len(lm_ids):
        raise ValueError(f"{folder / 'landmarks.csv'}: an id appears twice")
    name = str(robot.get("name") or folder.name)
    wheelbase = float(robot.get("wheelbase", UNICYCLE_WHEELBASE))
    world = {
        "name": f"table:{name}",
        "landmarks": np.ascontiguousarray(landmarks),
        "ids": lm_ids,
        "waypoints": np.zeros((0, 2)),
        "start_pose": start_pose,
        "motion_model": model,
        "wheelbase": wheelbase,
    }
    groups = np.split(np.arange(len(mt)), np.flatnonzero(np.diff(mt)) + 1)
    stats = TableStats(
        name=name,
        t0=float(start / TICKS_PER_S),
        duration_s=float((end - start) / TICKS_PER_S),
        odometry_rows=int(len(odo["t"])),
        duplicate_odometry=int(rows - len(ot)),
        control_steps=int(len(bounds)),
        split_steps=int(len(bounds) - (len(ot) - 1)),
        detections=int(len(det["t"])),
        detections_outside=int(np.sum(~span)),
        dropped_repeat=int(np.sum(~once)),
        detections_used=int(len(mt)),
        scans=int(len(scan_times)),
        with_ids=bool(with_ids),
        truth_rows=0 if truth_cols is None else int(len(truth_cols["t"])),
        truth_heading=bool(heading),  # True without truth.csv: nothing lacks a heading
        steps_without_truth=int(np.sum(~valid)),
        landmarks=int(len(lm_ids)),
        max_truth_gap_s=float(max_truth_gap),
    )
    run = TableRun(
        world,
        step_t,
        dt,
        u,
        truth,
        valid,
        scan_step,
        [np.ascontiguousarray(mid[g]) for g in groups],
        [np.ascontiguousarray(mz[g]) for g in groups],
        stats,
    )
    return run, robot


def import_config(run: TableRun, robot: dict[str, Any]) -> RunConfig:
    """The recording's configuration: the robot's Scenario fields and filter settings (default FastSLAM 1.0, 100 particles)."""
    sc = {k: robot[k] for k in SCENARIO_KEYS if k in robot}
    sc.setdefault("wheelbase", run.world["wheelbase"])
    scenario = Scenario(name=run.world["name"], description=f"imported from {run.stats.name}", loops=1, **sc)
    gate = robot.get("gate")
    overrides: dict[str, Any] = {
        "particles": robot.get("particles"),
        "gate_probability": None if gate in (None, "off") else float(gate),
    }
    if not run.stats.with_ids:
        if "association" not in {f.name for f in dataclasses.fields(FilterConfig)}:
            raise ValueError("detections without ids need unknown data association, which this version lacks")
        overrides["association"] = "ml"
    return RunConfig(
        run_id=f"table-{run.stats.name}",
        seed=1,
        world=run.world["name"],
        scenario=scenario,
        filter=make_filter_config(str(robot.get("variant", "fastslam1")), **overrides),
    )


def import_table(
    folder: str | Path,
    out: str | Path,
    *,
    duration: float | None = None,
    max_truth_gap: float = DEFAULT_MAX_TRUTH_GAP,
) -> TableStats:
    """Convert the table-format folder into the recording ``out``; returns what was kept and dropped.

    The metadata holds the configuration and, under ``import``, the :class:`TableStats` (with
    ``truth_heading``, which ``export --to tum`` reads).
    """
    from swarmslam.common.tools.replay import write_offline_recording

    if max_truth_gap <= 0:
        raise ValueError("max_truth_gap must be positive")
    run, robot = build_run(folder, duration=duration, max_truth_gap=max_truth_gap)
    cfg = import_config(run, robot)
    meta = {
        "created_by": "swarmslam import table",
        "import": {"format": "table", **run.stats.to_dict(), "source": str(Path(folder))},
    }
    write_offline_recording(out, cfg, stamped(run), metadata=meta)
    return run.stats
