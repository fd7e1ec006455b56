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
