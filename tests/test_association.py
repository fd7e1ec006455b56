"""Unknown data association (common/association.py, kernels.associate, mapper/associated_maps.py,
evaluator/association_eval.py): decisions per particle, mutual exclusion, new landmarks, evidence."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from swarmslam.common import codec
from swarmslam.common import kernels as K
from swarmslam.common.association import NEW, REJECTED, in_view, log_p0, new_label
from swarmslam.common.config import RunConfig, load_scenario, make_filter_config
from swarmslam.common.tools.offline import run_offline
from swarmslam.services.evaluator.association_eval import AssociationScorer, clusters, duplicate_fraction, match_map
from swarmslam.services.mapper.associated_maps import AssociatedMaps

R = np.diag([0.1**2, math.radians(1.0) ** 2])
GATE = -2.0 * math.log1p(-0.999)  # 13.8
NEW_D2 = -2.0 * math.log1p(-0.999999)  # 27.6


EVIDENCE = {"t": 0.0, "hit": 1.0, "miss": 0.5, "max_range": 30.0, "fov_deg": 180.0, "view_margin": 1.0}
"""The evidence settings of the maps' ``apply`` calls below (a sensor seeing 30 m over 180°)."""


def measure(pose: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """Noise-free range and bearing of landmarks (n, 2) from pose (3,)."""
    d = lm - pose[:2]
    return np.stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0]) - pose[2]], axis=1)


def run_associate(poses, z, means, covs=None, valid=None, pv=None):
    m, k = means.shape[:2]
    covs = np.broadcast_to(0.01 * np.eye(2), (m, k, 2, 2)).copy() if covs is None else covs
    valid = np.ones((m, k), dtype=bool) if valid is None else valid
    pv = np.zeros((m, 3, 3)) if pv is None else pv
    col, ll, _ = K.associate(poses, z, means, covs, covs, valid, R, pv, GATE, NEW_D2)
    return col, ll


def test_two_close_landmarks_are_told_apart_by_each_particles_pose():
    """Landmarks 1 m apart; the observation lies between them; particles 0.6 m apart in y associate
    it with the landmark each of them is nearer to."""
    lms = np.array([[10.0, -0.5], [10.0, 0.5]])
    truth = np.array([0.0, 0.0, 0.0])
    z = measure(truth, np.array([[10.0, 0.0]]))  # midway, seen from the origin
    poses = np.array([[0.0, 0.45, 0.0], [0.0, -0.45, 0.0]])  # shifted: the point moves with the pose
    col, ll = run_associate(poses, z, np.broadcast_to(lms, (2, 2, 2)).copy())
    assert col[0, 0] == 1 and col[1, 0] == 0  # y + 0.45 sees it at 0.45: the upper landmark
    assert np.all(np.isfinite(ll))


def test_new_landmark_threshold_and_the_rejection_band():
    pose = np.zeros((1, 3))
    lm = np.array([[[10.0, 0.0]]])
    cov = np.array([[[[1e-4, 0.0], [0.0, 1e-4]]]])
    s_rr = R[0, 0] + 1e-4  # range variance of the innovation
    for extra, want in [(1.0, 0), (math.sqrt(20.0), REJECTED), (math.sqrt(40.0), NEW)]:
        z = np.array([[10.0 + extra * math.sqrt(s_rr), 0.0]])  # d² = extra² in range alone
        col, _ = run_associate(pose, z, lm, cov)
        assert col[0, 0] == want, extra
    assert 13.0 < GATE < 14.0 and 27.0 < NEW_D2 < 28.0


def test_mutual_exclusion_gives_each_landmark_one_observation():
    """Two observations near one landmark: the better one takes it, the other is rejected (it is
    within the gate of a taken landmark), not associated twice."""
    pose = np.zeros((1, 3))
    lm = np.array([[[10.0, 0.0]]])
    z = np.array([[10.05, 0.0], [10.0, 0.0]])
    col, _ = run_associate(pose, z, lm)
    assert col[0].tolist() == [REJECTED, 0]


def test_pose_spread_widens_the_gate():
    """A 2 m offset is far outside R alone, inside once the pose covariance (1 m² in x) is added."""
    pose = np.zeros((1, 3))
    lm = np.array([[[12.0, 0.0]]])
    z = measure(np.zeros(3), np.array([[10.0, 0.0]]))
    assert run_associate(pose, z, lm)[0][0, 0] == NEW
    pv = np.diag([1.0, 1.0, 1e-4])[None]
    assert run_associate(pose, z, lm, pv=pv)[0][0, 0] == 0


def test_log_p0_is_the_density_at_the_gate():
    p = 0.999
    want = -0.5 * GATE - math.log(2 * math.pi) - 0.5 * math.log(np.linalg.det(R))
    assert log_p0(R, p) == pytest.approx(want, rel=1e-12)
    with pytest.raises(ValueError):
        log_p0(R, 1.0)


def test_in_view_respects_range_field_and_margin():
    pose = np.array([[0.0, 0.0, 0.0]])
    lm = np.array([[[5.0, 0.0], [-5.0, 0.0], [29.5, 0.0], [0.5, 10.0]]])
    ok = in_view(pose, lm, 30.0, 180.0, margin=1.0)
    assert ok.tolist() == [[True, False, False, False]]


def new_maps(m: int = 2) -> AssociatedMaps:
    maps = AssociatedMaps(m, capacity=2)
    poses = np.zeros((m, 3))
    z = measure(np.zeros(3), np.array([[10.0, 0.0], [10.0, 5.0]]))
    prior = maps.prior(poses, 33.0)
    maps.apply(
        prior,
        np.full((m, 2), NEW),
        poses,
        z,
        R,
        0,
        **EVIDENCE,
    )
    return maps


def test_the_prior_widens_for_landmarks_out_of_sight_for_long():
    # two landmarks at (10, 0) and (10, 5), created at t = 0 (EVIDENCE); seen from (-30, 0) they lie
    # 40 and 40.3 m off: outside max range + margin (33 m) for a landmark seen just now
    maps = new_maps()
    far = np.array([[-30.0, 0.0, 0.0], [-30.0, 0.0, 0.0]])
    assert maps.prior(far, 33.0).labels.shape[1] == 0
    assert maps.prior(far, 33.0, t=1.0, grow=0.9, cap=15.0).labels.shape[1] == 0  # 33 + 0.9 m
    # out of sight for 100 s with 0.9 m/√s: 33 + 9 = 42 m holds both, in column order
    wide = maps.prior(far, 33.0, t=100.0, grow=0.9, cap=15.0)
    assert (wide.labels >= 0).sum(axis=1).tolist() == [2, 2] and wide.cols.tolist() == [[0, 1], [0, 1]]
    # the cap: 33 + min(0.9 · 10, 7.2) = 40.2 m holds the nearer one only
    assert (maps.prior(far, 33.0, t=100.0, grow=0.9, cap=7.2).labels >= 0).sum(axis=1).tolist() == [1, 1]


def test_an_association_through_the_drift_widening_does_not_restart_the_landmarks_age():
    # at a loop closure the first association, accepted only through the drift widening, leaves
    # the particles metres off the old landmark: its age must not restart, or the next scan's
    # narrow gate makes the same landmark a new one
    lm = np.array([[[10.0, 0.0]], [[10.0, 0.0]]])
    raw = np.broadcast_to(0.01 * np.eye(2), (2, 1, 2, 2)).copy()
    wide = raw + 9.0 * np.eye(2)  # 3 m of drift σ
    poses = np.array([[-3.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # particle 0 is 3 m behind
    z = measure(np.zeros(3), np.array([[10.05, 0.0]]))
    col, _, agreed = K.associate(poses, z, lm, wide, raw, np.ones((2, 1), bool), R, np.zeros((2, 3, 3)), GATE, NEW_D2)
    assert col.tolist() == [[0], [0]] and agreed.tolist() == [[False], [True]]

    # the mapper restarts the age where the pose filter said the frames agree; elsewhere the age
    # stays what it was at the previous scan (t = 40, an empty scan: 40 s since t = 0)
    def aged_maps() -> AssociatedMaps:
        maps = new_maps()
        empty = maps.prior(np.zeros((2, 3)), 33.0)
        maps.apply(
            empty, np.zeros((2, 0), np.int64), np.zeros((2, 3)), np.zeros((0, 2)), R, 1, **{**EVIDENCE, "t": 40.0}
        )
        return maps

    maps = aged_maps()
    labels = maps.labels.copy()
    prior = maps.prior(np.zeros((2, 3)), 33.0)
    maps.apply(prior, labels[:, :1].copy(), poses, z, R, 2, **{**EVIDENCE, "t": 50.0}, agreed=agreed)
    col0 = [int(np.flatnonzero(maps.labels[i] == labels[i, 0])[0]) for i in range(2)]
    assert 50.0 - maps.seen[0, col0[0]] == 40.0 and maps.seen[1, col0[1]] == 50.0
    assert maps.evidence[:, col0].diagonal().tolist() == [1.5, 1.5]  # the hit counts either way
    restored = AssociatedMaps(2)
    restored.load(**maps.state())
    assert restored.last_t == 50.0 and np.array_equal(restored.seen, maps.seen)
    # without the flags (a recording made before them) every associated landmark restarts
    maps = aged_maps()
    maps.apply(maps.prior(np.zeros((2, 3)), 33.0), labels[:, :1].copy(), poses, z, R, 2, **{**EVIDENCE, "t": 50.0})
    assert [maps.seen[i, int(np.flatnonzero(maps.labels[i] == labels[i, 0])[0])] for i in range(2)] == [50.0, 50.0]


def test_the_mapper_applies_exactly_the_published_association():
    maps = new_maps()
    labels = new_label(0, np.arange(2)[:, None], np.arange(2)[None, :], 2)
    assert np.array_equal(np.sort(maps.labels, axis=1), np.sort(labels, axis=1))
    before = maps.means.copy()
    poses = np.zeros((2, 3))
    prior = maps.prior(poses, 33.0)
    z = measure(np.zeros(3), np.array([[10.1, 0.0]]))
    # particle 0 associates with its first landmark, particle 1 calls the observation new
    assoc = np.array([[labels[0, 0]], [NEW]])
    out = maps.apply(prior, assoc, poses, z, R, 1, **EVIDENCE)
    assert out.rows.tolist() == [0] and out.associated.tolist() == [1, 0] and out.new.tolist() == [0, 1]
    moved = np.any(maps.means[:, :2] != before[:, :2], axis=-1)
    assert moved.tolist() == [[True, False], [False, False]]  # only the named pair was updated
    assert maps.sizes().tolist() == [2, 3]
    with pytest.raises(ValueError, match="not in its prior"):
        maps.apply(
            prior,
            np.array([[123], [NEW]]),
            poses,
            z,
            R,
            2,
            **EVIDENCE,
        )


def test_negative_evidence_removes_a_landmark_that_is_in_view_and_never_seen_again():
    maps = new_maps(1)
    poses = np.zeros((1, 3))
    z = np.zeros((0, 2))
    for scan in (1, 2):
        prior = maps.prior(poses, 33.0)
        out = maps.apply(
            prior,
            np.zeros((1, 0), dtype=np.int64),
            poses,
            z,
            R,
            scan,
            **EVIDENCE,
        )
    assert out.removed.tolist() == [2] and maps.sizes().tolist() == [0]
    maps = new_maps(1)
    behind = np.array([[0.0, 0.0, math.pi]])  # facing away: not in view, never penalised
    for scan in (1, 2, 3):
        maps.apply(
            maps.prior(behind, 33.0),
            np.zeros((1, 0), dtype=np.int64),
            behind,
            z,
            R,
            scan,
            **EVIDENCE,
        )
    assert maps.sizes().tolist() == [2]


def test_resampling_copies_maps_with_their_labels():
    maps = new_maps(3)
    maps.reorder(np.array([2, 2, 0]))
    assert np.array_equal(maps.labels[0], maps.labels[1]) and not np.array_equal(maps.labels[0], maps.labels[2])


def test_scorer_classifies_observations_and_the_final_map():
    truth = {0: np.array([0.0, 0.0]), 1: np.array([0.2, 0.0]), 2: np.array([10.0, 0.0])}
    assert clusters(truth)[0] == clusters(truth)[1] != clusters(truth)[2]
    sc = AssociationScorer(particles=4)
    sc.add(0, 1, np.array([NEW, NEW]), np.array([0, 2]))
    la, lb = int(new_label(0, 1, 0, 4)), int(new_label(0, 1, 1, 4))
    sc.add(1, 1, np.array([la, lb, REJECTED]), np.array([0, 2, -1]))
    sc.add(2, 1, np.array([la, lb]), np.array([1, 1]))  # 1 on la: same cluster; 1 on lb: wrong
    s = sc.summary(truth, np.array([la, lb]))
    assert s["association_accepted"] == 4 and s["association_new"] == 2 and s["association_rejected"] == 1
    assert s["association_own_fraction"] == 0.5 and s["association_cluster_fraction"] == 0.25
    assert s["association_wrong_fraction"] == 0.25


def test_map_matching_and_duplicates():
    truth = {0: np.array([0.0, 0.0]), 1: np.array([10.0, 0.0])}
    est = np.array([[0.3, 0.0], [10.0, 0.4], [10.0, -0.2], [50.0, 0.0]])
    m = match_map(est, truth)
    assert m["landmarks_matched"] == 2 and m["landmarks_spurious"] == 2
    assert m["map_rmse_m"] == pytest.approx(math.sqrt((0.3**2 + 0.2**2) / 2))
    assert duplicate_fraction(est) == 0.5


def ml_config(variant: str, seed: int = 2, scenario: str = "bailey", particles: int = 20) -> RunConfig:
    sc = dataclasses.replace(load_scenario(scenario), loops=1)
    fc = make_filter_config(variant, particles=particles, association="ml")
    return RunConfig(run_id="ml", seed=seed, world="small", scenario=sc, filter=fc, keyframe_every=50)


@pytest.mark.parametrize("variant", ["fastslam1", "fastslam2", "nf-pso", "covmatch"])
def test_every_sampler_runs_with_unknown_association(variant):
    s = run_offline(ml_config(variant))
    known = run_offline(dataclasses.replace(ml_config(variant), filter=make_filter_config(variant, particles=20)))
    assert s["association"] == "ml" and s["scans"] == known["scans"] == 217
    assert s["landmarks_matched"] == 9 and s["final_map_duplicates"] == 0
    assert s["association_wrong_fraction"] < 0.02
    assert s["rmse_position_m"] < 1.5 * known["rmse_position_m"] + 0.3, (s["rmse_position_m"], known["rmse_position_m"])


def test_clutter_is_rejected_or_removed_and_same_seed_same_bytes():
    cfg = ml_config("fastslam1", scenario="bailey-clutter")
    runs = []
    for _ in range(2):
        out: list[bytes] = []
        s = run_offline(cfg, sink=lambda svc, t, m, out=out: out.append(codec.pack(m)))
        runs.append((s, out))
    assert runs[0][1] == runs[1][1]  # determinism: every message the same bytes
    s = runs[0][0]
    assert s["association_clutter_new"] > 100  # the simulator made clutter and the filter saw it
    assert s["landmarks_matched"] == 9 and s["landmarks_spurious"] <= 1  # clutter did not stay in the map


def test_a_sensor_mounted_off_the_pose_is_modelled():
    """The simulator observes from a sensor 3 m ahead and 0.5 m left; the filter, told the mount by the
    world message, tracks as well as with the sensor at the pose."""
    at_pose = run_offline(ml_config("fastslam1"))
    cfg = ml_config("fastslam1")
    mounted = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, sensor_ahead=3.0, sensor_left=0.5))
    s = run_offline(mounted)
    assert s["landmarks_matched"] == 9 and s["final_map_duplicates"] == 0
    assert s["rmse_position_m"] < 1.5 * at_pose["rmse_position_m"] + 0.2


def _removed_total(cfg: RunConfig) -> int:
    """Landmarks removed over an offline run, summed over the scans' best particles (map stats)."""
    removed: list[int] = []
    run_offline(cfg, sink=lambda svc, topic, msg: removed.append(msg["stats"]["removed"]) if topic == "map" else None)
    return sum(removed)


def test_misses_count_only_within_the_evidence_range():
    """A detector that rarely reports far landmarks: with evidence_range_m the mapper counts misses
    only that near, so fewer landmarks are removed, and none when nothing is that near."""
    cfg = ml_config("fastslam1", scenario="bailey-clutter")

    def within(metres: float | None) -> RunConfig:
        return dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, evidence_range_m=metres))

    everywhere, near, nowhere = (_removed_total(within(m)) for m in (None, 20.0, 0.5))
    assert everywhere > near > nowhere == 0, (everywhere, near, nowhere)
    with pytest.raises(ValueError, match="evidence_range_m"):
        make_filter_config("fastslam1", association="ml", evidence_range_m=0.0)
