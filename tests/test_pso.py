"""Tests of the Gaussian particle-swarm sampler (services/pose_filter/pso.py, paper eqs. 27-31).

Synthetic scans: a handful of landmarks 6-14 m around a pose, every particle holding the same
landmark EKFs, range-bearing measurements with Bailey's noise (0.1 m, 1°).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from swarmslam.common.config import make_filter_config
from swarmslam.common.models import observe, wrap
from swarmslam.services.pose_filter.likelihood import ScanObservation, innovations, scan_fitness, scan_loglik
from swarmslam.services.pose_filter.pso import (
    fitness_threshold,
    linearised_posterior,
    posterior_fitness,
    run_swarm,
    sample_pso,
)
from swarmslam.services.pose_filter.samplers import gaussian_proposal, get_sampler

R = np.diag([0.1**2, np.deg2rad(1.0) ** 2])
LANDMARKS = np.array([[8.0, 3.0], [6.0, -5.0], [12.0, 1.0], [3.0, 9.0], [-4.0, 10.0]])


def make_obs(
    true_pose: np.ndarray, m: int, rng: np.random.Generator | None = None, lm_sigma: float = 0.05, k: int = 4
) -> ScanObservation:
    """A scan of the first k landmarks from ``true_pose``; noise-free unless ``rng`` is given."""
    lm = LANDMARKS[:k] + true_pose[:2]
    z = observe(true_pose[None, :], lm)
    if rng is not None:
        z = z + rng.standard_normal(z.shape) * np.sqrt(np.diag(R))
        z[:, 1] = wrap(z[:, 1])
    mean = np.broadcast_to(lm, (m, k, 2)).copy()
    cov = np.broadcast_to(lm_sigma**2 * np.eye(2), (m, k, 2, 2)).copy()
    return ScanObservation(z, mean, cov, R)


def scattered(true_pose: np.ndarray, m: int, rng: np.random.Generator, scale=(0.5, 0.5, 0.05)) -> np.ndarray:
    """m poses scattered around ``true_pose``, heading wrapped."""
    p = true_pose + rng.standard_normal((m, 3)) * np.array(scale)
    p[:, 2] = wrap(p[:, 2])
    return p


def scan_only(obs: ScanObservation):
    return lambda x: scan_fitness(x, obs)


# -- (a) the swarm moves toward a known optimum -------------------------------------------------


def test_gbest_reaches_the_particle_at_the_true_pose_and_best_fitness_never_increases():
    truth = np.array([2.0, -1.0, 0.4])
    rng = np.random.default_rng(1)
    x0 = scattered(truth, 8, rng)
    x0[0] = truth
    obs = make_obs(truth, 8)
    sw = run_swarm(x0, scan_only(obs), swarms=1, threshold=-1.0, max_iter=25, rng=np.random.default_rng(2))
    assert sw.iterations == 25
    np.testing.assert_allclose(sw.gbest[0], truth, atol=1e-12)
    assert sw.gbest_fit[0] < 1e-12
    assert np.all(np.diff(sw.history[:, 0]) <= 0.0)
    # the others are pulled toward it: their pbests end far closer to the truth than they started
    start = np.linalg.norm(x0[1:, :2] - truth[:2], axis=1)
    end = np.linalg.norm(sw.pbest[1:, :2] - truth[:2], axis=1)
    assert np.median(end) < 0.2 * np.median(start)
    assert np.all(sw.pbest_fit <= sw.fit0)


def test_swarm_without_a_particle_at_the_optimum_still_approaches_it():
    truth = np.array([0.0, 0.0, -0.2])
    obs = make_obs(truth, 10)
    x0 = scattered(truth, 10, np.random.default_rng(3))
    sw = run_swarm(x0, scan_only(obs), 1, threshold=-1.0, max_iter=40, rng=np.random.default_rng(4))
    assert np.all(np.diff(sw.history[:, 0]) <= 0.0)
    assert sw.history[-1, 0] < 0.01 * sw.history[0, 0]
    assert np.linalg.norm(sw.gbest[0, :2] - truth[:2]) < 0.05


@settings(max_examples=30, deadline=None)
@given(
    heading=st.floats(-np.pi, np.pi),
    seed=st.integers(0, 2**31 - 1),
    m=st.integers(1, 9),
    swarms=st.integers(1, 4),
)
def test_monotone_and_wrapped_for_any_heading(heading: float, seed: int, m: int, swarms: int):
    """Across the ±π seam the swarm must step the short way round and keep headings in [-π, π];
    each swarm's gbest is the best pbest of its members (i % S), for any M and S <= M."""
    swarms = min(swarms, m)
    truth = np.array([1.0, 2.0, heading])
    rng = np.random.default_rng(seed)
    obs = make_obs(truth, m)
    x0 = scattered(truth, m, rng, scale=(0.3, 0.3, 0.1))
    sw = run_swarm(x0, scan_only(obs), swarms, threshold=-1.0, max_iter=15, rng=rng)
    assert np.all(np.diff(sw.history, axis=0) <= 0.0)
    assert np.all(np.abs(sw.pbest[:, 2]) <= np.pi)
    # no particle may end up more than a few tenths of a radian from the truth, the long way round
    assert np.all(np.abs(wrap(sw.pbest[:, 2] - heading)) < 0.5)
    for s in range(swarms):
        assert sw.gbest_fit[s] == sw.pbest_fit[s::swarms].min()


def test_threshold_is_the_chi_square_quantile_with_2k_degrees_of_freedom():
    assert fitness_threshold(0.99, 3) == pytest.approx(chi2.ppf(0.99, 6))
    assert fitness_threshold(0.5, 1) == pytest.approx(chi2.ppf(0.5, 2))


def test_sample_pso_skips_when_gbest_is_already_below_threshold():
    """With one particle at the true pose of a noise-free scan the paper rule is FastSLAM 1.0."""
    truth = np.array([2.0, -1.0, 0.4])
    x0 = scattered(truth, 5, np.random.default_rng(5))
    x0[3] = truth
    obs = make_obs(truth, 5)
    cfg = make_filter_config("pso", particles=5, weighting="paper")
    res = sample_pso(x0, np.zeros((5, 3, 3)), obs, cfg, np.random.default_rng(6))
    assert res.stats["pso_iterations"] == 0
    assert res.stats["moved"] == 0
    np.testing.assert_array_equal(res.poses, x0)
    np.testing.assert_array_equal(res.dlogw, scan_loglik(x0, obs))


def test_sample_pso_paper_fires_moves_particles_and_reports_plain_stats():
    truth = np.array([2.0, -1.0, 0.4])
    x0 = scattered(truth, 5, np.random.default_rng(32), scale=(1.0, 1.0, 0.1))  # all fitnesses > 300
    obs = make_obs(truth, 5)
    cfg = make_filter_config("pso", particles=5, weighting="paper")
    res = sample_pso(x0, np.zeros((5, 3, 3)), obs, cfg, np.random.default_rng(8))
    s = res.stats
    assert 0 < s["pso_iterations"] <= cfg.pso_max_iter
    assert s["fitness_after"] < s["fitness_before"]
    assert s["moved"] > 0
    for key in ("pso_iterations", "moved"):
        assert type(s[key]) is int
    for key in ("fitness_before", "fitness_after", "fitness_threshold"):
        assert type(s[key]) is float
    np.testing.assert_allclose(scan_fitness(res.poses, obs).min(), s["fitness_after"])
    np.testing.assert_array_equal(res.dlogw, scan_loglik(res.poses, obs))


def test_get_sampler_finds_pso():
    assert get_sampler("pso") is sample_pso


# -- (b) a case with a known posterior -----------------------------------------------------------

PRIOR_MEAN = np.array([0.0, 0.0, 0.3])
PRIOR_COV = np.array([[0.04, 0.01, 0.0], [0.01, 0.03, 0.002], [0.0, 0.002, np.deg2rad(3.0) ** 2]])
OFFSET = np.array([0.25, -0.15, np.deg2rad(2.0)])  # truth relative to the prior mean: about 1σ


def posterior_case(prior_cov: np.ndarray = PRIOR_COV) -> tuple[ScanObservation, np.ndarray, np.ndarray]:
    """Prior N(PRIOR_MEAN, PRIOR_COV), one noisy scan of 4 landmarks; exact mean and covariance.

    The exact moments are quadratures over a 41³ grid spanning ±7σ of FastSLAM 2.0's Gaussian
    approximation of prior × scan likelihood, where the likelihood is the filter's own model
    (likelihood.scan_loglik, eq. 31): exactly the target the importance weights claim.
    """
    truth = PRIOR_MEAN + OFFSET
    obs = make_obs(truth, 1, rng=np.random.default_rng(11))
    mu, cov = gaussian_proposal(PRIOR_MEAN[None], prior_cov[None], obs)
    sd = np.sqrt(np.diag(cov[0]))
    axes = [mu[0, i] + np.linspace(-7, 7, 41) * sd[i] for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 1, 3)
    d = g[:, 0] - PRIOR_MEAN
    logp = scan_loglik(g, obs)[:, 0] - 0.5 * np.einsum("ni,ij,nj->n", d, np.linalg.inv(prior_cov), d)
    w = np.exp(logp - logp.max())
    w /= w.sum()
    mean = w @ g[:, 0]
    dev = g[:, 0] - mean
    return obs, mean, (dev * w[:, None]).T @ dev


def pooled_estimate(xs: np.ndarray, logw: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Self-normalised importance-sampling mean, covariance and ESS of weighted samples."""
    w = np.exp(logw - logw.max())
    w /= w.sum()
    mean = w @ xs
    dev = xs - mean
    return mean, (dev * w[:, None]).T @ dev, float(1.0 / np.sum(w * w))


def run_rule(
    rule: str, obs1: ScanObservation, scans: int, m: int, prior_cov: np.ndarray = PRIOR_COV
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """``scans`` independent scans' worth of m particles through the sampler, pooled.

    Ten seeds, each one sampler call holding scans / 10 sub-swarms of m particles (``swarms``,
    particle i in swarm i % S): independent swarms that share nothing but the scan, so one call
    does the work of scans / 10 calls. The weight increments are unnormalised densities of the same
    target (same prior, same scan), so all samples pool into one importance sample. ``corrected``
    gets the prior mean and covariance (the noise-free prediction); ``paper`` and ``prior``
    (FastSLAM 1.0) get draws from the prior and zero covariance, as the pose filter hands them
    over. Returns the pooled mean, covariance, the fraction of swarms that fired, and the ESS.
    """
    seeds = 10
    swarms = scans // seeds
    n = swarms * m
    obs = ScanObservation(obs1.z, np.repeat(obs1.mean, n, 0), np.repeat(obs1.cov, n, 0), obs1.r)
    cfg = make_filter_config("pso", particles=n, swarms=swarms, weighting="paper" if rule == "prior" else rule)
    sampler = get_sampler("prior") if rule == "prior" else sample_pso
    xs, lw, fired = [], [], 0
    for seed in range(seeds):
        rng = np.random.default_rng([seed, 99])
        if rule == "corrected":
            poses, pv = np.tile(PRIOR_MEAN, (n, 1)), np.tile(prior_cov, (n, 1, 1))
        else:
            poses = PRIOR_MEAN + rng.standard_normal((n, 3)) @ np.linalg.cholesky(prior_cov).T
            pv = np.zeros((n, 3, 3))
        res = sampler(poses, pv, obs, cfg, rng)
        xs.append(res.poses)
        lw.append(res.dlogw)
        fired += res.stats.get("swarms_fired", 0)
    mean, cov, ess = pooled_estimate(np.concatenate(xs), np.concatenate(lw))
    return mean, cov, fired / (seeds * swarms), ess


REGIMES = {
    # prior 0.2 m / 3° against a likelihood of about 0.06 m / 0.6°: the scan dominates
    "likelihood-dominated": PRIOR_COV,
    # prior 2 cm / 0.3°, about as wide as the likelihood: Bailey's per-scan motion prior (DESIGN §7)
    "bailey-like": 0.01 * PRIOR_COV,
}


@pytest.fixture(scope="module", params=list(REGIMES))
def regime(request):
    prior_cov = REGIMES[request.param]
    return (request.param, prior_cov, *posterior_case(prior_cov))


def test_corrected_weights_recover_the_exact_posterior(regime):
    """2000 scans × 5 particles, pooled: mean within 0.1 σ and variances within 12 % of the exact ones.

    Measured (seeded, so fixed): at most 0.016 σ off in the mean and 4 % in the variances, with a
    pooled ESS of 2290 of 10000 (likelihood-dominated) and 8245 of 10000 (bailey-like); the
    swarm fires in 56 % and 100 % of the swarms. Tolerances are about 5 standard errors.
    """
    _, prior_cov, obs, mean, cov = regime
    est_mean, est_cov, fired, _ = run_rule("corrected", obs, scans=2000, m=5, prior_cov=prior_cov)
    sd = np.sqrt(np.diag(cov))
    assert fired > 0.3  # the case exercises the swarm, not only the Gaussian proposal
    assert np.all(np.abs(est_mean - mean) < 0.1 * sd)
    np.testing.assert_allclose(np.diag(est_cov) / np.diag(cov), 1.0, atol=0.12)


def test_prior_sampler_recovers_the_exact_posterior(regime):
    """FastSLAM 1.0's rule on the same cases, 1000 scans × 50 particles: the harness is unbiased."""
    _, prior_cov, obs, mean, cov = regime
    est_mean, est_cov, _, _ = run_rule("prior", obs, scans=1000, m=50, prior_cov=prior_cov)
    sd = np.sqrt(np.diag(cov))
    assert np.all(np.abs(est_mean - mean) < 0.1 * sd)
    np.testing.assert_allclose(np.diag(est_cov) / np.diag(cov), 1.0, atol=0.12)


def test_paper_weights_are_biased_where_the_prior_matters():
    """The paper's rule (eq. 30 weights on PSO-moved prior draws), measured on both cases.

    5000 scans × 5 particles (its weights vary more, so it needs more draws):

    - likelihood-dominated: mean within 0.06 σ, variances 4-11 % high (ESS 730 of 25000):
      dropping a prior 3-5 times wider than the likelihood costs little;
    - bailey-like (prior as wide as the likelihood): mean 0.26 σ off along x, variances 2.2× (x),
      1.16× (y) and 1.19× (heading) the exact ones (ESS 4700 of 25000); the x variance does not
      settle with the sample size (2.0× at 2000 scans, 2.5× at 10000): heavy tails, since the
      weights ignore the motion prior and cannot pull back particles the swarm moved outside it.

    Per scan the paper rule is thus not over-confident but biased toward the scan and too wide;
    the corrected rule on the same bailey-like case is within 0.013 σ and 2 % (test above).
    """
    for name, prior_cov in REGIMES.items():
        obs, mean, cov = posterior_case(prior_cov)
        est_mean, est_cov, fired, _ = run_rule("paper", obs, scans=5000, m=5, prior_cov=prior_cov)
        sd = np.sqrt(np.diag(cov))
        ratio = np.diag(est_cov) / np.diag(cov)
        assert fired > 0.3
        if name == "likelihood-dominated":
            assert np.all(np.abs(est_mean - mean) < 0.1 * sd)
            np.testing.assert_allclose(ratio, 1.0, atol=0.15)
        else:
            assert ratio[0] > 1.5
            assert abs(est_mean[0] - mean[0]) > 0.15 * sd[0]


# -- (c) determinism -----------------------------------------------------------------------------


@pytest.mark.parametrize("weighting", ["paper", "corrected"])
@pytest.mark.parametrize("swarms", [1, 2])
def test_same_seed_same_bytes(weighting: str, swarms: int):
    truth = np.array([2.0, -1.0, 3.1])
    m = 6
    obs = make_obs(truth, m, rng=np.random.default_rng(20))
    poses = scattered(truth, m, np.random.default_rng(21))
    pv = np.tile(np.diag([0.01, 0.01, 1e-4]), (m, 1, 1)) if weighting == "corrected" else np.zeros((m, 3, 3))
    cfg = make_filter_config("pso", particles=m, weighting=weighting, swarms=swarms)
    a = sample_pso(poses, pv, obs, cfg, np.random.default_rng([7, 4, 3]))
    b = sample_pso(poses.copy(), pv.copy(), obs, cfg, np.random.default_rng([7, 4, 3]))
    for x, y in ((a.poses, b.poses), (a.dlogw, b.dlogw), (a.pv, b.pv)):
        assert x.tobytes() == y.tobytes()
    assert a.stats == b.stats
    c = sample_pso(poses, pv, obs, cfg, np.random.default_rng([8, 4, 3]))
    assert c.poses.tobytes() != a.poses.tobytes()


# -- (d) multi swarm -----------------------------------------------------------------------------


def test_two_swarms_keep_two_independent_gbests():
    """Particle i is in swarm i % 2; only swarm 0 holds the true pose, and swarm 1 never learns it."""
    truth = np.array([2.0, -1.0, 0.4])
    m = 8
    obs = make_obs(truth, m)
    x0 = scattered(truth, m, np.random.default_rng(30))
    x0[0] = truth
    sw = run_swarm(x0, scan_only(obs), 2, threshold=-1.0, max_iter=20, rng=np.random.default_rng(31))
    assert sw.gbest.shape == (2, 3) and sw.history.shape == (21, 2)
    assert np.all(np.diff(sw.history, axis=0) <= 0.0)
    np.testing.assert_allclose(sw.gbest[0], truth, atol=1e-12)
    odd = np.arange(1, m, 2)
    assert sw.gbest_fit[1] > 1e-6
    np.testing.assert_array_equal(sw.gbest[1], sw.pbest[odd[np.argmin(sw.pbest_fit[odd])]])
    # swarm 1's search does not depend on swarm 0's particles at all
    x1 = x0.copy()
    x1[0::2] += 0.3
    sw1 = run_swarm(x1, scan_only(obs), 2, threshold=-1.0, max_iter=20, rng=np.random.default_rng(31))
    np.testing.assert_array_equal(sw1.pbest[odd], sw.pbest[odd])
    np.testing.assert_array_equal(sw1.gbest[1], sw.gbest[1])


def test_a_swarm_below_threshold_is_frozen_while_the_other_searches():
    truth = np.array([2.0, -1.0, 0.4])
    m = 6
    obs = make_obs(truth, m)
    x0 = scattered(truth, m, np.random.default_rng(32), scale=(1.0, 1.0, 0.1))  # swarm 1: all > 50
    x0[0] = truth
    thr = fitness_threshold(0.99, obs.k)
    sw = run_swarm(x0, scan_only(obs), 2, threshold=thr, max_iter=10, rng=np.random.default_rng(33))
    assert sw.iterations > 0
    np.testing.assert_array_equal(sw.pbest[0::2], x0[0::2])
    assert np.any(sw.pbest[1::2] != x0[1::2])


# -- corrected rule: pieces ----------------------------------------------------------------------


def test_linearised_posterior_equals_the_information_form_gauss_newton_step():
    """Kalman form (no Pv⁻¹) against the textbook information form at an arbitrary linearisation point:
    cov = (Pv⁻¹ + Σ Hᵀ S⁻¹ H)⁻¹, mode = x + cov (Σ Hᵀ S⁻¹ v - Pv⁻¹ (x - pred))."""
    truth = PRIOR_MEAN + OFFSET
    obs = make_obs(truth, 2, rng=np.random.default_rng(11))
    pred = np.tile(PRIOR_MEAN, (2, 1))
    pv = np.tile(PRIOR_COV, (2, 1, 1))
    x = np.array([PRIOR_MEAN + 0.5 * OFFSET, truth + np.array([0.03, -0.02, 0.004])])
    mode, cov = linearised_posterior(x, pred, pv, obs)
    v, s, hv, _ = innovations(x, obs)
    s_inv = np.linalg.inv(s)
    info = np.linalg.inv(PRIOR_COV) + np.einsum("mkia,mkij,mkjb->mab", hv, s_inv, hv)
    grad = np.einsum("mkia,mkij,mkj->ma", hv, s_inv, v) - (x - pred) @ np.linalg.inv(PRIOR_COV)
    want_cov = np.linalg.inv(info)
    np.testing.assert_allclose(cov, want_cov, rtol=1e-6)
    np.testing.assert_allclose(mode, x + np.einsum("mab,mb->ma", want_cov, grad), rtol=1e-6, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(PRIOR_COV - cov) > -1e-12)


def test_posterior_fitness_adds_the_prior_mahalanobis_term():
    truth = PRIOR_MEAN + OFFSET
    obs = make_obs(truth, 2, rng=np.random.default_rng(12))
    pred = np.tile(PRIOR_MEAN, (2, 1))
    pv = np.tile(PRIOR_COV, (2, 1, 1))
    x = np.array([PRIOR_MEAN, truth])
    d = x - PRIOR_MEAN
    want = scan_fitness(x, obs) + np.einsum("ni,ij,nj->n", d, np.linalg.inv(PRIOR_COV), d)
    np.testing.assert_allclose(posterior_fitness(obs, pred, pv)(x), want, rtol=1e-6)


def test_corrected_rule_resets_pv_and_survives_a_singular_pv():
    truth = np.array([2.0, -1.0, 0.4])
    m = 5
    obs = make_obs(truth, m, rng=np.random.default_rng(13))
    poses = np.tile(truth + np.array([0.05, 0.0, 0.0]), (m, 1))
    pv = np.zeros((m, 3, 3))
    pv[:, 0, 0] = 0.01  # rank one: motion only along x
    cfg = make_filter_config("pso", particles=m, weighting="corrected")
    res = sample_pso(poses, pv, obs, cfg, np.random.default_rng(14))
    assert np.all(res.pv == 0.0)
    assert np.all(np.isfinite(res.dlogw)) and np.all(np.isfinite(res.poses))
    np.testing.assert_allclose(res.poses[:, 1:], poses[:, 1:], atol=1e-3)  # stays inside the prior


def test_a_one_particle_swarm_under_the_paper_rule_is_refused() -> None:
    # measured: 5 particles in 5 swarms gave exactly FastSLAM 1.0's RMS error on 30 of 30 seeds
    with pytest.raises(ValueError, match="at most 2 swarms, not 3"):
        make_filter_config("pso", particles=5, swarms=3)
    assert make_filter_config("pso", particles=5, swarms=2).swarms == 2
    # the corrected rule's one-particle swarm still moves: it starts from a draw, with the prior mean as pbest
    assert make_filter_config("pso", particles=5, swarms=5, weighting="corrected").swarms == 5
