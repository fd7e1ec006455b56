"""Evaluator math: the per-scan map error kept incrementally."""

from __future__ import annotations

import numpy as np
import pytest

from swarmslam.services.evaluator.step import MapErrorTracker, map_rmse


def test_incremental_map_rmse_equals_the_full_recomputation():
    rng = np.random.default_rng(6)
    truth = {i: rng.normal(size=2) * 50 for i in range(200)}
    tracker, est = MapErrorTracker(truth), {}
    for _ in range(300):
        ids = rng.choice(220, size=8, replace=False)  # ids of 200 and above have no truth
        means = rng.normal(size=(8, 2)) * 50
        tracker.update(ids, means)
        est.update({int(i): m for i, m in zip(ids, means, strict=True)})
        assert tracker.rmse() == pytest.approx(map_rmse(est, truth), rel=1e-12)
