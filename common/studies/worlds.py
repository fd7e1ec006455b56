"""Families of random worlds: closed loops of several shapes and sizes, with landmarks along them.

A family (:data:`FAMILIES`) names the shapes it draws from and the ranges of its parameters; world
``i`` of a family with seed ``S`` is drawn from ``numpy.random.default_rng([S, i, crc32(family)])``
alone, so the same (family, seed, index) gives the same world, and :func:`world_json` the same
bytes (coordinates rounded to the millimetre, keys sorted).

Every loop starts at the simulator's start pose, the origin heading along +x, runs
counter-clockwise and ends back there, so a run of several laps closes the loop each lap. Its
tightest turn has a radius of at least :data:`MIN_TURN_RADIUS_M` (the vehicle's own is 6.9 m at
30° of steering and a 4 m wheelbase) and its waypoints lie every :data:`WAYPOINT_SPACING_M` of arc
length, so the simulator's waypoint follower stays on it. Path landmarks are stratified along the
arc length (``density`` per 100 m of loop) at a lateral distance drawn from ``distance``, on
either side; clutter landmarks lie uniformly in the loop's surroundings, at least
``clutter_clearance`` from every point of the path, so they are rarely or never in view.

A world's identity is the hash of its landmarks and waypoints (:func:`world_id`), never its file's
name or place.
"""

from __future__ import annotations

import hashlib
import json
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MIN_TURN_RADIUS_M = 15.0
WAYPOINT_SPACING_M = 10.0
MIN_LANDMARK_SEPARATION_M = 2.0
SHAPES = ("ellipse", "rounded-rectangle", "figure-eight", "star")
_DENSE = 2048  # samples of a closed curve before it is resampled by arc length


@dataclass(frozen=True)
class Family:
    """A family of worlds: the shapes it draws from and the (low, high) range of each parameter.

    ``size``: the loop's larger half-extent in metres; ``aspect``: the smaller over the larger;
    ``density``: path landmarks per 100 m of loop; ``distance``: their lateral distance from the
    path (m); ``clutter``: clutter landmarks per hectare of the loop's surroundings.
    """

    name: str
    description: str
    shapes: tuple[str, ...] = SHAPES
    size: tuple[float, float] = (40.0, 110.0)
    aspect: tuple[float, float] = (0.5, 1.0)
    density: tuple[float, float] = (4.0, 10.0)
    distance: tuple[float, float] = (2.0, 12.0)
    clutter: tuple[float, float] = (0.0, 0.0)
    clutter_clearance: float = 40.0


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("loops", "every shape, 40-110 m half-extent, 4-10 landmarks per 100 m at 2-12 m from the path"),
        Family(
            "loops-clutter",
            "as loops, plus 0.5-2 clutter landmarks per hectare at least 40 m from the path",
            clutter=(0.5, 2.0),
        ),
        Family("ellipses", "ellipses and circles only, otherwise as loops", shapes=("ellipse",)),
        Family("rectangles", "rounded rectangles only, otherwise as loops", shapes=("rounded-rectangle",)),
        Family("eights", "figure-eights only (a crossing mid-lap), otherwise as loops", shapes=("figure-eight",)),
        Family("stars", "random star-shaped polygons with rounded corners, otherwise as loops", shapes=("star",)),
    )
}


def parse_family(text: str) -> tuple[str, int]:
    """``FAMILY:N`` as (family, N); a ValueError that names the families otherwise."""
    name, sep, count = text.partition(":")
    if not sep or name not in FAMILIES or not count.isdigit() or int(count) < 1:
        raise ValueError(f"expected FAMILY:N with FAMILY one of {', '.join(FAMILIES)} and N >= 1, not {text!r}")
    return name, int(count)


def world_id(landmarks: Sequence[Sequence[float]], waypoints: Sequence[Sequence[float]]) -> str:
    """The content hash of a world (its landmarks and waypoints as float64), 16 hex digits."""
    lm = np.ascontiguousarray(np.asarray(landmarks, dtype="<f8").reshape(-1, 2))
    wp = np.ascontiguousarray(np.asarray(waypoints, dtype="<f8").reshape(-1, 2))
    h = hashlib.sha256()
    for a in (lm, wp):
        h.update(len(a).to_bytes(8, "little"))
        h.update(a.tobytes())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------------------------------------
# Closed curves, counter-clockwise, through the origin heading +x


def _ellipse(rng: np.random.Generator, a: float, b: float) -> np.ndarray:
    t = np.linspace(0.0, 2 * math.pi, _DENSE, endpoint=False) - math.pi / 2
    return np.column_stack([a * np.cos(t), b * np.sin(t)])


def _rounded_rectangle(rng: np.random.Generator, a: float, b: float) -> np.ndarray:
    r = float(rng.uniform(MIN_TURN_RADIUS_M * 1.2, max(MIN_TURN_RADIUS_M * 1.25, 0.6 * min(a, b))))
    r = min(r, 0.95 * min(a, b))
    hx, hy = a - r, b - r
    corners = [(hx, -hy, -math.pi / 2), (hx, hy, 0.0), (-hx, hy, math.pi / 2), (-hx, -hy, math.pi)]
    pts: list[np.ndarray] = []
    for cx, cy, start in corners:  # each side, then the corner's quarter circle
        arc = np.linspace(start, start + math.pi / 2, 256, endpoint=False)
        pts.append(np.column_stack([cx + r * np.cos(arc), cy + r * np.sin(arc)]))
    ring = np.vstack(pts)
    return _resample_closed(np.vstack([[0.0, -b], ring]), _DENSE)  # from the bottom side's middle


def _figure_eight(rng: np.random.Generator, a: float, b: float) -> np.ndarray:
    t = np.linspace(0.0, 2 * math.pi, _DENSE, endpoint=False)
    return np.column_stack([a * np.sin(t), b * np.sin(t) * np.cos(t)])


def _star(rng: np.random.Generator, a: float, b: float) -> np.ndarray:
    n = int(rng.integers(5, 10))
    ang = np.sort(rng.uniform(0, 2 * math.pi, n))
    ang = (ang + np.linspace(0, 2 * math.pi, n, endpoint=False)) / 2  # spread: no two vertices together
    rad = rng.uniform(0.55, 1.0, n)
    poly = np.column_stack([a * rad * np.cos(ang), b * rad * np.sin(ang)])
    for _ in range(5):  # Chaikin corner cutting: a smooth, still star-shaped loop
        nxt = np.roll(poly, -1, axis=0)
        poly = np.column_stack([0.75 * poly + 0.25 * nxt, 0.25 * poly + 0.75 * nxt]).reshape(-1, 2)
    lowest = int(np.argmin(poly[:, 1]))
    return np.roll(poly, -lowest, axis=0)


_CURVES = {"ellipse": _ellipse, "rounded-rectangle": _rounded_rectangle, "figure-eight": _figure_eight, "star": _star}


def _resample_closed(pts: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along the closed polyline ``pts`` (from pts[0])."""
    ring = np.vstack([pts, pts[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ring, axis=0).T))])
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    ring, s = ring[keep], s[keep]
    q = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(q, s, ring[:, 0]), np.interp(q, s, ring[:, 1])])


def _to_start_pose(pts: np.ndarray) -> np.ndarray:
    """Move and turn the loop so that it starts at the origin heading +x, counter-clockwise."""
    x, y = pts[:, 0], pts[:, 1]
    if 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0:  # clockwise: reverse, same start
        pts = np.vstack([pts[:1], pts[:0:-1]])
    d = pts[1] - pts[-1]
    c, s = d / np.hypot(*d)
    rot = np.array([[c, s], [-s, c]])
    return (pts - pts[0]) @ rot.T


def turn_radius(pts: np.ndarray) -> float:
    """The smallest radius of curvature of a closed polyline (circumradius of each point triple)."""
    a, b, c = np.roll(pts, 1, axis=0), pts, np.roll(pts, -1, axis=0)
    ab, bc, ca = np.hypot(*(b - a).T), np.hypot(*(c - b).T), np.hypot(*(a - c).T)
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        r = np.where(cross > 1e-12, ab * bc * ca / (2 * cross), np.inf)
    return float(np.min(r))


def _drive_radius(pts: np.ndarray) -> float:
    """The tightest turn of a closed polyline, measured on 2 m steps (what the vehicle follows)."""
    length = float(np.sum(np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T)))
    return turn_radius(_resample_closed(pts, max(16, int(length / 2.0))))


def _distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Each point's distance to the nearest of the path's (dense) samples."""
    if not len(points):
        return np.zeros(0)
    d2 = ((points[:, None, :] - path[None, :, :]) ** 2).sum(axis=2)
    return np.sqrt(d2.min(axis=1))


# ---------------------------------------------------------------------------------------------
# Worlds


def generate_world(family: str, seed: int, index: int) -> dict[str, Any]:
    """World ``index`` of ``family`` drawn from ``seed``: a JSON-ready dict (see the module's doc)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown world family {family!r}: use one of {', '.join(FAMILIES)}")
    fam = FAMILIES[family]
    rng = np.random.default_rng([int(seed), int(index), zlib.crc32(family.encode())])
    shape = fam.shapes[int(rng.integers(len(fam.shapes)))]
    size = float(rng.uniform(*fam.size))
    aspect = float(rng.uniform(*fam.aspect))
    for _ in range(50):  # a loop that must grow by more than 30 % to be drivable is drawn again
        dense = _to_start_pose(_resample_closed(_CURVES[shape](rng, size, size * aspect), _DENSE))
        scale = max(1.0, MIN_TURN_RADIUS_M / _drive_radius(dense))
        if scale <= 1.3:
            break
    dense = dense * scale  # widen a loop too tight to drive
    length = float(np.sum(np.hypot(*np.diff(np.vstack([dense, dense[:1]]), axis=0).T)))
    n_wp = max(8, int(round(length / WAYPOINT_SPACING_M)))
    path = _resample_closed(dense, n_wp * 8)
    waypoints = np.vstack([path[8::8], [[0.0, 0.0]]])  # the last one closes the loop at the start
    density = float(rng.uniform(*fam.density))
    lo, hi = fam.distance
    landmarks = _path_landmarks(rng, path, length, density, lo, hi)
    clutter_rate = float(rng.uniform(*fam.clutter))
    clutter = _clutter(rng, path, clutter_rate, fam.clutter_clearance, landmarks)
    all_lm = np.vstack([landmarks, clutter]) if len(clutter) else landmarks
    lm_r = np.round(all_lm, 3) + 0.0  # + 0.0: no negative zeros in the JSON
    wp_r = np.round(waypoints, 3) + 0.0
    name = f"{family}-s{seed}-{index:03d}"
    return {
        "name": name,
        "description": f"swarmslam generated world {name}: a closed loop ({shape}) of {length:.0f} m, "
        f"{len(landmarks)} path landmarks, {len(clutter)} clutter landmarks",
        "family": family,
        "seed": int(seed),
        "index": int(index),
        "shape": shape,
        "parameters": {
            "size_m": round(size * scale, 3),
            "aspect": round(aspect, 4),
            "density_per_100m": round(density, 4),
            "distance_m": [lo, hi],
            "clutter_per_ha": round(clutter_rate, 4),
            "clutter_clearance_m": fam.clutter_clearance,
        },
        "features": {
            "loop_length_m": round(length, 3),
            "min_turn_radius_m": round(_drive_radius(path), 3),
            "path_landmarks": len(landmarks),
            "clutter_landmarks": len(clutter),
        },
        "landmarks": lm_r.tolist(),
        "waypoints": wp_r.tolist(),
    }


def _path_landmarks(
    rng: np.random.Generator, path: np.ndarray, length: float, density: float, lo: float, hi: float
) -> np.ndarray:
    """``density`` per 100 m, stratified by arc length, at lo..hi metres to either side."""
    n = max(3, int(round(density * length / 100.0)))
    seg = np.vstack([path, path[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(seg, axis=0).T))])
    tangent = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0)
    tangent /= np.hypot(*tangent.T)[:, None]
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    out: list[np.ndarray] = []
    for k in range(n):
        for _ in range(50):  # a landmark too near the path elsewhere or near another: draw again
            q = (k + rng.uniform()) * s[-1] / n
            i = min(int(np.searchsorted(s, q, side="right")) - 1, len(path) - 1)
            side = 1.0 if rng.uniform() < 0.5 else -1.0
            p = path[i] + side * float(rng.uniform(lo, hi)) * normal[i]
            near_path = _distance_to_path(p[None], path)[0] < 0.8 * lo
            near_lm = any(np.hypot(*(p - o)) < MIN_LANDMARK_SEPARATION_M for o in out)
            if not near_path and not near_lm:
                out.append(p)
                break
    return np.array(out).reshape(-1, 2)


def _clutter(
    rng: np.random.Generator, path: np.ndarray, per_ha: float, clearance: float, landmarks: np.ndarray
) -> np.ndarray:
    """Uniform landmarks in the loop's box widened by 2 x clearance, at least ``clearance`` from it."""
    if per_ha <= 0:
        return np.zeros((0, 2))
    lo, hi = path.min(axis=0) - 2 * clearance, path.max(axis=0) + 2 * clearance
    n = int(round(per_ha * float(np.prod(hi - lo)) / 10_000.0))
    out: list[np.ndarray] = []
    for _ in range(20 * max(n, 1)):
        if len(out) == n:
            break
        p = rng.uniform(lo, hi)
        if _distance_to_path(p[None], path)[0] >= clearance:
            out.append(p)
    return np.array(out).reshape(-1, 2)


def generate_family(family: str, seed: int, count: int) -> list[dict[str, Any]]:
    """Worlds 0 .. count - 1 of ``family`` drawn from ``seed``."""
    if count < 1:
        raise ValueError("count must be >= 1")
    return [generate_world(family, seed, i) for i in range(count)]


def world_json(world: Mapping[str, Any]) -> str:
    """The JSON text of a world: keys sorted, one coordinate pair a line, a final newline."""
    lines = ["{"]
    keys = sorted(world)
    for j, k in enumerate(keys):
        end = "," if j < len(keys) - 1 else ""
        v = world[k]
        if k in ("landmarks", "waypoints"):
            body = ",\n".join(f"  [{_num(x)}, {_num(y)}]" for x, y in v)
            lines.append(f' "{k}": [\n{body}\n ]{end}' if v else f' "{k}": []{end}')
        else:
            lines.append(f" {json.dumps(k)}: {json.dumps(v, sort_keys=True)}{end}")
    lines.append("}")
    return "\n".join(lines) + "\n"


def _num(x: float) -> str:
    return repr(float(x))


def write_family(family: str, seed: int, count: int, out: str | Path, progress: bool = False) -> list[Path]:
    """Write worlds 0 .. count - 1 of ``family`` as ``DIR/<name>.json``; returns the paths."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in tqdm(range(count), unit="world", desc="worlds", disable=not progress):
        w = generate_world(family, seed, i)
        path = out / f"{w['name']}.json"
        path.write_text(world_json(w))
        paths.append(path)
    return paths
