"""Paired comparisons over many worlds: pairs are (world, seed), and the tests respect the grouping.

Seeds of one world share its map, so they are not independent draws from the family of worlds: a
method can win every seed of one easy world and nothing elsewhere. The pooled tests here therefore
take the *world* as the unit. Per pair the paired ratio A/B of a metric (lower is better), and per
world the median of its log-ratios; then

- **across worlds**: the two-sided Wilcoxon signed-rank test of the world medians (n = worlds) and
  the sign test of how many worlds A wins: does the effect hold over the family?
- **within worlds**: a stratified signed-rank test (van Elteren's weights, 1 / (n + 1) per world,
  normal approximation): is there an effect in these worlds, each world a stratum?
- a **hierarchical bootstrap** CI of the geometric mean of the world medians: worlds resampled with
  replacement, then seeds within each drawn world, a fixed generator seed, so a report is
  reproducible.

The naive signed-rank test of all pairs as if independent is given for comparison only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

BOOTSTRAP_SAMPLES = 2000
BOOTSTRAP_SEED = 20261217


@dataclass(frozen=True)
class GroupedStats:
    """A against B over worlds (see the module's doc); ratios are A/B, below 1 means A is better."""

    worlds: int
    pairs: int
    pairs_won: float  # pairs where A < B, ties counting one half
    worlds_won: float  # worlds whose median ratio is below 1, ties one half
    world_median_ratio: dict[Any, float]  # per world: the median over its seeds of A/B
    gain: float  # geometric mean over worlds of the world median ratios
    ci: tuple[float, float]  # its hierarchical bootstrap 95 % interval
    across_p: float  # Wilcoxon signed-rank over the world medians' logs
    sign_p: float  # two-sided sign test over worlds
    within_p: float  # stratified signed-rank test, worlds as strata
    naive_p: float  # Wilcoxon over all pairs as if independent (ignores the grouping)


def pair_by_world(
    a: Iterable[Mapping[str, Any]], b: Iterable[Mapping[str, Any]], metric: str
) -> dict[Any, list[tuple[int, float, float]]]:
    """Rows of A and B matched by (world, seed) where both have a positive finite ``metric``."""
    ref = {(r["world"], r["seed"]): r.get(metric) for r in b}
    out: dict[Any, list[tuple[int, float, float]]] = {}
    for r in a:
        k = (r["world"], r["seed"])
        x, y = r.get(metric), ref.get(k)
        if _positive(x) and _positive(y):
            out.setdefault(r["world"], []).append((int(r["seed"]), float(x), float(y)))
    return {w: sorted(v) for w, v in sorted(out.items(), key=lambda kv: str(kv[0]))}


def _positive(v: Any) -> bool:
    return v is not None and bool(np.isfinite(v)) and v > 0


def grouped_comparison(
    pairs: Mapping[Any, Sequence[tuple[int, float, float]]],
    n_boot: int = BOOTSTRAP_SAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> GroupedStats:
    """The grouped statistics of :func:`pair_by_world`'s pairs (NaN where a test needs more data)."""
    from scipy import stats

    logs = {w: np.log(np.array([x for _, x, _ in v]) / np.array([y for _, _, y in v])) for w, v in pairs.items() if v}
    groups = list(logs.values())
    med = np.array([float(np.median(g)) for g in groups])
    all_logs = np.concatenate(groups) if groups else np.zeros(0)
    n_w = len(groups)
    won = float(np.sum(med < 0) + 0.5 * np.sum(med == 0))
    decided = int(np.sum(med != 0))
    sign_p = float(stats.binomtest(int(np.sum(med < 0)), decided, 0.5).pvalue) if decided else math.nan
    gain, lo, hi = hierarchical_bootstrap(groups, n_boot, seed)
    return GroupedStats(
        worlds=n_w,
        pairs=len(all_logs),
        pairs_won=float(np.sum(all_logs < 0) + 0.5 * np.sum(all_logs == 0)),
        worlds_won=won,
        world_median_ratio={w: float(np.exp(m)) for w, m in zip(logs, med, strict=True)},
        gain=gain,
        ci=(lo, hi),
        across_p=_wilcoxon(med),
        sign_p=sign_p,
        within_p=stratified_signed_rank_p(groups),
        naive_p=_wilcoxon(all_logs),
    )


def _wilcoxon(d: np.ndarray) -> float:
    from swarmslam.common.studies.experiment import wilcoxon_p

    return wilcoxon_p(d) if len(d) else math.nan


def stratified_signed_rank_p(groups: Sequence[np.ndarray]) -> float:
    """Two-sided p of the stratified Wilcoxon signed-rank test (van Elteren weights 1/(n+1)).

    Each stratum's signed-rank sum W⁺ (zeros dropped, ties mid-ranked) is centred on its null
    mean n(n+1)/4; the weighted sum over strata, divided by the root of its null variance (with the
    tie correction), is referred to the standard normal.
    """
    from scipy import stats

    num, var = 0.0, 0.0
    for g in groups:
        d = np.asarray(g, dtype=np.float64)
        d = d[d != 0]
        n = len(d)
        if n == 0:
            continue
        ranks = stats.rankdata(np.abs(d))
        w_plus = float(ranks[d > 0].sum())
        _, counts = np.unique(np.abs(d), return_counts=True)
        v = n * (n + 1) * (2 * n + 1) / 24 - float(np.sum(counts**3 - counts)) / 48
        weight = 1.0 / (n + 1)
        num += weight * (w_plus - n * (n + 1) / 4)
        var += weight * weight * v
    if var <= 0:
        return math.nan
    return float(2 * stats.norm.sf(abs(num) / math.sqrt(var)))


def hierarchical_bootstrap(
    groups: Sequence[np.ndarray], n_boot: int = BOOTSTRAP_SAMPLES, seed: int = BOOTSTRAP_SEED, conf: float = 0.95
) -> tuple[float, float, float]:
    """exp(mean over worlds of the world median log-ratio), with its two-level bootstrap interval.

    Each resample draws as many worlds as there are, with replacement, then within each drawn world
    as many seeds as it has, with replacement; the interval is the percentile interval.
    """
    groups = [np.asarray(g, dtype=np.float64) for g in groups if len(g)]
    if not groups:
        return math.nan, math.nan, math.nan
    point = float(np.exp(np.mean([np.median(g) for g in groups])))
    if len(groups) < 2:
        return point, math.nan, math.nan
    rng = np.random.default_rng(seed)
    n_w = len(groups)
    stat = np.empty(n_boot)
    for b in range(n_boot):
        picks = rng.integers(n_w, size=n_w)
        stat[b] = np.mean([np.median(groups[i][rng.integers(len(groups[i]), size=len(groups[i]))]) for i in picks])
    lo, hi = np.quantile(stat, [(1 - conf) / 2, (1 + conf) / 2])
    return point, float(np.exp(lo)), float(np.exp(hi))


def feature_correlations(
    gain: Mapping[Any, float], features: Mapping[Any, Mapping[str, float | None]], names: Sequence[str]
) -> dict[str, tuple[float, float, int]]:
    """Spearman's ρ, its p and the worlds counted, of each feature against the world's log gain."""
    from scipy import stats

    out: dict[str, tuple[float, float, int]] = {}
    for name in names:
        xs, ys = [], []
        for w, g in gain.items():
            v = features.get(w, {}).get(name)
            if v is not None and np.isfinite(v) and np.isfinite(g) and g > 0:
                xs.append(float(v))
                ys.append(math.log(g))
        if len(xs) >= 3 and len(set(xs)) > 1 and len(set(ys)) > 1:
            res = stats.spearmanr(xs, ys)
            out[name] = (float(res.statistic), float(res.pvalue), len(xs))
        else:
            out[name] = (math.nan, math.nan, len(xs))
    return out
