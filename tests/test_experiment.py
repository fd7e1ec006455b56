"""Monte Carlo experiments and their report: rows and traces, resuming, failed runs,
the paired statistics and verdicts on hand-made numbers, the rigid alignment.

One tiny experiment (the shipped small world, scenario bailey with one loop, FastSLAM 1.0 and 2.0,
5 particles, seeds 1 and 2, two worker processes) is run once per module.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from swarmslam.common.cli import main as cli
from swarmslam.common.studies import experiment as E
from swarmslam.common.studies import report as R
from swarmslam.services.evaluator.step import aligned_errors, rigid_align_2d

SPECS = E.make_specs(["bailey"], ["fastslam1", "fastslam2"], [5], runs=2, seed0=1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, E.ExperimentResult]:
    out = tmp_path_factory.mktemp("exp")
    res = E.run_experiment(SPECS, out, world="small", loops=1, workers=2, progress=False)
    return out, res


def test_specs_are_seed_major_and_unique() -> None:
    assert [(s.seed, s.variant) for s in SPECS] == [
        (1, "fastslam1"),
        (1, "fastslam2"),
        (2, "fastslam1"),
        (2, "fastslam2"),
    ]
    specs = E.make_specs(["paper"], ["fastslam1", "nf-pso"], [5], runs=1, weightings=["paper", "corrected"])
    assert [(s.variant, s.weighting) for s in specs] == [
        ("fastslam1", "paper"),
        ("nf-pso", "paper"),
        ("nf-pso", "corrected"),
    ]
    with pytest.raises(ValueError, match="unknown variant"):
        E.make_specs(["paper"], ["fastslam3"], [5], runs=1)
    suite = E.PRESETS["paper-suite"]
    assert len(E.make_specs(suite.scenarios, suite.variants, suite.particles, runs=2)) == 4 * (3 * 2 + 2) * 2


def test_tiny_experiment_rows_and_traces(tiny: tuple[Path, E.ExperimentResult]) -> None:
    out, res = tiny
    assert (res.ran, res.skipped, res.failed) == (4, 0, 0), res.failures
    rows = E.load_rows(out)
    assert {(r["variant"], r["seed"]) for r in rows} == {(v, s) for v in ("fastslam1", "fastslam2") for s in (1, 2)}
    for r in rows:
        assert r["ok"] and r["error"] is None and r["wall_s"] > 0
        assert (r["scenario"], r["particles"], r["loops"], r["world"]) == ("bailey", 5, 1, "small")
        assert 0 < r["rmse_position_m"] < 5 and r["diverged"] is False
        assert r["aligned_rmse_position_m"] <= r["rmse_position_m"] + 1e-9
        assert r["r_final_rel_err_range"] == pytest.approx(0.0, abs=1e-12)  # static R stays the truth
        tr = E.load_trace(out, r["key"])
        assert tr is not None and len(tr["t"]) == r["scans"] == 217
        # the trace's pose at each scan is the one the evaluator scored
        np.testing.assert_allclose(np.hypot(tr["err_x"], tr["err_y"]), tr["pos_err"], rtol=1e-4, atol=1e-5)
        assert np.all(tr["sigma_x"] > 0) and np.all(np.isfinite(tr["nees"]))
        assert tr["est_pose"].shape == tr["true_pose"].shape == (217, 3)
        assert tr["landmarks_est"].shape == (9, 2) and tr["landmarks_true"].shape == (9, 2)
    # paired seeds: the same seed saw the same truth whatever the variant
    t = {(r["variant"], r["seed"]): E.load_trace(out, r["key"]) for r in rows}
    np.testing.assert_array_equal(t["fastslam1", 1]["true_pose"], t["fastslam2", 1]["true_pose"])
    import pyarrow.parquet as pq

    table = pq.read_table(res.results_parquet)
    assert table.num_rows == 4 and set(E.METRICS) <= set(table.column_names)
    with open(res.results_csv) as fh:
        assert len(list(csv.DictReader(fh))) == 4


def test_rerun_skips_finished_runs(tiny: tuple[Path, E.ExperimentResult]) -> None:
    out, _ = tiny
    before = {p.name: p.stat().st_mtime_ns for p in (out / E.RUNS_DIR).iterdir()}
    res = E.run_experiment(SPECS, out, world="small", loops=1, workers=2, progress=False)
    assert (res.ran, res.skipped) == (0, 4)
    assert {p.name: p.stat().st_mtime_ns for p in (out / E.RUNS_DIR).iterdir()} == before
    assert len(json.loads((out / E.EXPERIMENT_FILE).read_text())["invocations"]) == 2
    # the command line builds the same configurations: everything is found stored
    argv = ["experiment", "--scenario", "bailey", "--variants", "fastslam1,fastslam2", "--particles", "5"]
    argv += ["--runs", "2", "--world", "small", "--loops", "1", "--out", str(out), "--quiet"]
    assert cli.main(argv) == 0
    invocations = json.loads((out / E.EXPERIMENT_FILE).read_text())["invocations"]
    assert (invocations[-1]["ran"], invocations[-1]["skipped"]) == (0, 4)


def test_every_option_has_help() -> None:
    parser = cli.build_parser()
    [sub] = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for name in ("experiment", "report"):
        cmd = sub.choices[name]
        assert cmd.description
        for action in cmd._actions:
            assert action.help, f"{name} {action.dest} has no help"


def test_a_failed_run_is_recorded_not_raised(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import swarmslam.common.tools.offline as offline

    def broken(*args: object, **kwargs: object) -> dict:
        raise ImportError("cannot import name 'sample_pso'")

    monkeypatch.setattr(offline, "run_offline", broken)
    res = E.run_experiment(SPECS[:1], tmp_path, world="small", loops=1, workers=0, progress=False)
    assert (res.ran, res.failed) == (1, 1)
    (row,) = E.load_rows(tmp_path)
    assert not row["ok"] and "sample_pso" in row["error"] and row["rmse_position_m"] is None
    assert E.load_trace(tmp_path, row["key"]) is None


def test_report_renders_figures_and_verdicts(tiny: tuple[Path, E.ExperimentResult]) -> None:
    out, _ = tiny
    assert cli.main(["report", str(out), "--proposed", "fastslam2"]) == 0
    text = (out / R.REPORT_NAME).read_text()
    for claim in ("(a)", "(b)", "(c)", "(d)", "(e)"):
        assert f"## Claim {claim}" in text
    assert "## Verdicts" in text and "**Verdict rule.**" in text
    assert re.search(r"\| M = 5 \| 2 \| .* \| \*\*inconclusive\*\* \|", text)  # 2 pairs: too few to tell
    images = re.findall(r"!\[[^]]*\]\(([^)]+)\)", text)
    assert {"figures/paths_bailey_m5.png", "figures/pose_error_bailey_m5.png", "figures/anees_bailey.png"} <= set(
        images
    )
    for img in images:
        assert (out / img).stat().st_size > 1000
    assert (out / R.GROUPS_CSV).exists()


def test_an_interrupted_invocation_stays_on_record(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    specs = E.make_specs(["bailey"], ["fastslam1"], [3], runs=1)

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(E, "_execute_all", interrupted)
    with pytest.raises(KeyboardInterrupt):
        E.run_experiment(specs, tmp_path, world="small", loops=1, workers=0, progress=False)
    (first,) = json.loads((tmp_path / E.EXPERIMENT_FILE).read_text())["invocations"]
    assert first["finished"] is False and first["runs_requested"] == 1
    monkeypatch.undo()
    res = E.run_experiment(specs, tmp_path, world="small", loops=1, workers=0, progress=False)
    assert res.ran == 1
    invocations = json.loads((tmp_path / E.EXPERIMENT_FILE).read_text())["invocations"]
    assert [i["finished"] for i in invocations] == [False, True] and invocations[1]["ran"] == 1
    (row,) = E.load_rows(tmp_path)
    assert row["git_revision"] == invocations[1]["git_revision"] != ""  # each run names its source revision
    assert cli.main(["report", str(tmp_path)]) == 0
    header = (tmp_path / R.REPORT_NAME).read_text().split("## Verdicts")[0]
    assert "over 1 finished invocation(s)" in header and "1 interrupted one(s)" in header
    assert f"Source revision(s) of the runs: {row['git_revision']} (1 runs); of the invocations" in header


def test_report_pairs_a_wrong_r_scenario_with_its_true_r_twin(tmp_path: Path) -> None:
    specs = E.make_specs(["paper", "paper-wrong-r", "bailey"], ["fastslam1"], [3], runs=2)
    E.run_experiment(specs, tmp_path, world="small", loops=1, workers=2, progress=False)
    data = R.ExperimentData(tmp_path)
    assert R.true_r_twin(data, "paper-wrong-r") == "paper"  # same simulator, filter at the true R
    assert R.true_r_twin(data, "paper") is None  # its only same-simulator scenario starts from a wrong R
    assert R.true_r_twin(data, "bailey") is None  # another simulator: no paired control
    assert cli.main(["report", str(tmp_path)]) == 0
    text = (tmp_path / R.REPORT_NAME).read_text()
    assert "Control: the static-R methods with the true R" in text
    assert re.search(r"\| fastslam1, M = 3 \| 2 \| .* \| \(inconclusive\) \|", text)


def test_paired_statistics_on_a_hand_made_table() -> None:
    a = {s: 10.0 for s in range(1, 7)}
    b = {s: 10.0 + s for s in range(1, 7)}  # a better on every seed by 1..6
    ps = E.paired_stats(a, b)
    assert (ps.n, ps.win_rate, ps.median_diff) == (6, 1.0, -3.5)
    assert ps.wilcoxon_p == pytest.approx(2 / 64)  # exact: only the all-negative sign pattern, both tails
    assert R.comparison_verdict(ps).label == "confirmed"
    assert R.comparison_verdict(E.paired_stats(b, a)).label == "not confirmed"
    d = [1, -2, -3, 4, -5, -6]  # W+ = 5: 10 of the 64 sign patterns have W+ <= 5
    ps = E.paired_stats({s: 10.0 + x for s, x in enumerate(d)}, {s: 10.0 for s in range(6)})
    assert ps.win_rate == pytest.approx(4 / 6)
    assert ps.wilcoxon_p == pytest.approx(20 / 64)
    assert R.comparison_verdict(ps).label == "inconclusive"
    tie = E.paired_stats({1: 1.0, 2: 2.0, 3: None}, {1: 1.0, 2: 3.0, 3: 1.0})  # None drops seed 3
    assert (tie.n, tie.win_rate) == (2, 0.75)
    assert E.median_ci(range(1, 11)) == (2.0, 9.0)  # n = 10: order statistics 2 and 9
    assert E.median_ci(range(5)) == (-math.inf, math.inf)
    assert E.robust_sd(np.array([1.0, 2.0, 3.0, 4.0, 100.0])) == pytest.approx(1.4826)  # MAD 1: the outlier aside
    assert E.chi2_band(1) == pytest.approx((0.2158, 9.348), abs=1e-3)
    assert E.chi2_band(50) == pytest.approx((2.360, 3.716), abs=1e-3)
    assert E.exact_mcnemar_p([True] * 6, [False] * 6) == pytest.approx(2 / 64)
    v, med, ci, _ = R.equivalence_verdict([math.log(1.0 + 0.01 * k) for k in range(-5, 5)])
    assert v.label == "confirmed" and ci[0] > 0.9 and ci[1] < 1.1


def test_rigid_alignment_recovers_rotation_and_translation() -> None:
    rng = np.random.default_rng(4)
    truth = rng.uniform(-50, 50, size=(12, 2))
    theta, t = math.radians(23.0), np.array([4.0, -7.5])
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    est = (truth - t) @ rot  # the truth is rot @ est + t
    th, tt = rigid_align_2d(est, truth)
    assert th == pytest.approx(theta, abs=1e-12)
    np.testing.assert_allclose(tt, t, atol=1e-10)
    path_true = np.column_stack([rng.uniform(-40, 40, size=(30, 2)), rng.uniform(-3, 3, 30)])
    path_est = np.column_stack([(path_true[:, :2] - t) @ rot, path_true[:, 2] - theta])
    out = aligned_errors(dict(enumerate(est)), dict(enumerate(truth)), path_est, path_true)
    assert out is not None
    assert out["aligned_rmse_position_m"] < 1e-9 and out["aligned_map_rmse_m"] < 1e-9
    assert out["alignment_rotation_deg"] == pytest.approx(23.0)


def test_report_names_a_world_without_the_machines_path():
    assert R.world_label("/home/someone/data/bailey/example_webmap.mat") == "example_webmap.mat"
    assert R.world_label("small") == "small"


def test_every_claims_table_has_the_smoothers_rows_and_ratios(tmp_path: Path) -> None:
    """With isam2 and batch runs, each claim with runs gains the smoother's rows and each filter's RMS
    position error as a ratio to the smoother's online and smoothed error, paired by seed."""
    specs = E.make_specs(["bailey", "paper-lownoise"], ["fastslam1", "fastslam2", "isam2", "batch"], [5], runs=2)
    E.run_experiment(specs, tmp_path, world="small", loops=1, workers=0, progress=False)
    assert cli.main(["report", str(tmp_path), "--proposed", "fastslam2"]) == 0
    text = (tmp_path / R.REPORT_NAME).read_text()
    rows = {(r["scenario"], r["variant"], r["seed"]): r["rmse_position_m"] for r in E.load_rows(tmp_path)}
    for claim, sc in (("(a)", "bailey"), ("(c)", "paper-lownoise"), ("(e)", "bailey")):
        section = text.split(f"## Claim {claim}")[1].split("\n## ")[0]
        assert f"Against the factor-graph smoother in `{sc}`" in section, claim
        online = float(np.median([rows[(sc, "isam2", s)] for s in (1, 2)]))
        assert f"| iSAM2 online | – | 2 | {online:.2f} [" in section, claim
        assert "| batch (smoothed) | – | 2 | " in section, claim
        for meth in ("fastslam1", "fastslam2"):
            ratios = [
                float(np.median([rows[(sc, meth, s)] / rows[(sc, sm, s)] for s in (1, 2)])) for sm in ("isam2", "batch")
            ]
            assert (
                f"| {ratios[0]:.2f} (2) | {ratios[1]:.2f} (2) |"
                in section.split(f"\n| {meth} | 5 | 2 |")[1].split("\n")[0]
            ), (claim, meth)
