"""World families: the same seed gives the same bytes, every loop is closed and drivable from the
simulator's start pose, landmark counts and distances are what the family states, and an
experiment over a family runs every configuration on each world, identified by its content."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from swarmslam.common.cli import main as cli
from swarmslam.common.config import Scenario
from swarmslam.common.studies import experiment as E
from swarmslam.common.studies import worlds as W
from swarmslam.common.world import load_world
from swarmslam.services.sim.step import compute_steering


def test_same_seed_same_bytes_other_seed_other_world(tmp_path: Path) -> None:
    a = [W.world_json(w) for w in W.generate_family("loops-clutter", 7, 4)]
    b = [W.world_json(w) for w in W.generate_family("loops-clutter", 7, 4)]
    assert a == b and len(set(a)) == 4
    assert W.world_json(W.generate_world("loops-clutter", 8, 0)) != a[0]
    for run in ("one", "two"):
        assert (
            cli.main(
                ["world", "generate", "loops", "--seed", "3", "--count", "3", "--out", str(tmp_path / run), "--quiet"]
            )
            == 0
        )
    one = {p.name: p.read_bytes() for p in (tmp_path / "one").iterdir()}
    assert one == {p.name: p.read_bytes() for p in (tmp_path / "two").iterdir()} and len(one) == 3
    assert one["loops-s3-000.json"].decode() == W.world_json(W.generate_world("loops", 3, 0))


def test_every_shape_occurs_and_files_load_as_worlds(tmp_path: Path) -> None:
    shapes = {w["shape"] for w in W.generate_family("loops", 1, 24)}
    assert shapes == set(W.SHAPES)
    [path] = W.write_family("stars", 2, 1, tmp_path)
    world = load_world(str(path))
    d = json.loads(path.read_text())
    np.testing.assert_array_equal(world.landmarks, np.array(d["landmarks"]))
    assert (
        E.world_source(str(path)).ident
        == E.world_source(d).ident
        == f"sha256:{W.world_id(d['landmarks'], d['waypoints'])}"
    )


def _drive(waypoints: np.ndarray) -> np.ndarray | None:
    """The true path the simulator's waypoint follower drives (no noise), None if it orbits."""
    sc = Scenario()
    x, g, iwp, since, path = (0.0, 0.0, 0.0), 0.0, 0, 0, []
    while True:
        g2, iwp2 = compute_steering(
            x, waypoints, iwp, sc.at_waypoint, g, math.radians(sc.steer_rate_deg), math.radians(sc.max_steer_deg), sc.dt
        )
        if iwp2 == -1:
            return np.array(path)
        since = 0 if iwp2 != iwp else since + 1
        if since * sc.dt * sc.speed > 100:
            return None
        g, iwp = g2, iwp2
        v = sc.speed * sc.dt
        x = (x[0] + v * math.cos(g + x[2]), x[1] + v * math.sin(g + x[2]), x[2] + v * math.sin(g) / sc.wheelbase)
        path.append(x[:2])


@pytest.mark.parametrize("family", sorted(W.FAMILIES))
def test_closed_drivable_loops_with_the_stated_landmarks(family: str) -> None:
    fam = W.FAMILIES[family]
    for w in W.generate_family(family, 5, 2):
        wp, lm = np.array(w["waypoints"]), np.array(w["landmarks"])
        f, p = w["features"], w["parameters"]
        # closed: from the start pose (origin, heading +x) around and back to the origin
        assert wp[-1].tolist() == [0.0, 0.0] and wp[0][0] > 0 and abs(wp[0][1]) < 0.2 * wp[0][0] + 0.5
        gaps = np.hypot(*np.diff(np.vstack([[0.0, 0.0], wp]), axis=0).T)
        assert np.all(np.abs(gaps - W.WAYPOINT_SPACING_M) < 0.35 * W.WAYPOINT_SPACING_M), gaps
        assert f["min_turn_radius_m"] >= 0.9 * W.MIN_TURN_RADIUS_M
        assert abs(f["loop_length_m"] - gaps.sum()) < 0.02 * f["loop_length_m"]
        driven = _drive(wp)
        assert driven is not None, f"{w['name']}: the vehicle orbits a waypoint"
        assert np.hypot(*driven[-1]) < 1.5  # back at the start
        ring = W._resample_closed(wp, 4000)
        assert W._distance_to_path(driven[::10], ring).max() < 1.0  # it stays on the loop
        # landmarks: the stated density per 100 m (within 5 %, a few redraws may give up), at the stated distance
        n_path, n_clutter = f["path_landmarks"], f["clutter_landmarks"]
        assert len(lm) == n_path + n_clutter
        expected = max(3, round(p["density_per_100m"] * f["loop_length_m"] / 100))
        assert 0.95 * expected <= n_path <= expected
        lo, hi = fam.distance
        d = W._distance_to_path(lm[:n_path], ring)  # to the waypoints' chords: up to s^2 / 8R = 0.8 m off the curve
        assert d.min() >= 0.8 * lo - 1.0 and d.max() <= hi + 1.0, (d.min(), d.max())
        sep = np.hypot(*(lm[:n_path, None] - lm[None, :n_path]).transpose(2, 0, 1)) + np.eye(n_path) * 1e9
        assert sep.min() >= W.MIN_LANDMARK_SEPARATION_M - 1e-3
        if fam.clutter == (0.0, 0.0):
            assert n_clutter == 0
        else:
            assert n_clutter > 0
            assert W._distance_to_path(lm[n_path:], ring).min() >= fam.clutter_clearance - 1.0


def test_family_names_and_counts_are_checked() -> None:
    assert W.parse_family("loops:6") == ("loops", 6)
    for bad in ("loops", "loops:0", "nope:3", "loops:x"):
        with pytest.raises(ValueError, match="FAMILY:N"):
            W.parse_family(bad)
    with pytest.raises(ValueError, match="unknown world family"):
        W.generate_world("nope", 1, 0)


def test_an_experiment_over_a_family_pairs_by_world_and_seed(tmp_path: Path) -> None:
    specs = E.make_specs(["bailey"], ["fastslam1"], [5], runs=1)
    res = E.run_experiment(specs, tmp_path, worlds="ellipses:2", loops=1, workers=0, progress=False)
    assert (res.ran, res.failed) == (2, 0), res.failures
    rows = E.load_rows(tmp_path)
    assert sorted(r["world_name"] for r in rows) == ["ellipses-s1-000", "ellipses-s1-001"]
    assert len({r["world"] for r in rows}) == 2 and all(r["world"].startswith("sha256:") for r in rows)
    files = sorted((tmp_path / E.WORLDS_DIR).glob("*.json"))
    assert [E.world_source(str(p)).ident for p in files] == [
        r["world"] for r in sorted(rows, key=lambda r: r["world_name"])
    ]
    for r in rows:
        w = json.loads((tmp_path / E.WORLDS_DIR / f"{r['world_name']}.json").read_text())
        assert r["loop_length_m"] == pytest.approx(w["features"]["loop_length_m"], rel=0.03)
        assert r["landmarks_in_view_mean"] > 0.5
    again = E.run_experiment(specs, tmp_path, worlds="ellipses:2", loops=1, workers=0, progress=False)
    assert (again.ran, again.skipped) == (0, 2)
    with pytest.raises(ValueError, match="not both"):
        E.run_experiment(specs, tmp_path, world="small", worlds="ellipses:2", workers=0, progress=False)


def _pairs(logs_by_world: dict[str, list[float]]) -> dict[str, list[tuple[int, float, float]]]:
    """Synthetic pairs with the given log-ratios: B = 2 m, A = 2 m x exp(log-ratio)."""
    return {w: [(s, 2.0 * math.exp(v), 2.0) for s, v in enumerate(logs)] for w, logs in logs_by_world.items()}


def test_the_grouped_test_on_a_known_answer() -> None:
    from swarmslam.common.studies import grouped as G
    from swarmslam.common.studies import report as R

    spread = [-0.1, -0.05, 0.0, 0.05, 0.1]
    # every world better by a factor about 0.8: the exact Wilcoxon and sign test of 6 worlds give 2 / 2^6
    better = _pairs({f"w{i}": [math.log(0.8) + 0.01 * i + d for d in spread] for i in range(6)})
    g = G.grouped_comparison(better)
    assert (g.worlds, g.pairs, g.worlds_won) == (6, 30, 6)
    assert g.across_p == pytest.approx(2 / 64) and g.sign_p == pytest.approx(2 / 64)
    assert g.gain == pytest.approx(0.8 * math.exp(0.025), rel=1e-9) and g.ci[1] < 1
    assert R.grouped_verdict(g).label == "confirmed"
    assert G.grouped_comparison(better).ci == g.ci  # a fixed bootstrap seed
    # one world wins all of its 40 seeds, five others are even: the pairs as if independent say "better",
    # the test over worlds does not, and the interval over worlds covers 1
    one = {"big": [math.log(0.5) + 0.001 * k for k in range(40)]}
    one |= {f"even{i}": [(-1) ** i * 0.01 + d for d in spread] for i in range(5)}
    g = G.grouped_comparison(_pairs(one))
    assert g.naive_p < 1e-4 and g.across_p > 0.3 and g.ci[0] < 1 < g.ci[1]
    assert R.grouped_verdict(g).label == "inconclusive"
    # the stratified signed-rank statistic by hand: strata [1, 2, 3] twice, W+ = 6 against 3, var 3.5, weights 1/4
    z = 2 * 0.25 * 3 / math.sqrt(2 * 0.25**2 * 3.5)
    from scipy import stats

    assert G.stratified_signed_rank_p([np.array([1.0, 2, 3])] * 2) == pytest.approx(2 * stats.norm.sf(z))


def test_the_report_gives_per_world_and_pooled_verdicts(tmp_path: Path) -> None:
    from swarmslam.common.studies import report as R

    specs = E.make_specs(["bailey"], ["fastslam1", "pso"], [5], runs=1)
    E.run_experiment(specs, tmp_path, worlds="ellipses:2", loops=1, workers=0, progress=False)
    rep = R.build_report(tmp_path)
    text = rep.path.read_text()
    assert "## Many worlds" in text and "pso against fastslam1, M = 5, scenario bailey" in text
    assert "ellipses-s1-000" in text and "ellipses-s1-001" in text and "2 worlds (< 5)" in text
    assert (tmp_path / "figures" / "worlds_gain_bailey_pso_m5.png").exists()


def test_claim_b_over_worlds_is_an_equivalence_with_the_world_as_unit() -> None:
    from swarmslam.common.studies import grouped as G
    from swarmslam.common.studies import report as R

    spread = [-0.1, -0.05, 0.0, 0.05, 0.1]
    # 20 worlds whose ratio RMSE(5) / RMSE(20) is about 1: the interval over worlds lies within ±25 %
    even = G.grouped_comparison(
        _pairs({f"w{i:02d}": [0.004 * (i - 10) + d for d in spread] for i in range(20)}), n_boot=500
    )
    assert R.grouped_equivalence_verdict(even).label == "confirmed"
    # every world 1.6 times worse with 5 particles: outside the band
    worse = G.grouped_comparison(
        _pairs({f"w{i:02d}": [math.log(1.6) + 0.01 * i + d for d in spread] for i in range(8)})
    )
    assert R.grouped_equivalence_verdict(worse).label == "not confirmed" and worse.ci[0] > 1.25
    # a ratio of about 1 but over 3 worlds only
    few = G.grouped_comparison(_pairs({f"w{i}": spread for i in range(3)}))
    assert R.grouped_equivalence_verdict(few).label == "inconclusive"


class _Rows:
    """The slice of ExperimentData that the report's particle-count section reads."""

    def __init__(self, rows: list[dict]) -> None:
        self.rows = rows
        self.scenarios, self.methods, self.particles = ["bailey"], ["nf-pso"], [5, 20]

    def group(self, sc: str, meth: str, m: int) -> list[dict]:
        return [r for r in self.rows if (r["scenario"], r["method"], r["particles"]) == (sc, meth, m)]


def test_the_report_tests_claim_b_per_world_pair() -> None:
    from swarmslam.common.studies import report as R

    rows = []
    for w in range(6):
        for seed in range(1, 6):
            base = 1.0 + 0.3 * w + 0.01 * seed  # worlds differ in difficulty; 5 particles are 1.1 x worse
            for m, f in ((5, 1.1), (20, 1.0)):
                rows.append(
                    {"scenario": "bailey", "method": "nf-pso", "particles": m, "world": f"w{w}", "seed": seed,
                     "rmse_position_m": base * f, "loop_length_m": 100.0 + w}
                )  # fmt: skip
    text = R.particle_count_over_worlds(_Rows(rows))  # type: ignore[arg-type]
    assert "### Particle count over worlds: claim (b)" in text
    row = next(line for line in text.splitlines() if line.startswith("| nf-pso, scenario bailey"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "**confirmed**" and cells[2:5] == ["6", "30", "1.10"]
    assert "0/6" in cells  # in no world are 5 particles better


def test_the_report_tests_claim_e_per_world_pair() -> None:
    from swarmslam.common.studies import report as R

    rows = []
    for w in range(6):
        for seed in range(1, 6):
            # nf-pso's mean NEES is 3 x 10^0.2, FastSLAM 1.0's 3 x 10^(0.5 + ...): the distances' ratio is below 1
            for meth, decades in (("nf-pso", 0.2), ("fastslam1", 0.5 + 0.01 * w + 0.002 * seed)):
                rows.append(
                    {"scenario": "bailey", "method": meth, "particles": 5, "world": f"w{w}", "seed": seed,
                     "nees_pose_mean": 3.0 * 10**decades}
                )  # fmt: skip
    data = _Rows(rows)
    data.particles = [5]
    text = R.consistency_over_worlds(data, "nf-pso", "fastslam1")  # type: ignore[arg-type]
    row = next(line for line in text.splitlines() if line.startswith("| bailey, M = 5"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:4] == ["**confirmed**", "6/6", "30/30"]
    assert float(cells[4]) < 0.41  # 0.2 / (0.5 + ...)
    assert R.consistency_over_worlds(data, "fastslam1", "fastslam1") == ""


def test_claims_c_and_d_are_told_world_by_world(tmp_path: Path) -> None:
    from swarmslam.common.studies import report as R

    rows = []
    for w in range(3):
        for seed in range(1, 5):
            # paper-lownoise: FastSLAM 1.0 diverges in every seed of worlds 0 and 1, nf-pso in world 1 only
            for meth, div in (("fastslam1", w < 2), ("nf-pso", w == 1)):
                rows.append({"scenario": "paper-lownoise", "method": meth, "particles": 5, "world": f"w{w}",
                             "world_name": f"world-{w}", "seed": seed, "diverged": div})  # fmt: skip
            # paper-wrong-r: nf-pso's R ends 5 % off in worlds 0 and 2, 50 % off in world 1
            err = 0.5 if w == 1 else 0.05
            rows.append({"scenario": "paper-wrong-r", "method": "nf-pso", "particles": 5, "world": f"w{w}",
                         "world_name": f"world-{w}", "seed": seed, "r_final_rel_err_range": -err,
                         "r_final_rel_err_bearing": err})  # fmt: skip
    data = _Rows(rows)
    data.particles, data.out, data.bound = [5], tmp_path, 10.0
    data.worlds = ["w0", "w1", "w2"]
    text = R.claims_cd_per_world(data, "nf-pso", "fastslam1")  # type: ignore[arg-type]
    assert "in 1 of 3 worlds" in text and "| world-0 | 4/4 | 0/4 | yes |" in text
    assert "| world-1 | 4/4 | 4/4 | no |" in text and "| world-2 | 0/4 | 0/4 | no |" in text
    assert "in 2 of 3 (world, particle count) cells" in text and "| world-1 | 5 | 4 | 0.50 | 0.50 | no |" in text
