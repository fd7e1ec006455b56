"""Simulator: Bailey's true path to 1e-6 m, and a random stream that depends on the seed alone."""

from __future__ import annotations

import dataclasses

import numpy as np

from swarmslam.common.config import Scenario, make_filter_config
from swarmslam.common.tools.offline import sim_source
from swarmslam.common.world import load_world
from swarmslam.services.sim.step import Simulator, visible
from tests.conftest import BAILEY_PATH, short_config


def test_true_path_matches_bailey_to_1e6(bailey_mat):
    ref = np.loadtxt(BAILEY_PATH, delimiter=",", skiprows=1)
    sim = Simulator(load_world(str(bailey_mat)), Scenario(), seed=1)
    poses = []
    while not sim.state.done:
        poses.append(sim.step()[0][1]["pose"])
    poses = np.array(poses)
    assert len(poses) == len(ref) == 17382
    np.testing.assert_array_equal(np.arange(1, len(ref) + 1), ref[:, 0])
    err = np.hypot(poses[:, 0] - ref[:, 2], poses[:, 1] - ref[:, 3])
    assert err.max() < 1e-6
    assert np.abs(np.angle(np.exp(1j * (poses[:, 2] - ref[:, 4])))).max() < 1e-6


def test_noise_depends_on_seed_only(small_world):
    def stream(cfg):
        return [
            (t, m["u"].tobytes() if t == "control" else m.get("z", np.zeros(0)).tobytes())
            for _, t, m in sim_source(cfg)
            if t in ("control", "scan")
        ]

    a = short_config(small_world, "fastslam1", particles=5, seed=9)
    b = dataclasses.replace(a, filter=make_filter_config("fastslam2", particles=50))
    c = dataclasses.replace(a, seed=10)
    sa, sb, sc = stream(a), stream(b), stream(c)
    assert sa == sb
    assert sa != sc


def test_visible_field_of_view_and_range():
    lm = np.array([[5.0, 1.0], [-5.0, 1.0], [1.0, 5.0], [40.0, 0.0], [10.0, 8.0], [1.0, -5.0]])
    idx = visible(np.array([0.0, 0.0, 0.0]), lm, max_range=30.0, fov_deg=180.0)
    assert list(idx) == [0, 2, 4, 5]
    idx = visible(np.array([0.0, 0.0, np.pi / 2]), lm, max_range=30.0, fov_deg=180.0)
    assert list(idx) == [0, 1, 2, 4]
    idx = visible(np.array([0.0, 0.0, 0.0]), lm, max_range=30.0, fov_deg=90.0)
    assert list(idx) == [0, 4]


def test_default_world_is_shipped():
    w = load_world("default")
    assert w.landmarks.shape == (35, 2) and w.waypoints.shape == (17, 2)


def test_unreachable_waypoint_is_a_clear_error(tmp_path):
    import json

    import pytest

    p = tmp_path / "orbit.json"
    p.write_text(json.dumps({"landmarks": [[10, -8]], "waypoints": [[15, 0], [28, 8], [18, 18]]}))
    sim = Simulator(load_world(str(p)), Scenario(), seed=1)
    with pytest.raises(ValueError, match="circling"):
        while not sim.state.done:
            sim.step()
