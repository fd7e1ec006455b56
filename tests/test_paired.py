"""common/studies/paired.py: the benchmark scripts' paired comparison table."""

from __future__ import annotations

import numpy as np
import pytest

from swarmslam.common.studies.paired import Column, median_of, paired_table, pool_associations


def test_paired_table_counts_wins_against_each_groups_baseline():
    base = [{"e": v, "n": 1} for v in (1.0, 2.0, 3.0, 12.0)]
    better = [{"e": v, "n": 3} for v in (0.5, 2.5, 2.0, 11.0)]
    text = paired_table(
        {"a base": base, "a new": better},
        error="e",
        baseline=lambda name: "a base",
        columns=[Column("n", 4, ".0f", median_of("n"))],
    )
    head, _, row_base, row_new = text.splitlines()
    assert head.split()[-1] == "n"
    assert row_base.split()[2:] == ["4", "2.50", "1.75", "5.25", "1", "-", "-", "1"]
    cells = row_new.split()
    assert cells[7] == "3/4"  # 0.5 < 1, 2.0 < 3, 11 < 12; 2.5 > 2
    assert 0.0 < float(cells[8]) <= 1.0
    assert cells[9] == "3"


def test_association_pooling_weighs_runs_by_their_accepted_observations() -> None:
    known = [{"rmse_position_m": 1.0}, {"rmse_position_m": 2.0}]
    ml = [
        {"rmse_position_m": 2.0, "association_accepted": 100, "association_own_fraction": 0.5,
         "association_cluster_fraction": 0.4, "association_wrong_fraction": 0.1},
        {"rmse_position_m": 2.0, "association_accepted": 300, "association_own_fraction": 0.6,
         "association_cluster_fraction": 0.3, "association_wrong_fraction": 0.1},
    ]  # fmt: skip
    out = pool_associations(known, ml, 2000, np.random.default_rng(0))
    assert out["own"] == pytest.approx(230 / 400)  # not the mean of the two fractions (0.55)
    assert out["own_cluster"] == pytest.approx(360 / 400)
    assert out["wrong"] == pytest.approx(0.1)
    assert out["ratio"] == pytest.approx(2.0 / 1.5)
    assert out["ml_better"] == 0
    lo, hi = out["ratio_interval"]  # resampled pairs give 2/1, 2/1.5 or 2/2
    assert 1.0 <= lo < out["ratio"] < hi <= 2.0
    lo, hi = out["own_cluster_interval"]
    assert 0.9 - 1e-12 <= lo <= hi <= 0.9 + 1e-12  # both runs have 90 % in their own cluster
    with pytest.raises(ValueError, match="paired"):
        pool_associations(known, ml[:1], 10, np.random.default_rng(0))
