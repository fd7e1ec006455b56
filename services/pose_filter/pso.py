"""Gaussian particle-swarm pose sampler (paper §3.1, eqs. 27-31), single or multi swarm.

The swarm (:func:`run_swarm`) is the paper's Gaussian PSO with inertia 0 (eqs. 28-29)::

    v = |N(0,1)| ∘ (pbest - x) + |N(0,1)| ∘ (gbest - x),    x <- x + v

with one ``|randn|`` per particle *and* dimension (Krohling's Gaussian swarm, the paper's ref. [21];
per-dimension factors let x, y and heading move by different fractions, which a per-particle
factor would lock into a line search along pbest - x). Heading differences are wrapped before they
are scaled and the heading is wrapped after every move. With inertia 0 the initial velocity (zero,
as the paper says) never enters; there is no c1, c2 or v_max.

**Multi swarm.** ``cfg.swarms = S`` splits the particles into S sub-swarms by particle index modulo
S (particle i belongs to swarm i % S), each with its own gbest. Modulo rather than contiguous
blocks, because resampling with a systematic scheme writes copies of one ancestor next to each
other: modulo spreads the copies over the swarms, so each swarm sees the diversity of the set. Each
swarm stops on its own once its gbest is below the threshold (it stays frozen while the others
continue); S = 1 is the paper's text. Under the ``paper`` rule a swarm needs two particles or more:
one alone has its pbest and gbest where it stands and never moves, so make_filter_config refuses it.

**Stop rule.** A swarm stops when its best fitness falls below the χ² quantile
``cfg.pso_threshold_quantile`` with 2K degrees of freedom (K re-observed landmarks), or after
``cfg.pso_max_iter`` iterations. At the true pose the fitness (eq. 27) is χ²₂ₖ-distributed, so
a threshold at its mean 2K fails for the true pose half the time and the swarm chases measurement
noise on most scans; a high quantile fires only when even the best particle is implausible. The
same 2K serves the posterior fitness of the ``corrected`` rule: at the posterior mode, 2K + 3
residuals minus 3 fitted pose parameters leave χ²₂ₖ.

**Weighting rules** (``cfg.weighting``):

- ``paper``: the swarm minimises the scan fitness (eq. 27) of each particle's own landmark EKFs;
  each particle moves to its pbest (the best pose it visited: never worse than its prior sample,
  whereas the final swarm position may be any point of its last jump) and is weighted by the scan
  likelihood there (eqs. 30-31). The weights drop the motion prior and ignore where the swarm put
  the particle, so they are no importance weights: biased where the prior is as narrow as the
  likelihood (tests/test_pso.py measures it).
- ``corrected``: the swarm minimises the posterior fitness, scan Mahalanobis + motion-prior
  Mahalanobis dᵀ Pv⁻¹ d, d = wrap(x - x̂), x̂ the noise-free predicted mean, so it cannot wander
  outside the prior (a likelihood-only swarm with corrected weights collapses the set: the prior
  term gives the particles it moved far nearly zero weight). The initial swarm is one draw per
  particle from its motion prior N(x̂, Pv), the analogue of FastSLAM 1.0's predicted particles (the
  means alone are identical for copies of one ancestor, and a swarm of identical points never
  moves); each particle's pbest starts at the better of its draw and its mean x̂, so the swarm's
  result is never a worse proposal centre than the prior mean. That pbest is the mean of the
  Gaussian proposal. Its covariance is the Laplace covariance Σ = (Pv⁻¹ + Σₖ Hₖᵀ Sₖ⁻¹ Hₖ)⁻¹ at
  pbest plus δδᵀ, δ the Gauss-Newton step from pbest to the mode of the local quadratic model: the
  swarm stops at a *plausible* pose (fitness below the quantile), often several posterior σ short
  of the mode, and a proposal of width Σ around it misses the mode's far side. The particle is
  drawn from the proposal and weighted by likelihood × motion prior / proposal, as FastSLAM 2.0
  does; the swarm only chooses the proposal, so the weights stay a valid importance sampler
  whatever the swarm does.

**Defaults** (FilterConfig): ``pso_threshold_quantile = 0.99``, ``pso_max_iter = 10``, pbest (not
the final swarm position) as the particle's new pose, one swarm. They were tuned on seeds 101-130,
not the reported ones; the tuning, the comparison with FastSLAM 1.0 and 2.0 and the known-map check
are in docs/results/pso.md.

Fully vectorised over particles; the only Python loops are over swarm iterations and, in
:func:`linearised_posterior`, over the K landmarks of a scan.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common.config import FilterConfig
from swarmslam.common.models import inv2, wrap
from swarmslam.services.pose_filter.likelihood import (
    ScanObservation,
    gauss_logpdf3,
    innovations,
    sample_gauss3,
    scan_fitness,
    scan_loglik,
)
from swarmslam.services.pose_filter.sampling import SampleResult, delta_pose

PRIOR_JITTER = 1e-9
"""Added to Pv (m², rad²) before it is factorised: a std of 3e-5 m, far below any real motion noise,
but it keeps the Cholesky factor of a nearly singular Pv (e.g. a scan right after a scan) finite."""

Fitness = Callable[[np.ndarray], np.ndarray]


@dataclass
class SwarmResult:
    """Outcome of :func:`run_swarm` for M particles in S swarms.

    ``pbest`` (M, 3) and ``pbest_fit`` (M,): each particle's best visited pose and its fitness;
    ``gbest`` (S, 3), ``gbest_fit`` (S,): each swarm's best; ``start`` (M, 3) and ``fit0`` (M,):
    the pbests before the first iteration and their fitness; ``history`` (iterations + 1, S): each
    swarm's best fitness before the first and after every iteration (non-increasing by
    construction); ``iterations``: iterations run; ``swarm_iterations`` (S,): iterations each swarm
    moved in (0 for a swarm whose gbest was below the threshold from the start).
    """

    pbest: np.ndarray
    pbest_fit: np.ndarray
    gbest: np.ndarray
    gbest_fit: np.ndarray
    start: np.ndarray
    fit0: np.ndarray
    history: np.ndarray
    iterations: int
    swarm_iterations: np.ndarray


@lru_cache(maxsize=256)
def fitness_threshold(quantile: float, k: int) -> float:
    """The χ²₂ₖ quantile below which a swarm stops (module docstring: why 2K and a quantile)."""
    from scipy.stats import chi2  # here, not at import: scipy.stats costs a service 0.6 s to start

    return float(chi2.ppf(quantile, 2 * k))


def _swarm_best(fit: np.ndarray, swarms: int) -> np.ndarray:
    """Index (S,) of the lowest ``fit`` (M,) within each swarm, particle i being in swarm i % S.

    Padding to a multiple of S and reshaping to (rows, S) puts each swarm in one column: O(M).
    """
    rows = -(-fit.shape[0] // swarms)
    padded = np.full(rows * swarms, np.inf)
    padded[: fit.shape[0]] = fit
    return np.argmin(padded.reshape(rows, swarms), axis=0) * swarms + np.arange(swarms)


def run_swarm(
    x0: np.ndarray,
    fitness: Fitness,
    swarms: int,
    threshold: float,
    max_iter: int,
    rng: np.random.Generator,
    anchor: np.ndarray | None = None,
) -> SwarmResult:
    """Gaussian PSO (eqs. 28-29, inertia 0) from the initial swarm ``x0`` (M, 3).

    ``fitness`` maps poses (M, 3) to (M,), row i judged by particle i's own model (eq. 27, or the
    posterior fitness of the corrected rule). Particle i belongs to swarm i % ``swarms``. A swarm
    iterates while its gbest fitness is above ``threshold``, at most ``max_iter`` times. Random
    factors are drawn for every particle in every iteration, stopped swarms included, so a swarm's
    path depends only on its own members and the iteration index. ``anchor`` (M, 3), if given, is
    a remembered pose per particle that seeds its pbest where it is fitter than the start ``x0``
    (the corrected rule passes the predicted means); it is not a swarm position.
    """

    def fit_of(x: np.ndarray) -> np.ndarray:  # NaN (a pose on a landmark) must never become a best
        f = fitness(x)
        return np.where(np.isnan(f), np.inf, f)

    m = x0.shape[0]
    group = np.arange(m) % swarms
    x = x0.copy()
    pbest, pbest_fit = x.copy(), fit_of(x)
    if anchor is not None:
        fa = fit_of(anchor)
        use = fa < pbest_fit
        pbest = np.where(use[:, None], anchor, pbest)
        pbest_fit = np.where(use, fa, pbest_fit)
    start, fit0 = pbest.copy(), pbest_fit.copy()
    best = _swarm_best(pbest_fit, swarms)
    history = [pbest_fit[best]]
    swarm_iterations = np.zeros(swarms, dtype=np.int64)
    it = 0
    while it < max_iter:
        active = pbest_fit[best] > threshold  # (S,)
        if not active.any():
            break
        swarm_iterations += active
        moving = active[group]  # (M,)
        r1 = np.abs(rng.standard_normal((m, 3)))
        r2 = np.abs(rng.standard_normal((m, 3)))
        v = r1 * delta_pose(pbest, x) + r2 * delta_pose(pbest[best][group], x)  # eq. 29
        x = x + np.where(moving[:, None], v, 0.0)  # eq. 28
        x[:, 2] = wrap(x[:, 2])
        fit = fit_of(x)
        better = moving & (fit < pbest_fit)  # strict: pbest, hence gbest, never gets worse
        pbest = np.where(better[:, None], x, pbest)
        pbest_fit = np.where(better, fit, pbest_fit)
        best = _swarm_best(pbest_fit, swarms)
        history.append(pbest_fit[best])
        it += 1
    gbest, gbest_fit = pbest[best].copy(), pbest_fit[best].copy()
    return SwarmResult(pbest, pbest_fit, gbest, gbest_fit, start, fit0, np.array(history), it, swarm_iterations)


def prior_information_factor(pv: np.ndarray) -> np.ndarray:
    """L⁻¹ (M, 3, 3) with L Lᵀ = Pv + jitter·I, so that dᵀ (Pv + jitter·I)⁻¹ d = |L⁻¹ d|²."""
    return fm.inv_lower3(fm.cholesky3(pv + PRIOR_JITTER * np.eye(3)))


def posterior_fitness(obs: ScanObservation, pred: np.ndarray, pv: np.ndarray) -> Fitness:
    """Scan fitness (eq. 27) plus the motion-prior Mahalanobis term about the predicted means ``pred``.

    This is -2 log(likelihood × prior) up to a constant per particle: the swarm of the corrected
    rule searches each particle's posterior rather than its likelihood, so it stays inside the prior.
    """
    l_inv = prior_information_factor(pv)

    def fitness(x: np.ndarray) -> np.ndarray:
        y = fm.matvec(l_inv, delta_pose(x, pred))
        return scan_fitness(x, obs) + np.sum(y * y, axis=-1)

    return fitness


def linearised_posterior(
    x: np.ndarray, pred: np.ndarray, pv: np.ndarray, obs: ScanObservation
) -> tuple[np.ndarray, np.ndarray]:
    """Mode (M, 3) and covariance (M, 3, 3) of the posterior with the scan linearised at ``x``.

    One Gauss-Newton step from ``x`` on the posterior fitness: the covariance is the Laplace
    covariance (Pv⁻¹ + Σₖ Hₖᵀ Sₖ⁻¹ Hₖ)⁻¹ at ``x``, the mode that of the quadratic model there
    (an iterated-EKF update of the prior N(pred, Pv)). Kalman form, one landmark at a time as in
    FastSLAM 2.0's proposal (samplers.gaussian_proposal), but with every Jacobian taken at ``x``, so
    Pv is never inverted. Sₖ = Hf Σ Hfᵀ + R is the landmark's innovation covariance without pose error.
    """
    v, s, hv, _ = innovations(x, obs)
    mode = pred.copy()
    p = pv + PRIOR_JITTER * np.eye(3)
    for k in range(obs.k):
        h = hv[:, k]  # (M, 2, 3)
        pht = fm.matmul(p, np.swapaxes(h, -1, -2))  # (M, 3, 2)
        t_inv, _ = inv2(fm.matmul(h, pht) + s[:, k])
        gain = fm.matmul(pht, t_inv)
        if obs.used is not None:  # observation k without a landmark for a particle: no update there
            gain = gain * obs.used[:, k, None, None]
        resid = v[:, k] - fm.matvec(h, delta_pose(mode, x))  # z - h(x) - H (mode - x)
        mode = mode + fm.matvec(gain, resid)
        mode[:, 2] = wrap(mode[:, 2])
        p = p - fm.matmul(gain, np.swapaxes(pht, -1, -2))
        p = 0.5 * (p + np.swapaxes(p, -1, -2))
    return mode, p


def sample_pso(
    poses: np.ndarray, pv: np.ndarray, obs: ScanObservation, cfg: FilterConfig, rng: np.random.Generator
) -> SampleResult:
    """PSO sampler with the signature of samplers.py; ``cfg.weighting`` picks the rule (module docstring).

    ``paper``: ``poses`` (M, 3) are FastSLAM 1.0's noisy predicted particles, ``pv`` zeros; returns the
    pbests weighted by the scan likelihood (eqs. 30-31). ``corrected``: ``poses`` are the noise-free
    predicted means and ``pv`` (M, 3, 3) their covariance; returns draws from N(pbest, Σ + δδᵀ)
    (:func:`linearised_posterior` at pbest) weighted by likelihood × prior / proposal, and ``pv``
    reset to zeros. Stats: iterations, best and median fitness before and after, the threshold,
    particles whose pbest moved, and swarms that fired; step.py adds Neff before and after.
    """
    init_rng, swarm_rng, draw_rng = rng.spawn(3)  # the final draw does not shift with the iteration count
    threshold = fitness_threshold(cfg.pso_threshold_quantile, obs.k_associated)
    corrected = cfg.weighting == "corrected"
    if corrected:
        x0 = sample_gauss3(poses, pv, init_rng, jitter=PRIOR_JITTER)
        x0[:, 2] = wrap(x0[:, 2])
        fitness = posterior_fitness(obs, poses, pv)
    else:
        x0 = poses

        def fitness(x: np.ndarray) -> np.ndarray:
            return scan_fitness(x, obs)

    anchor = poses if corrected else None
    sw = run_swarm(x0, fitness, cfg.swarms, threshold, cfg.pso_max_iter, swarm_rng, anchor=anchor)
    moved = np.any(sw.pbest != sw.start, axis=-1)
    stats: dict[str, Any] = {
        "pso_iterations": int(sw.iterations),
        "fitness_before": float(sw.fit0.min()),
        "fitness_after": float(sw.pbest_fit.min()),
        "fitness_median_before": float(np.median(sw.fit0)),
        "fitness_median_after": float(np.median(sw.pbest_fit)),
        "fitness_threshold": threshold,
        "moved": int(moved.sum()),
        "swarms_fired": int(np.sum(sw.swarm_iterations > 0)),
    }
    if not corrected:
        return SampleResult(sw.pbest, scan_loglik(sw.pbest, obs), pv, stats)
    mean = sw.pbest
    mode, lap = linearised_posterior(mean, poses, pv, obs)
    step = delta_pose(mode, mean)  # where the local quadratic model puts the mode, seen from pbest
    cov = lap + step[:, :, None] * step[:, None, :]
    xs = sample_gauss3(mean, cov, draw_rng, jitter=PRIOR_JITTER)
    xs[:, 2] = wrap(xs[:, 2])
    dlogw = (
        scan_loglik(xs, obs)
        + gauss_logpdf3(delta_pose(xs, poses), pv, jitter=PRIOR_JITTER)
        - gauss_logpdf3(delta_pose(xs, mean), cov, jitter=PRIOR_JITTER)
    )
    return SampleResult(xs, dlogw, np.zeros_like(pv), stats)
