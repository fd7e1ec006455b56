"""The scenario's calibration of a vehicle and its sensor: a steering zero offset and a sensor's yaw.

A steering offset is added to every steering reading before the filters predict; a sensor mounted
with a yaw sees bearings turned by it, which the filters turn back. Both reach the numbers exactly
as if the data had been corrected beforehand.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from swarmslam.common import association
from swarmslam.common.config import Scenario, load_scenario, make_filter_config
from swarmslam.common.models import MotionModel, calibrate_controls, control_calibration, rotate_bearings
from swarmslam.common.tools.offline import run_offline
from swarmslam.services.pose_filter.step import PoseFilter
from tests.test_association import EVIDENCE, R, ml_config, new_maps


def test_calibration_of_controls_and_bearings():
    assert control_calibration(1.0, 1.0, 0.0) is None
    us = np.array([[2.0, 0.1], [0.0, -0.2]])
    assert calibrate_controls(us, None) is us
    got = calibrate_controls(us, control_calibration(1.0, 1.07, 0.25))
    np.testing.assert_array_equal(got, us * [1.0, 1.07] + [0.0, math.radians(0.25)])
    scan = {"scan": 0, "z": np.array([[5.0, 3.1], [7.0, -0.5]])}
    assert rotate_bearings(scan, 0.0) is scan
    turned = rotate_bearings(scan, 10.0)
    np.testing.assert_allclose(turned["z"][:, 1], [3.1 + math.radians(10.0) - 2 * math.pi, -0.5 + math.radians(10.0)])
    np.testing.assert_array_equal(scan["z"][:, 1], [3.1, -0.5])  # the message itself is untouched


def test_a_steering_offset_is_for_car_models_only():
    with pytest.raises(ValueError, match="steer_offset_deg"):
        Scenario(motion_model="unicycle", steer_offset_deg=0.5)


@pytest.mark.parametrize("variant", ["fastslam1", "fastslam2"])
def test_the_pose_filter_predicts_with_the_offset_steering(variant):
    """With steer_offset_deg the particles move exactly as without it on controls that carry it."""
    sc = dataclasses.replace(load_scenario("victoria-park"), steer_offset_deg=0.0)
    fc = make_filter_config(variant, particles=16)
    motion = MotionModel("ackermann", 2.83, 0.76)
    start = np.array([1.0, -2.0, 0.3])
    calibrated = PoseFilter(fc, dataclasses.replace(sc, steer_offset_deg=0.4), 3, start, motion)
    corrected = PoseFilter(fc, sc, 3, start, motion)
    rng = np.random.default_rng(1)
    us = np.column_stack([rng.uniform(1.0, 3.0, 8), rng.uniform(-0.2, 0.2, 8)])
    dts = np.full(8, 0.025)
    calibrated.predict_steps(us, dts, np.zeros(8, bool))
    corrected.predict_steps(us + [0.0, math.radians(0.4)], dts, np.zeros(8, bool))
    np.testing.assert_array_equal(calibrated.poses, corrected.poses)
    plain = PoseFilter(fc, sc, 3, start, motion)
    plain.predict_steps(us, dts, np.zeros(8, bool))
    assert np.abs(plain.poses - calibrated.poses).max() > 1e-3  # the offset moved them


def test_a_sensor_mounted_with_a_yaw_is_modelled(monkeypatch):
    """The simulator observes from a sensor turned 20° left; the filters, turning its bearings back,
    track as with the sensor facing ahead (over 360°, where the yaw changes nothing the sensor
    sees), and lose the map when they do not."""
    base = ml_config("fastslam1")
    base = dataclasses.replace(base, scenario=dataclasses.replace(base.scenario, fov_deg=360.0))
    ahead = run_offline(base)
    turned = dataclasses.replace(base, scenario=dataclasses.replace(base.scenario, sensor_yaw_deg=20.0))
    s = run_offline(turned)
    assert s["landmarks_matched"] == 9 and s["final_map_duplicates"] == 0
    assert s["rmse_position_m"] == pytest.approx(ahead["rmse_position_m"], rel=0.01)
    monkeypatch.setattr(association, "rotate_bearings", lambda scan, yaw: scan)
    ignored = run_offline(turned)
    assert ignored["rmse_position_m"] > 3.0 * s["rmse_position_m"] + 1.0, (
        ignored["rmse_position_m"],
        s["rmse_position_m"],
    )


def test_the_mapper_counts_misses_in_the_turned_field():
    """A sensor turned 40° right of the heading: landmarks behind the unturned field but inside the
    turned one are in view, collect misses and go; without the yaw they stay."""
    facing = np.array([[0.0, 0.0, math.pi / 2 + 0.5]])  # the landmarks at (10, 0) and (10, 5) lie 2.07 rad right
    for yaw, left in ((0.0, 2), (-40.0, 0)):
        maps = new_maps(1)
        for scan in (1, 2):
            maps.apply(
                maps.prior(facing, 33.0),
                np.zeros((1, 0), dtype=np.int64),
                facing,
                np.zeros((0, 2)),
                R,
                scan,
                **EVIDENCE,
                fov_yaw_deg=yaw,
            )
        assert maps.sizes().tolist() == [left], yaw
