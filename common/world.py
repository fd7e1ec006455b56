"""Worlds: landmark positions and the waypoints the vehicle follows.

Reads Bailey's MATLAB ``.mat`` maps (variables ``lm`` and ``wp``, 2xN) and JSON files with
``landmarks`` and ``waypoints`` as lists of [x, y]; ``default`` is the project's own world.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

SHIPPED = ("default", "small")

DATA_ENV = "SWARMSLAM_DATA"
"""The environment variable naming the data folder (holding bailey/, utias/, victoria_park/)."""
CHECKOUT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
"""Where the data folder is looked for when the variable is unset: ``shared/data`` beside the checkout."""
BAILEY_MAP_FILE = Path("bailey") / "example_webmap.mat"


def data_root(required: bool = True) -> Path:
    """The data folder: ``$SWARMSLAM_DATA``, else ``shared/data`` beside the checkout.

    With ``required``, a folder that does not exist raises FileNotFoundError saying how to point
    at it, so a moved checkout can never fall back to another world in silence.
    """
    env = os.environ.get(DATA_ENV)
    root = Path(env).expanduser() if env else CHECKOUT_DATA
    if required and not root.is_dir():
        how = f"{DATA_ENV}={env!r} is not a folder" if env else f"no data folder at {root} and {DATA_ENV} is unset"
        raise FileNotFoundError(f"{how}: set {DATA_ENV} to the folder that holds bailey/, utias/ and victoria_park/")
    return root


def data_file(relative: str | Path, what: str) -> Path:
    """A file or folder of the data folder, or FileNotFoundError naming it and the variable."""
    path = data_root() / relative
    if not path.exists():
        raise FileNotFoundError(f"{what} not found at {path}: set {DATA_ENV} to the folder that holds {relative}")
    return path


def bailey_map() -> Path:
    """Bailey's example map (``bailey/example_webmap.mat`` in the data folder)."""
    return data_file(BAILEY_MAP_FILE, "Bailey's map")


@dataclass(frozen=True)
class World:
    """Landmarks (N, 2) with integer ids (N,), and waypoints (W, 2)."""

    name: str
    landmarks: np.ndarray
    waypoints: np.ndarray
    landmark_ids: np.ndarray

    def __post_init__(self) -> None:
        if self.landmarks.ndim != 2 or self.landmarks.shape[1] != 2:
            raise ValueError(f"world {self.name!r}: landmarks must be N x 2, got {self.landmarks.shape}")
        if self.waypoints.ndim != 2 or self.waypoints.shape[1] != 2:
            raise ValueError(f"world {self.name!r}: waypoints must be W x 2, got {self.waypoints.shape}")
        if len(self.landmark_ids) != len(self.landmarks):
            raise ValueError(f"world {self.name!r}: one id per landmark needed")
        if not (np.isfinite(self.landmarks).all() and np.isfinite(self.waypoints).all()):
            raise ValueError(f"world {self.name!r}: coordinates must be finite")


def _from_arrays(name: str, lm, wp) -> World:
    lm = np.asarray(lm, dtype=np.float64).reshape(-1, 2) if len(lm) else np.zeros((0, 2))
    wp = np.asarray(wp, dtype=np.float64).reshape(-1, 2) if len(wp) else np.zeros((0, 2))
    return World(name, lm, wp, np.arange(len(lm), dtype=np.int64))


def load_world(source: str) -> World:
    """A shipped world by name (``default``, ``small``), a Bailey ``.mat`` file, or a JSON file
    with ``landmarks`` and ``waypoints``."""
    if source in SHIPPED:
        d = json.loads((resources.files("swarmslam.common.worlds") / f"{source}.json").read_text())
        return _from_arrays(source, d["landmarks"], d["waypoints"])
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(
            f"world file {source!r} not found: give a .mat or .json path, or one of {', '.join(SHIPPED)}"
        )
    if path.suffix == ".mat":
        from scipy.io import loadmat

        m = loadmat(path)
        if "lm" not in m or "wp" not in m:
            raise ValueError(f"{source}: a Bailey map needs variables 'lm' and 'wp' (2 x N)")
        return _from_arrays(path.stem, np.asarray(m["lm"]).T, np.asarray(m["wp"]).T)
    if path.suffix == ".json":
        d = json.loads(path.read_text())
        if "landmarks" not in d or "waypoints" not in d:
            raise ValueError(f"{source}: a JSON world needs 'landmarks' and 'waypoints' lists of [x, y]")
        return _from_arrays(path.stem, d["landmarks"], d["waypoints"])
    raise ValueError(f"{source}: unknown world format {path.suffix!r}: use .mat or .json")
