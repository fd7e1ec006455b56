"""The paired comparison table of the benchmark scripts: each group of runs against its baseline,
seed by seed (median, quartiles, runs over the divergence bound, wins and the Wilcoxon p-value)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmslam.common.studies.experiment import DIVERGENCE_BOUND_M, wilcoxon_p

Rows = Sequence[Mapping[str, Any]]


@dataclass(frozen=True)
class Column:
    """An extra column: header, width, format spec and the value of a group's runs."""

    header: str
    width: int
    spec: str
    value: Callable[[Rows], float]


def median_of(key: str, default: float = 0.0) -> Callable[[Rows], float]:
    """A column value: the median of ``key`` over a group's runs."""
    return lambda rs: float(np.median([r.get(key, default) for r in rs]))


def paired_table(
    groups: Mapping[str, Rows],
    *,
    error: str = "rmse_position_m",
    baseline: Callable[[str], str] | None = None,
    columns: Sequence[Column] = (),
    label: str = "variant",
    label_width: int = 15,
) -> str:
    """One line per group: runs, median, q25, q75 of ``error``, runs over the divergence bound, and
    against its baseline (``baseline(name)``, default the first group) the seeds it wins and the
    paired Wilcoxon p-value; then the extra ``columns``. Groups are paired run by run, in order."""
    names = list(groups)
    base_of = baseline or (lambda _: names[0])
    head = f"{label:<{label_width}}{'runs':>5}{'median':>8}{'q25':>7}{'q75':>7}{'>10m':>6}{'win':>8}{'p':>8}"
    head += "".join(f"{c.header:>{c.width}}" for c in columns)
    lines = [head, "-" * len(head)]
    for name in names:
        rs = groups[name]
        e = np.array([r[error] for r in rs], dtype=float)
        q25, med, q75 = np.percentile(e, [25, 50, 75])
        base = base_of(name)
        if base == name:
            win, p = "-", "-"
        else:
            ref = np.array([r[error] for r in groups[base]], dtype=float)
            win, p = f"{int(np.sum(e < ref))}/{len(e)}", f"{wilcoxon_p(e - ref):.3f}"
        over = int(np.sum(e > DIVERGENCE_BOUND_M))
        line = f"{name:<{label_width}}{len(e):>5}{med:>8.2f}{q25:>7.2f}{q75:>7.2f}{over:>6}{win:>8}{p:>8}"
        line += "".join(f"{format(c.value(rs), c.spec):>{c.width}}" for c in columns)
        lines.append(line)
    return "\n".join(lines)


def pool_associations(known: Rows, ml: Rows, resamples: int, rng: np.random.Generator) -> dict[str, Any]:
    """Pool paired known/ml runs (``known[i]`` and ``ml[i]`` one seed of one recording): the
    observation shares over all accepted observations, the medians and their ratio, and 90 %
    bootstrap intervals of the ratio and the own-cluster share (runs resampled in pairs)."""
    if len(known) != len(ml) or not ml:
        raise ValueError(f"expected paired runs, got {len(known)} known and {len(ml)} ml")
    rmse = np.array([[k["rmse_position_m"], m["rmse_position_m"]] for k, m in zip(known, ml, strict=True)])
    acc = np.array([m["association_accepted"] for m in ml], dtype=np.float64)
    share = {f: np.array([m[f"association_{f}_fraction"] for m in ml]) * acc for f in ("own", "cluster", "wrong")}
    both = share["own"] + share["cluster"]
    n = len(ml)
    picks = rng.integers(0, n, (resamples, n))
    ratios = np.median(rmse[picks, 1], axis=1) / np.median(rmse[picks, 0], axis=1)
    own_cluster = both[picks].sum(axis=1) / np.maximum(acc[picks].sum(axis=1), 1.0)
    total = max(float(acc.sum()), 1.0)
    known_median, ml_median = float(np.median(rmse[:, 0])), float(np.median(rmse[:, 1]))
    return {
        "runs": n,
        "accepted": int(acc.sum()),
        "own": float(share["own"].sum() / total),
        "cluster": float(share["cluster"].sum() / total),
        "own_cluster": float(both.sum() / total),
        "wrong": float(share["wrong"].sum() / total),
        "known_median": known_median,
        "ml_median": ml_median,
        "ratio": ml_median / known_median,
        "ml_better": int(np.sum(rmse[:, 1] < rmse[:, 0])),
        "ratio_interval": (float(np.percentile(ratios, 5)), float(np.percentile(ratios, 95))),
        "own_cluster_interval": (float(np.percentile(own_cluster, 5)), float(np.percentile(own_cluster, 95))),
    }
