"""common/studies/paired.py: the benchmark scripts' paired comparison table."""

from __future__ import annotations

from swarmslam.common.studies.paired import Column, median_of, paired_table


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
