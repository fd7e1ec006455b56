"""``export --to tum``: the estimated and the true trajectory as TUM files, for evo and other tools.

Two files in the output folder, one line per scored step (a step whose truth is valid), in step
order: ``est.txt`` (the ``pose`` topic's weighted mean, as the evaluator scores it: at the
world's ``truth_point`` where the truth refers to a point off the pose, a GPS antenna) and
``true.txt`` (the ``truth`` topic's pose), each ``timestamp x y z qx qy qz qw`` with sim time in
seconds, z = 0 and the heading as a rotation about z. Values are written in full precision
(Python's shortest round-trip form), so the files hold the recording's numbers exactly.

Where the truth has no heading (a GPS reference: the world message says ``truth_heading``
False; or a table import without a heading column: its metadata says ``truth_heading: false``,
read through reprocessed copies), ``true.txt`` carries the identity
orientation; compare translation only (evo's APE default). :func:`path_fit_rmse` is our APE
after the rigid fit of the path onto the true path, what ``evo_ape tum true.txt est.txt -a``
computes (benchmarks/evo_check.py checks the two agree).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path
from typing import IO, Any

import numpy as np

from swarmslam.common.intervals import STEP_TOPICS, split_steps
from swarmslam.common.models import sensor_poses
from swarmslam.common.tools.export.feed import ExportResult, feed, prepare_output
from swarmslam.common.tools.export.stream import read_metadata
from swarmslam.services.evaluator.step import rigid_align_2d

EST_NAME = "est.txt"
TRUE_NAME = "true.txt"
HEADER = "# timestamp x y z qx qy qz qw"
PENDING = 100_000  # unmatched steps kept while waiting for the other topic (bounds memory)


def truth_has_heading(source: Path, hops: int = 5) -> bool:
    """False when the recording's metadata says the truth carries no heading (``import.truth_heading``).

    A reprocessed recording names its source (``source_recording``) instead of repeating the
    import's metadata: the chain is followed up to ``hops`` recordings while they exist.
    """
    meta = read_metadata(source)
    imp = meta.get("import")
    if isinstance(imp, dict):
        return imp.get("truth_heading") is not False
    parent = meta.get("source_recording")
    if hops > 0 and isinstance(parent, str) and Path(parent).is_file() and Path(parent).resolve() != source.resolve():
        return truth_has_heading(Path(parent), hops - 1)
    return True


def tum_line(t: float, x: float, y: float, theta: float | None) -> str:
    """One TUM line; ``theta`` None writes the identity orientation."""
    qz, qw = (0.0, 1.0) if theta is None else (math.sin(0.5 * theta), math.cos(0.5 * theta))
    return f"{t!r} {x!r} {y!r} 0.0 0.0 0.0 {qz!r} {qw!r}\n"


class TumWriter:
    """Pairs each step's estimate with its truth and writes both lines once both are there.

    The world message may say that the truth refers to a point off the pose (``truth_point``, a
    GPS antenna): the estimate is then written at that point, as the evaluator scores it; and
    that the truth has no heading (``truth_heading`` False), which turns ``heading`` off unless
    it was given (``auto`` False).
    """

    def __init__(self, est: IO[str], true: IO[str], heading: bool, auto: bool = False) -> None:
        self.est, self.true, self.heading, self.auto = est, true, heading, auto
        self.truth_point: np.ndarray | None = None
        self.truths: OrderedDict[int, tuple[float, np.ndarray] | None] = OrderedDict()
        self.poses: OrderedDict[int, tuple[float, np.ndarray]] = OrderedDict()
        self.lines = 0
        for f in (est, true):
            f.write(HEADER + "\n")

    def handle(self, topic: str, msg: dict[str, Any]) -> None:
        if topic == "world":
            self.truth_point = msg.get("truth_point")
            if self.auto and msg.get("truth_heading") is False:
                self.heading = False
            return
        if topic in STEP_TOPICS:
            for m in split_steps(topic, msg):
                self._step(topic, m)

    def _step(self, topic: str, msg: dict[str, Any]) -> None:
        """One control step's truth or pose estimate: a line of each file once both are in."""
        step = int(msg["step"])
        if topic == "truth":
            pose = np.asarray(msg["pose"], dtype=np.float64)
            self.truths[step] = None if msg.get("valid") is False else (float(msg["t"]), pose)
        elif topic == "pose":
            mean = sensor_poses(np.asarray(msg["mean"], dtype=np.float64), self.truth_point)
            self.poses[step] = (float(msg["t"]), mean)
        else:
            return
        if step in self.truths and step in self.poses:
            truth, (t, mean) = self.truths.pop(step), self.poses.pop(step)
            if truth is not None:
                tp = truth[1]
                self.est.write(tum_line(t, float(mean[0]), float(mean[1]), float(mean[2])))
                self.true.write(tum_line(t, float(tp[0]), float(tp[1]), float(tp[2]) if self.heading else None))
                self.lines += 1
        for pending in (self.truths, self.poses):
            while len(pending) > PENDING:
                pending.popitem(last=False)


def read_tum(path: str | Path) -> np.ndarray:
    """A TUM file as an array (n, 8): timestamp, x, y, z, qx, qy, qz, qw; ValueError if malformed."""
    a = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 8))
    if a.shape[1] != 8:
        raise ValueError(f"{path}: a TUM file has 8 columns, found {a.shape[1]}")
    return a


def path_fit_rmse(est_xy: np.ndarray, true_xy: np.ndarray) -> dict[str, float]:
    """RMS position error after the rigid (rotation and shift, no scale) fit of the path onto the true path.

    The points are paired by index (n, 2) each. Also returns the fit's rotation (deg) and shift (m)
    and the RMS without the fit.
    """
    if len(est_xy) != len(true_xy) or len(est_xy) == 0:
        raise ValueError(f"need equally many paired points, got {len(est_xy)} and {len(true_xy)}")
    theta, shift = rigid_align_2d(est_xy, true_xy)
    c, s = math.cos(theta), math.sin(theta)
    fitted = est_xy @ np.array([[c, s], [-s, c]]) + shift
    d, d0 = fitted - true_xy, est_xy - true_xy
    return {
        "path_fit_rmse_m": float(np.sqrt(np.mean(np.sum(d * d, axis=1)))),
        "path_fit_rotation_deg": math.degrees(theta),
        "path_fit_shift_m": float(np.hypot(shift[0], shift[1])),
        "rmse_position_m": float(np.sqrt(np.mean(np.sum(d0 * d0, axis=1)))),
    }


def export_tum(
    source: str | Path,
    out_dir: str | Path,
    *,
    truth_heading: bool | None = None,
    force: bool = False,
    progress: bool = False,
) -> ExportResult:
    """Write ``est.txt`` and ``true.txt`` into ``out_dir``; ``truth_heading`` None reads it from the metadata.

    The result's ``figures`` hold the scored steps, the plain RMS position error and the RMS after
    the rigid path fit (:func:`path_fit_rmse`).
    """
    source, out = Path(source), Path(out_dir)
    heading = truth_has_heading(source) if truth_heading is None else truth_heading
    prepare_output(source, out, force, own_files=(EST_NAME, TRUE_NAME))
    out.mkdir(parents=True)
    with open(out / EST_NAME, "w") as est, open(out / TRUE_NAME, "w") as true:
        writer = TumWriter(est, true, heading, auto=truth_heading is None)
        res = feed(source, out, writer.handle, ("world", "truth", "pose"), progress)
    res.files = [out / EST_NAME, out / TRUE_NAME]
    res.figures["poses"] = float(writer.lines)
    res.figures["truth_heading"] = float(writer.heading)
    if writer.lines:
        e, t = read_tum(out / EST_NAME), read_tum(out / TRUE_NAME)
        res.figures.update(path_fit_rmse(e[:, 1:3], t[:, 1:3]))
    return res
