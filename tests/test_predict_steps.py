"""``PoseFilter.predict_steps`` (an interval's control steps in one call, as the offline engine
runs them) equals the steps one by one, with ``estimate`` after each, to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from swarmslam.common.config import load_scenario, make_filter_config
from swarmslam.common.models import MotionModel
from swarmslam.services.pose_filter.step import PoseFilter

CASES = [  # scenario, motion model: Bailey's noise per step, and UTIAS's per unit time with a speed scale
    ("bailey", MotionModel("bicycle", 4.0)),
    ("utias", MotionModel("unicycle")),
    ("victoria-park", MotionModel("ackermann", 2.83, 0.76)),
]


def _pair(scenario: str, motion: MotionModel, variant: str) -> tuple[PoseFilter, PoseFilter]:
    sc = load_scenario(scenario)
    fc = make_filter_config(variant, particles=37)
    pfs = tuple(PoseFilter(fc, sc, 11, np.array([1.0, -2.0, 0.3]), motion) for _ in range(2))
    logw = np.log(np.random.default_rng(3).uniform(0.1, 1.0, 37))
    for pf in pfs:
        pf.logw = logw - np.logaddexp.reduce(logw)  # weights that are not uniform: the estimate uses them
    return pfs


@pytest.mark.parametrize(("scenario", "motion"), CASES)
@pytest.mark.parametrize("variant", ["fastslam1", "fastslam2"])
def test_predict_steps_equals_one_step_at_a_time(scenario, motion, variant):
    rng = np.random.default_rng(5)
    us = np.column_stack([rng.uniform(0.0, 3.0, 9), rng.uniform(-0.3, 0.3, 9)])
    us[4] = 0.0  # a standing step (no noise per unit time)
    dts = rng.uniform(0.01, 0.05, 9)
    want = np.ones(9, bool)
    want[-1] = False  # the step a scan follows: no estimate
    batched, stepped = _pair(scenario, motion, variant)
    got = batched.predict_steps(us, dts, want)
    for j in range(9):
        stepped.predict(us[j].copy(), float(dts[j]))
        if want[j]:
            est = stepped.estimate()
            for key in ("mean", "cov", "best"):
                assert np.array_equal(got[j][key], est[key]), (j, key)
            assert got[j]["neff"] == est["neff"]
        else:
            assert got[j] is None
    assert np.array_equal(batched.poses, stepped.poses)
    assert np.array_equal(batched.pv, stepped.pv)
