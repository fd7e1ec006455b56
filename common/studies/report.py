"""The report of a Monte Carlo experiment folder: ``report.md`` with PNG figures, as in the paper.

:func:`render_report` reads what ``services.experiment`` stored (run records and per-scan
traces), writes ``DIR/report.md``, ``DIR/figures/*.png`` and ``DIR/groups.csv`` (one row per
scenario, method and particle count), and returns the report's path.

Figures, after the paper's section 4: estimated and true paths with the landmarks for the median
seed of each configuration (Figs. 9, 11, ...), that run's pose error per axis with its 2σ bounds
(Figs. 10, 12, ...), the RMS error over runs per scan with the RMS of the radial bound
2√(Pxx + Pyy), R over time (Figs. 23, 26), RMSE against particle count, and ANEES against time
with its 95 % χ² band.

One section per claim of the paper, each with a table and a verdict from :data:`VERDICT_RULE`:
(a) with 5 and 20 particles the proposed method is more accurate than FastSLAM 1.0; (b) its
accuracy hardly depends on the particle count; (c) with low measurement noise FastSLAM 1.0 with
5 particles diverges while the proposed method stays robust; (d) with a wrong R the ANFIS drives
R to the truth and beats static R; (e) the proposed method is more consistent (NEES).

Figures are drawn on :class:`matplotlib.figure.Figure` with the Agg canvas: no pyplot, no
global backend, nothing displayed.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmslam.common.config import VARIANTS
from swarmslam.common.studies.experiment import (
    DIVERGENCE_BOUND_M,
    PairedStats,
    anees,
    exact_mcnemar_p,
    load_experiment_meta,
    load_rows,
    load_trace,
    median_ci,
    outside_fraction,
    paired_stats,
    per_scan_rms,
    quartiles,
    stack,
    wilcoxon_p,
)
from swarmslam.common.topology import SMOOTHER_VARIANTS, smoother_alone

if TYPE_CHECKING:
    from matplotlib.figure import Figure

REPORT_NAME = "report.md"
FIGURES_DIR = "figures"
GROUPS_CSV = "groups.csv"
DPI = 90

ALPHA = 0.05  # significance level of every paired test
MIN_PAIRS = 5  # fewer paired seeds (or runs) than this: inconclusive whatever the numbers
POWER_PAIRS = 20  # a difference not significant over at least this many pairs counts against a claimed one
EQUIVALENCE_RATIO = 1.25  # "hardly depends": RMSE ratios between 1/1.25 and 1.25
DIVERGES_RATE = 0.5  # "FastSLAM diverges": at least half of the runs diverge
ROBUST_RATE = 0.1  # "robust": at most a tenth of the runs diverge
R_TOLERANCE = 0.2  # "R converges to the truth": median final |sigma_hat / sigma - 1| at most this, both components

VERDICT_RULE = (
    f"Each claim is split into checks. A *comparison* check pairs two methods by seed on one per-run "
    f"metric (lower is better) and applies the two-sided Wilcoxon signed-rank test: **confirmed** when the "
    f"claimed method is better (negative median paired difference) with p < {ALPHA}; **not confirmed** when "
    f"the opposite holds with p < {ALPHA}, or when p ≥ {ALPHA} over at least {POWER_PAIRS} pairs (no "
    f"detectable improvement with that many seeds); **inconclusive** otherwise (p ≥ {ALPHA} with fewer than "
    f"{POWER_PAIRS} pairs, or fewer than {MIN_PAIRS} pairs). The *equivalence* check of (b) takes the "
    f"paired ratio RMSE(fewest particles) / RMSE(most particles) per seed: confirmed when the distribution-free "
    f"95 % confidence interval of its median lies within [1/{EQUIVALENCE_RATIO}, {EQUIVALENCE_RATIO}]; not "
    f"confirmed when that interval lies entirely outside it, or when the Wilcoxon test finds a difference "
    f"(p < {ALPHA}) with the median ratio outside it; inconclusive otherwise. *Threshold* checks: 'diverges' "
    f"means a divergence rate of at least {DIVERGES_RATE:.0%}, 'robust' at most {ROBUST_RATE:.0%}, 'drives R to "
    f"the truth' a median final error of both σ̂ within {R_TOLERANCE:.0%} of the true σ; they need at least "
    f"{MIN_PAIRS} runs. A claim is confirmed when all its checks are, not confirmed when any check is not "
    f"confirmed, and inconclusive otherwise."
)

COLORS = {
    "fastslam1": "tab:blue",
    "fastslam2": "tab:orange",
    "nf-pso": "tab:green",
    "pso": "tab:red",
    "anfis": "tab:purple",
    "covmatch": "tab:brown",
}
SCENARIO_ORDER = ("bailey", "paper", "paper-lownoise", "paper-wrong-r", "paper-low-r")
SUMMARY_METRICS = (
    ("rmse_position_m", "RMSE position (m)"),
    ("rmse_heading_deg", "RMSE heading (deg)"),
    ("final_position_error_m", "final position error (m)"),
    ("map_rmse_m", "map RMSE (m)"),
    ("aligned_rmse_position_m", "aligned RMSE position (m)"),
    ("nees_pose_mean", "mean NEES per run"),
    ("r_final_rel_err_range", "final R error, range"),
    ("r_final_rel_err_bearing", "final R error, bearing"),
    ("wall_s", "wall time (s)"),
)


# ---------------------------------------------------------------------------------------------
# Verdicts


@dataclass(frozen=True)
class Verdict:
    """A check's or a claim's outcome: 'confirmed', 'not confirmed' or 'inconclusive', and why."""

    label: str
    reason: str

    def md(self) -> str:
        return f"**{self.label}**"


def world_label(world: str) -> str:
    """A world as a report names it: a shipped name as it is, a file by its name alone (never a
    machine's absolute path)."""
    return world if "/" not in world and "\\" not in world else Path(world).name


def comparison_verdict(ps: PairedStats) -> Verdict:
    """Is A better than B (lower metric)? See :data:`VERDICT_RULE`."""
    if ps.n < MIN_PAIRS:
        return Verdict("inconclusive", f"{ps.n} paired runs (< {MIN_PAIRS})")
    direction = ps.median_diff if ps.median_diff != 0 else 0.5 - ps.win_rate
    p = ps.wilcoxon_p
    if p < ALPHA and direction < 0:
        return Verdict("confirmed", f"better in {ps.win_rate:.0%} of {ps.n} seeds, p = {_p(p)}")
    if p < ALPHA and direction > 0:
        return Verdict("not confirmed", f"worse: better in only {ps.win_rate:.0%} of {ps.n} seeds, p = {_p(p)}")
    if ps.n >= POWER_PAIRS:
        return Verdict("not confirmed", f"no significant difference over {ps.n} seeds (p = {_p(p)})")
    return Verdict("inconclusive", f"no significant difference over {ps.n} seeds (p = {_p(p)}; < {POWER_PAIRS})")


def equivalence_verdict(log_ratios: Sequence[float]) -> tuple[Verdict, float, tuple[float, float], float]:
    """Does the metric hardly change? (verdict, median ratio, its 95 % CI, Wilcoxon p) of paired ln-ratios."""
    x = np.asarray([v for v in log_ratios if np.isfinite(v)], dtype=np.float64)
    if len(x) < MIN_PAIRS:
        return (
            Verdict("inconclusive", f"{len(x)} paired runs (< {MIN_PAIRS})"),
            math.nan,
            (math.nan, math.nan),
            math.nan,
        )
    med = float(np.exp(np.median(x)))
    lo, hi = median_ci(x)
    ci = (float(np.exp(lo)), float(np.exp(hi)))
    p = wilcoxon_p(x)
    bound = math.log(EQUIVALENCE_RATIO)
    if -bound <= lo and hi <= bound:
        v = Verdict("confirmed", f"the 95 % CI of the median ratio, {_f(ci[0])}-{_f(ci[1])}, is within ±25 %")
    elif lo > bound or hi < -bound or (p < ALPHA and abs(math.log(med)) > bound):
        v = Verdict("not confirmed", f"median ratio {_f(med)} (95 % CI {_f(ci[0])}-{_f(ci[1])}, p = {_p(p)})")
    else:
        v = Verdict("inconclusive", f"median ratio {_f(med)}, 95 % CI {_f(ci[0])}-{_f(ci[1])} too wide to tell")
    return v, med, ci, p


def threshold_verdict(n: int, ok: bool, text: str) -> Verdict:
    """A check of a rate or a median against a stated threshold (needs MIN_PAIRS runs)."""
    if n < MIN_PAIRS:
        return Verdict("inconclusive", f"{n} runs (< {MIN_PAIRS})")
    return Verdict("confirmed" if ok else "not confirmed", text)


def combine(checks: Iterable[tuple[str, Verdict]]) -> Verdict:
    """A claim from its (name, verdict) checks: all confirmed: confirmed; any not confirmed: not
    confirmed; else inconclusive."""
    checks = list(checks)
    labels = [v.label for _, v in checks]
    if not checks:
        return Verdict("inconclusive", "no data for this claim")
    if "not confirmed" in labels:
        return Verdict("not confirmed", f"{labels.count('not confirmed')} of {len(checks)} checks not confirmed")
    if all(x == "confirmed" for x in labels):
        return Verdict("confirmed", f"all {len(checks)} checks confirmed")
    return Verdict("inconclusive", f"{labels.count('inconclusive')} of {len(checks)} checks inconclusive")


# ---------------------------------------------------------------------------------------------
# Formatting


def _f(x: Any, nd: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    ax = abs(float(x))
    if ax != 0 and (ax >= 1e5 or ax < 10 ** (-nd)):
        return f"{float(x):.{max(nd, 1)}e}"
    return f"{float(x):.{nd}f}"


def _p(p: float) -> str:
    if p is None or not math.isfinite(p):
        return "–"
    return f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def _iqr(q: tuple[float, float, float], nd: int = 2) -> str:
    return f"{_f(q[1], nd)} [{_f(q[0], nd)}, {_f(q[2], nd)}]"


def _table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n" + "\n".join(lines) + "\n\n"


# ---------------------------------------------------------------------------------------------
# The experiment's data


class ExperimentData:
    """Rows and traces of an experiment folder, grouped by (scenario, method, particles)."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.meta = load_experiment_meta(out)
        self.bound = float(self.meta.get("divergence_bound_m", DIVERGENCE_BOUND_M))
        self.rows = load_rows(out, self.bound)
        self.ok = [r for r in self.rows if r["ok"]]
        self.failed = [r for r in self.rows if not r["ok"]]
        known = {r["scenario"] for r in self.rows}
        self.scenarios = [s for s in SCENARIO_ORDER if s in known] + sorted(known - set(SCENARIO_ORDER))
        variant_rank = {v: i for i, v in enumerate(VARIANTS)}
        methods = {(r["method"], r["variant"]) for r in self.rows}
        self.methods = [m for m, _ in sorted(methods, key=lambda mv: (variant_rank.get(mv[1], 99), mv[0]))]
        self.variant_of = {r["method"]: r["variant"] for r in self.rows}
        # the smoother (isam2, batch) does not depend on the particle count: its runs (particles 0) are
        # kept apart from the filters' and reported once per scenario (smoother_section)
        self.smoother_methods = sorted(
            (m for m in self.methods if smoother_alone(self.variant_of[m])),
            key=lambda m: (SMOOTHER_VARIANTS.index(self.variant_of[m]), m),
        )
        self.methods = [m for m in self.methods if m not in self.smoother_methods]
        self.particles = sorted({r["particles"] for r in self.rows if not smoother_alone(r["variant"])})
        self.worlds = sorted({r["world"] for r in self.rows})
        self._traces: dict[str, dict[str, np.ndarray] | None] = {}

    def group(self, scenario: str, method: str, particles: int) -> list[dict[str, Any]]:
        """The successful runs of one configuration, by seed."""
        rows = [
            r for r in self.ok if r["scenario"] == scenario and r["method"] == method and r["particles"] == particles
        ]
        return sorted(rows, key=lambda r: r["seed"])

    def all_runs(self, scenario: str, method: str, particles: int) -> list[dict[str, Any]]:
        return [
            r for r in self.rows if r["scenario"] == scenario and r["method"] == method and r["particles"] == particles
        ]

    def by_seed(self, scenario: str, method: str, particles: int, metric: str | Callable[[dict], Any]) -> dict:
        get = metric if callable(metric) else (lambda r: r[metric])
        pair = (lambda r: (r["world"], r["seed"])) if len(self.worlds) > 1 else (lambda r: r["seed"])  # noqa: E731
        return {pair(r): get(r) for r in self.group(scenario, method, particles)}

    def trace(self, key: str) -> dict[str, np.ndarray] | None:
        if key not in self._traces:
            self._traces[key] = load_trace(self.out, key)
        return self._traces[key]

    def traces(self, scenario: str, method: str, particles: int) -> list[dict[str, np.ndarray]]:
        out = []
        for r in self.group(scenario, method, particles):
            t = self.trace(r["key"])
            if t is not None:
                out.append(t)
        return out

    def median_run(self, scenario: str, method: str, particles: int) -> dict[str, Any] | None:
        """The run with the median RMS position error (the lower middle one for an even count)."""
        rows = [r for r in self.group(scenario, method, particles) if r["rmse_position_m"] is not None]
        if not rows:
            return None
        rows.sort(key=lambda r: r["rmse_position_m"])
        return rows[(len(rows) - 1) // 2]

    def present(self, scenario: str, method: str | None, particles: int | None = None) -> bool:
        if method is None:
            return False
        ms = self.particles if particles is None else [particles]
        return any(self.group(scenario, method, m) for m in ms)

    def revisions(self) -> str:
        """The source revisions the stored runs were made with, and how many runs each."""
        counts: dict[str, int] = {}
        for r in self.rows:
            rev = r.get("git_revision") or "not recorded"
            counts[rev] = counts.get(rev, 0) + 1
        return ", ".join(f"{rev} ({n} runs)" for rev, n in sorted(counts.items(), key=lambda kv: -kv[1]))

    def scenario_config(self, scenario: str) -> dict[str, Any]:
        for rec_row in self.rows:
            if rec_row["scenario"] == scenario:
                return _record_config(self.out, rec_row["key"])
        return {}


def _record_config(out: Path, key: str) -> dict[str, Any]:
    import json

    try:
        return json.loads((out / "runs" / f"{key}.json").read_text())["config"]
    except (OSError, ValueError, KeyError):
        return {}


def group_summary(data: ExperimentData) -> list[dict[str, Any]]:
    """One row per (scenario, method, particles): quartiles of the metrics, divergence, ANEES."""
    out = []
    for sc in data.scenarios:
        for method in data.methods:
            for m in data.particles:
                every = data.all_runs(sc, method, m)
                if not every:
                    continue
                rows = data.group(sc, method, m)
                row: dict[str, Any] = {
                    "scenario": sc,
                    "method": method,
                    "particles": m,
                    "runs": len(rows),
                    "failed": len(every) - len(rows),
                }
                div = [r["diverged"] for r in rows if r["diverged"] is not None]
                row["diverged"] = int(sum(div))
                row["divergence_rate"] = float(np.mean(div)) if div else math.nan
                for k, _ in SUMMARY_METRICS:
                    q = quartiles(r[k] for r in rows)
                    row[f"{k}_q1"], row[f"{k}_median"], row[f"{k}_q3"] = q
                tr = data.traces(sc, method, m)
                if tr:
                    band = anees(stack(tr, "nees"))
                    v = band["anees"]
                    row["anees_median_over_scans"] = float(np.nanmedian(v)) if np.isfinite(v).any() else math.nan
                    row["anees_mean_over_scans"] = float(np.nanmean(v)) if np.isfinite(v).any() else math.nan
                    row["anees_outside_band_fraction"] = outside_fraction(band)
                    row["anees_band_lo"] = float(np.nanmin(band["lo"])) if len(v) else math.nan
                    row["anees_band_hi"] = float(np.nanmax(band["hi"])) if len(v) else math.nan
                out.append(row)
    return out


def write_groups_csv(path: Path, groups: list[dict[str, Any]]) -> None:
    cols: list[str] = []
    for g in groups:
        cols += [k for k in g if k not in cols]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for g in groups:
            w.writerow({k: g.get(k, "") for k in cols})


# ---------------------------------------------------------------------------------------------
# Figures


def _color(data: ExperimentData, method: str) -> str:
    return COLORS.get(data.variant_of.get(method, method), "tab:gray")


def _figure(width: float, height: float) -> Figure:
    """A new figure on the Agg canvas (matplotlib is imported here: the CLI imports this module always)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> None:
    fig.savefig(path, dpi=DPI)


class Figures:
    """Draws each figure once into DIR/figures and returns its path relative to DIR."""

    def __init__(self, data: ExperimentData, fig_dir: Path) -> None:
        self.data = data
        self.dir = fig_dir
        self.done: dict[str, str | None] = {}

    def _once(self, name: str, draw: Callable[[], Figure | None]) -> str | None:
        if name not in self.done:
            fig = draw()
            if fig is None:
                self.done[name] = None
            else:
                _save(fig, self.dir / name)
                self.done[name] = f"{FIGURES_DIR}/{name}"
        return self.done[name]

    def paths(self, sc: str, m: int) -> str | None:
        """Estimated and true path with the landmarks, median seed of each method (Figs. 9, 11, ...)."""

        def draw() -> Figure | None:
            runs = [(meth, self.data.median_run(sc, meth, m)) for meth in self.data.methods]
            runs = [(meth, r) for meth, r in runs if r is not None and self.data.trace(r["key"]) is not None]
            if not runs:
                return None
            fig = _figure(5.0 * len(runs), 4.6)
            for i, (meth, r) in enumerate(runs):
                ax = fig.add_subplot(1, len(runs), i + 1)
                t = self.data.trace(r["key"])
                assert t is not None
                c = _color(self.data, meth)
                ax.plot(t["true_pose"][:, 0], t["true_pose"][:, 1], "-", color="0.3", lw=0.8, label="true path")
                ax.plot(t["est_pose"][:, 0], t["est_pose"][:, 1], ":", color=c, lw=1.2, label="estimated path")
                lt = t["landmarks_true"]
                ax.plot(lt[:, 0], lt[:, 1], "*", color="k", ms=7, label="true landmarks")
                le = t["landmarks_est"]
                ax.plot(le[:, 0], le[:, 1], "+", color=c, ms=8, mew=1.5, label="estimated landmarks")
                ax.set_aspect("equal", adjustable="datalim")
                ax.set_title(f"{meth}, M = {m}, seed {r['seed']}: RMSE {_f(r['rmse_position_m'])} m", fontsize=9)
                ax.set_xlabel("x (m)")
                ax.set_ylabel("y (m)")
                if i == 0:
                    ax.legend(fontsize=7, loc="best")
            fig.suptitle(f"{sc}: median seed by RMS position error", fontsize=10)
            return fig

        return self._once(f"paths_{sc}_m{m}.png", draw)

    def pose_error(self, sc: str, m: int) -> str | None:
        """Error per axis of the median run with ±2σ from the pose covariance (Figs. 10, 12, ...)."""

        def draw() -> Figure | None:
            runs = [(meth, self.data.median_run(sc, meth, m)) for meth in self.data.methods]
            runs = [(meth, r) for meth, r in runs if r is not None and self.data.trace(r["key"]) is not None]
            if not runs:
                return None
            fig = _figure(4.6 * len(runs), 6.6)
            axes = [("err_x", "sigma_x", "x error (m)"), ("err_y", "sigma_y", "y error (m)")]
            axes.append(("err_heading_deg", "sigma_heading_deg", "heading error (deg)"))
            for j, (meth, r) in enumerate(runs):
                t = self.data.trace(r["key"])
                assert t is not None
                for i, (e, s, label) in enumerate(axes):
                    ax = fig.add_subplot(3, len(runs), i * len(runs) + j + 1)
                    ax.plot(t["t"], t[e], "-", color=_color(self.data, meth), lw=0.8, label="error")
                    ax.plot(t["t"], 2 * t[s], "--", color="tab:red", lw=0.7, label="±2σ")
                    ax.plot(t["t"], -2 * t[s], "--", color="tab:red", lw=0.7)
                    ax.set_ylabel(label, fontsize=8)
                    if i == 0:
                        ax.set_title(f"{meth}, M = {m}, seed {r['seed']}", fontsize=9)
                        if j == 0:
                            ax.legend(fontsize=7)
                    if i == 2:
                        ax.set_xlabel("time (s)")
            fig.suptitle(f"{sc}: pose error with 2σ bounds (median seed)", fontsize=10)
            return fig

        return self._once(f"pose_error_{sc}_m{m}.png", draw)

    def mc_error(self, sc: str) -> str | None:
        """RMS over runs of position and heading error per scan, with the RMS 2σ bound (dashed)."""

        def draw() -> Figure | None:
            cols = [m for m in self.data.particles if any(self.data.traces(sc, x, m) for x in self.data.methods)]
            if not cols:
                return None
            fig = _figure(5.2 * len(cols), 6.0)
            for j, m in enumerate(cols):
                ax_p = fig.add_subplot(2, len(cols), j + 1)
                ax_h = fig.add_subplot(2, len(cols), len(cols) + j + 1)
                for meth in self.data.methods:
                    tr = self.data.traces(sc, meth, m)
                    if not tr:
                        continue
                    c, t = _color(self.data, meth), stack(tr, "t")[0]
                    bound = 2 * np.sqrt(stack(tr, "sigma_x") ** 2 + stack(tr, "sigma_y") ** 2)
                    ax_p.plot(t, per_scan_rms(stack(tr, "pos_err")), color=c, lw=1, label=f"{meth} (N={len(tr)})")
                    ax_p.plot(t, per_scan_rms(bound), "--", color=c, lw=0.7)
                    ax_h.plot(t, per_scan_rms(stack(tr, "head_err_deg")), color=c, lw=1)
                    ax_h.plot(t, per_scan_rms(2 * stack(tr, "sigma_heading_deg")), "--", color=c, lw=0.7)
                ax_p.set_title(f"M = {m}", fontsize=9)
                ax_p.set_ylabel("RMS position error (m)")
                ax_h.set_ylabel("RMS heading error (deg)")
                ax_h.set_xlabel("time (s)")
                ax_p.legend(fontsize=7)
            fig.suptitle(f"{sc}: error over runs (solid) and RMS of the 2σ bound (dashed)", fontsize=10)
            return fig

        return self._once(f"mc_error_{sc}.png", draw)

    def anees(self, sc: str) -> str | None:
        """ANEES over runs against time, log scale, with the 95 % χ² band."""

        def draw() -> Figure | None:
            cols = [m for m in self.data.particles if any(self.data.traces(sc, x, m) for x in self.data.methods)]
            if not cols:
                return None
            fig = _figure(5.2 * len(cols), 3.8)
            for j, m in enumerate(cols):
                ax = fig.add_subplot(1, len(cols), j + 1)
                drawn_band = False
                for meth in self.data.methods:
                    tr = self.data.traces(sc, meth, m)
                    if not tr:
                        continue
                    band, t = anees(stack(tr, "nees")), stack(tr, "t")[0]
                    if not drawn_band:
                        ax.fill_between(
                            t, band["lo"], band["hi"], color="0.7", alpha=0.6, label=f"95 % band, N = {len(tr)}"
                        )
                        drawn_band = True
                    frac = outside_fraction(band)
                    ax.plot(t, band["anees"], color=_color(self.data, meth), lw=0.8, label=f"{meth} ({frac:.0%} out)")
                ax.set_yscale("log")
                ax.set_title(f"M = {m}", fontsize=9)
                ax.set_xlabel("time (s)")
                ax.set_ylabel("ANEES (3 DOF)")
                ax.legend(fontsize=7)
            fig.suptitle(f"{sc}: pose ANEES over runs", fontsize=10)
            return fig

        return self._once(f"anees_{sc}.png", draw)

    def r_sigma(self, sc: str) -> str | None:
        """The filter's R (as σ) over time: median and quartiles over runs, truth and start (Figs. 23, 26)."""

        def draw() -> Figure | None:
            cols = [m for m in self.data.particles if any(self.data.traces(sc, x, m) for x in self.data.methods)]
            if not cols:
                return None
            fig = _figure(5.2 * len(cols), 5.6)
            for j, m in enumerate(cols):
                axes = [fig.add_subplot(2, len(cols), j + 1), fig.add_subplot(2, len(cols), len(cols) + j + 1)]
                ref = None
                for meth in self.data.methods:
                    tr = self.data.traces(sc, meth, m)
                    if not tr:
                        continue
                    ref = tr[0]
                    t = stack(tr, "t")[0]
                    for ax, name in zip(axes, ("r_sigma_range", "r_sigma_bearing_deg"), strict=True):
                        v = stack(tr, name)
                        q1, med, q3 = np.nanpercentile(v, [25, 50, 75], axis=0)
                        c = _color(self.data, meth)
                        ax.plot(t, med, color=c, lw=1, label=meth)
                        ax.fill_between(t, q1, q3, color=c, alpha=0.2)
                if ref is not None:
                    for i, ax in enumerate(axes):
                        ax.axhline(float(ref["r_true_sigma"][i]), color="k", ls="--", lw=0.8, label="true")
                        ax.axhline(float(ref["r_initial_sigma"][i]), color="0.5", ls=":", lw=0.8, label="initial")
                axes[0].set_title(f"M = {m}", fontsize=9)
                axes[0].set_ylabel("range σ (m)")
                axes[1].set_ylabel("bearing σ (deg)")
                axes[1].set_xlabel("time (s)")
                axes[0].legend(fontsize=7)
            fig.suptitle(f"{sc}: the filter's R over time (median and quartiles over runs)", fontsize=10)
            return fig

        return self._once(f"r_{sc}.png", draw)

    def rmse_vs_particles(self) -> str | None:
        """Median RMS position error (quartiles as bars) against the particle count, per scenario."""

        def draw() -> Figure | None:
            scs = self.data.scenarios
            if not scs or not self.data.ok:
                return None
            fig = _figure(4.2 * len(scs), 3.8)
            n = len(self.data.methods)
            for i, sc in enumerate(scs):
                ax = fig.add_subplot(1, len(scs), i + 1)
                for k, meth in enumerate(self.data.methods):
                    ms, med, lo, hi = [], [], [], []
                    for m in self.data.particles:
                        q = quartiles(r["rmse_position_m"] for r in self.data.group(sc, meth, m))
                        if math.isfinite(q[1]):
                            ms.append(m * (1.0 + 0.04 * (k - (n - 1) / 2)))
                            med.append(q[1])
                            lo.append(q[1] - q[0])
                            hi.append(q[2] - q[1])
                    if ms:
                        ax.errorbar(ms, med, yerr=[lo, hi], marker="o", capsize=3, color=_color(self.data, meth))
                        ax.lines[-1].set_label(meth)
                ax.set_xscale("log")
                ax.set_xticks(self.data.particles, [str(m) for m in self.data.particles])
                ax.set_xticks([], minor=True)
                ax.set_title(sc, fontsize=9)
                ax.set_xlabel("particles")
                if i == 0:
                    ax.set_ylabel("RMS position error (m)")
                    ax.legend(fontsize=7)
            fig.suptitle("RMSE against particle count: median and quartiles over seeds", fontsize=10)
            return fig

        return self._once("rmse_vs_particles.png", draw)


def _img(path: str | None, alt: str) -> str:
    return f"\n![{alt}]({path})\n\n" if path else ""


# ---------------------------------------------------------------------------------------------
# The claims


@dataclass
class ClaimResult:
    """A claim's section: its verdict, the checks behind it, and Markdown."""

    key: str
    title: str
    verdict: Verdict
    checks: list[tuple[str, Verdict]]
    body: str
    headline: str


def _checks_md(checks: list[tuple[str, Verdict]]) -> str:
    if not checks:
        return "\nNo check could be made: the runs it needs are missing.\n\n"
    return _table(["check", "verdict", "why"], [(name, v.md(), v.reason) for name, v in checks])


def _pick_particles(data: ExperimentData, want: int, sc: str, methods: Sequence[str | None]) -> int | None:
    """``want`` if every method has runs with it in ``sc``, else the nearest count that has."""
    have = [m for m in data.particles if all(meth is not None and data.group(sc, meth, m) for meth in methods)]
    if not have:
        return None
    return min(have, key=lambda m: (abs(m - want), m))


def claim_a(data: ExperimentData, sc: str, prop: str | None, base: str, fig: Figures) -> ClaimResult:
    checks: list[tuple[str, Verdict]] = []
    rows = []
    extra = []
    for m in data.particles:
        if prop is None or not (data.group(sc, prop, m) and data.group(sc, base, m)):
            continue
        ps = paired_stats(data.by_seed(sc, prop, m, "rmse_position_m"), data.by_seed(sc, base, m, "rmse_position_m"))
        v = comparison_verdict(ps)
        checks.append((f"M = {m}: {prop} has a lower RMSE than {base}", v))
        rows.append(_paired_row(f"M = {m}", ps, v))
        for metric, label in (
            ("final_position_error_m", "final position error"),
            ("map_rmse_m", "map RMSE"),
            ("aligned_rmse_position_m", "aligned RMSE"),
            ("rmse_heading_deg", "RMSE heading (deg)"),
        ):
            pe = paired_stats(data.by_seed(sc, prop, m, metric), data.by_seed(sc, base, m, metric))
            extra.append(_paired_row(f"M = {m}, {label}", pe, comparison_verdict(pe), counted=False))
    verdict = combine(checks)
    head = ["", "pairs", f"{base} median [IQR]", f"{prop} median [IQR]", "median diff", "win rate", "Wilcoxon p"]
    body = [
        f"Scenario `{sc}`, metric: RMS position error over the run (m), paired by seed; the win rate is the "
        f"share of seeds where {prop} is better.\n",
        _table([*head, "verdict"], rows) if rows else "No paired runs.\n",
        "\nThe same comparison on other metrics (not part of the verdict):\n\n" + _table([*head, "verdict"], extra)
        if extra
        else "",
        "\nEvery method against the baseline in every scenario on RMS position error (for comparison; "
        "verdicts in parentheses are not part of this claim's):\n\n" + _others_table(data, base),
        claim_smoother_table(data, sc, [(x, m) for x in (base, prop) for m in data.particles]),
        "\n" + _checks_md(checks),
        _img(fig.rmse_vs_particles(), "RMSE against particle count"),
    ]
    for m in data.particles:
        body.append(_img(fig.paths(sc, m), f"paths {sc} M={m}"))
        body.append(_img(fig.pose_error(sc, m), f"pose error {sc} M={m}"))
    headline = "; ".join(f"{r[0]}: {r[3]} vs {r[2]} m, p = {r[6]}" for r in rows)
    return ClaimResult(
        "a",
        f"(a) with 5 and 20 particles {prop} is more accurate than {base}",
        verdict,
        checks,
        "".join(body),
        headline,
    )


def _paired_row(label: str, ps: PairedStats, v: Verdict, counted: bool = True) -> list[str]:
    """A table row of a paired comparison; a verdict outside the claim's is shown in parentheses."""
    return [
        label,
        str(ps.n),
        _iqr((ps.q1_b, ps.median_b, ps.q3_b)),
        _iqr((ps.q1_a, ps.median_a, ps.q3_a)),
        _f(ps.median_diff),
        _f(ps.win_rate),
        _p(ps.wilcoxon_p),
        v.md() if counted else f"({v.label})",
    ]


def _others_table(data: ExperimentData, base: str) -> str:
    rows = []
    for sc in data.scenarios:
        for meth in data.methods:
            if meth == base:
                continue
            for m in data.particles:
                if not (data.group(sc, meth, m) and data.group(sc, base, m)):
                    continue
                ps = paired_stats(
                    data.by_seed(sc, meth, m, "rmse_position_m"), data.by_seed(sc, base, m, "rmse_position_m")
                )
                row = _paired_row(f"{sc}, {meth} vs {base}, M = {m}", ps, comparison_verdict(ps), counted=False)
                rows.append(row)
    if not rows:
        return "No other comparisons.\n"
    head = ["", "pairs", f"{base} median [IQR]", "method median [IQR]", "median diff", "win rate", "Wilcoxon p"]
    return _table([*head, "verdict"], rows)


def claim_b(data: ExperimentData, sc: str, prop: str | None, base: str, fig: Figures) -> ClaimResult:
    checks: list[tuple[str, Verdict]] = []
    rows = []
    heads: list[str] = []
    lo_m, hi_m = (data.particles[0], data.particles[-1]) if data.particles else (None, None)
    if lo_m is not None and lo_m != hi_m:
        for meth in [prop, *(x for x in data.methods if x != prop)]:
            if meth is None or not (data.group(sc, meth, lo_m) and data.group(sc, meth, hi_m)):
                continue
            a = data.by_seed(sc, meth, lo_m, "rmse_position_m")
            b = data.by_seed(sc, meth, hi_m, "rmse_position_m")
            seeds = [s for s in a if s in b and a[s] and b[s]]
            lr = [math.log(a[s] / b[s]) for s in seeds]
            v, med, ci, p = equivalence_verdict(lr)
            if meth in (prop, base):
                heads.append(
                    f"{meth}: ratio {_f(med)} (CI {_f(ci[0])}-{_f(ci[1])})"
                    if math.isfinite(med)
                    else f"{meth}: {v.reason}"
                )
            if meth == prop:
                checks.append((f"{prop}: RMSE with {lo_m} particles within ±25 % of that with {hi_m}", v))
            rows.append(
                [
                    meth,
                    str(len(lr)),
                    _iqr(quartiles(a.values())),
                    _iqr(quartiles(b.values())),
                    _f(med),
                    f"{_f(ci[0])}-{_f(ci[1])}",
                    _p(p),
                    v.md() if meth == prop else f"({v.label})",
                ]
            )
    head = ["method", "pairs", f"RMSE M = {lo_m}", f"RMSE M = {hi_m}", "median ratio", "95 % CI", "Wilcoxon p"]
    body = [
        f"Scenario `{sc}`: the paired ratio RMSE(M = {lo_m}) / RMSE(M = {hi_m}) per seed. The paper says the "
        f"proposed method's accuracy does not depend on the particle count while FastSLAM's does; the other "
        f"methods' rows (verdicts in parentheses) are for comparison only.\n"
        if rows
        else "",
        _table([*head, "verdict"], rows) if rows else "\nNeeds runs with two particle counts.\n",
        claim_smoother_table(data, sc, [(r[0], m) for r in rows for m in (lo_m, hi_m)]),
        "\n" + _checks_md(checks),
        _img(fig.rmse_vs_particles(), "RMSE against particle count"),
    ]
    headline = "; ".join(heads) or "needs two particle counts"
    return ClaimResult(
        "b",
        f"(b) the accuracy of {prop} hardly depends on the particle count",
        combine(checks),
        checks,
        "".join(body),
        headline,
    )


def claim_c(data: ExperimentData, prop: str | None, base: str, fig: Figures) -> ClaimResult:
    sc = "paper-lownoise"
    m = _pick_particles(data, 5, sc, [prop, base])
    checks: list[tuple[str, Verdict]] = []
    body: list[str] = []
    headline = "no runs"
    if m is not None and prop is not None:
        rows = []
        rates = {}
        for meth in data.methods:
            g = data.group(sc, meth, m)
            if not g:
                continue
            div = [bool(r["diverged"]) for r in g]
            rates[meth] = (sum(div), len(div))
            rows.append(
                [
                    meth,
                    str(len(g)),
                    f"{sum(div)} ({sum(div) / len(div):.0%})",
                    _iqr(quartiles(r["rmse_position_m"] for r in g)),
                    _iqr(quartiles(r["final_position_error_m"] for r in g)),
                    _iqr(quartiles(r["aligned_rmse_position_m"] for r in g)),
                ]
            )
        kb, nb = rates[base]
        kp, np_ = rates[prop]
        checks.append(
            (
                f"{base} with M = {m} diverges (rate ≥ {DIVERGES_RATE:.0%})",
                threshold_verdict(nb, kb / nb >= DIVERGES_RATE, f"{kb} of {nb} runs diverged"),
            )
        )
        checks.append(
            (
                f"{prop} with M = {m} is robust (rate ≤ {ROBUST_RATE:.0%})",
                threshold_verdict(np_, kp / np_ <= ROBUST_RATE, f"{kp} of {np_} runs diverged"),
            )
        )
        ps = paired_stats(data.by_seed(sc, prop, m, "rmse_position_m"), data.by_seed(sc, base, m, "rmse_position_m"))
        checks.append((f"{prop} has a lower RMSE than {base}", comparison_verdict(ps)))
        dp = data.by_seed(sc, prop, m, "diverged")
        db = data.by_seed(sc, base, m, "diverged")
        seeds = sorted(s for s in dp if s in db)
        mc = exact_mcnemar_p([bool(dp[s]) for s in seeds], [bool(db[s]) for s in seeds])
        body = [
            f"Scenario `{sc}` (σr = 0.01 m, σθ = 0.1°), M = {m}; a run diverged when its final position error "
            f"exceeds {_f(data.bound, 1)} m.\n",
            _table(
                ["method", "runs", "diverged", "RMSE (m) median [IQR]", "final error (m)", "aligned RMSE (m)"], rows
            ),
            f"\nPaired: {prop} against {base} on RMSE over {ps.n} seeds: median difference {_f(ps.median_diff)} m, "
            f"win rate {_f(ps.win_rate)}, Wilcoxon p = {_p(ps.wilcoxon_p)}; divergence, exact McNemar "
            f"p = {_p(mc)}.\n",
            claim_smoother_table(data, sc, [(r[0], m) for r in rows]),
            "\n" + _checks_md(checks),
            _img(fig.paths(sc, m), f"paths {sc}"),
            _img(fig.pose_error(sc, m), f"pose error {sc}"),
        ]
        headline = f"diverged: {base} {kb}/{nb}, {prop} {kp}/{np_}; RMSE p = {_p(ps.wilcoxon_p)}"
    title = f"(c) with low measurement noise {base} with 5 particles diverges while {prop} stays robust"
    return ClaimResult("c", title, combine(checks), checks, "".join(body) or f"No runs of `{sc}`.\n", headline)


def claim_d(data: ExperimentData, prop: str | None, base: str, fig: Figures) -> ClaimResult:
    sc = "paper-wrong-r"
    checks: list[tuple[str, Verdict]] = []
    rows = []
    comp = []
    heads = []
    for m in data.particles:
        for meth in data.methods:
            g = data.group(sc, meth, m)
            if not g:
                continue
            er = [abs(r["r_final_rel_err_range"]) for r in g if r["r_final_rel_err_range"] is not None]
            eb = [abs(r["r_final_rel_err_bearing"]) for r in g if r["r_final_rel_err_bearing"] is not None]
            rows.append(
                [
                    f"{meth}, M = {m}",
                    str(len(g)),
                    _iqr(quartiles(r["r_final_sigma_range_m"] for r in g), 3),
                    _iqr(quartiles(r["r_final_sigma_bearing_deg"] for r in g), 3),
                    _f(float(np.median(er)) if er else None),
                    _f(float(np.median(eb)) if eb else None),
                    _iqr(quartiles(r["rmse_position_m"] for r in g)),
                ]
            )
            if meth == prop:
                ok = bool(er and eb and np.median(er) <= R_TOLERANCE and np.median(eb) <= R_TOLERANCE)
                text = f"median final error {_f(np.median(er) if er else None)} (range), {_f(np.median(eb) if eb else None)} (bearing)"
                checks.append(
                    (f"M = {m}: {prop} drives R to the truth", threshold_verdict(min(len(er), len(eb)), ok, text))
                )
                heads.append(
                    f"M = {m}: R error {_f(np.median(er) if er else None)}/{_f(np.median(eb) if eb else None)}"
                )
        pairs = [(prop, base, True)]
        if "pso" in data.methods and prop is not None and data.variant_of.get(prop) == "nf-pso":
            pairs.append((prop, "pso", True))
        if "anfis" in data.methods:
            pairs.append(("anfis", base, False))
        for a, b, counted in pairs:
            if a is None or not (data.group(sc, a, m) and data.group(sc, b, m)):
                continue
            ps = paired_stats(data.by_seed(sc, a, m, "rmse_position_m"), data.by_seed(sc, b, m, "rmse_position_m"))
            v = comparison_verdict(ps)
            if counted:
                checks.append((f"M = {m}: {a} (adapted R) has a lower RMSE than {b} (static R)", v))
                heads.append(f"M = {m}: RMSE {_f(ps.median_a)} vs {_f(ps.median_b)} m, p = {_p(ps.wilcoxon_p)}")
            comp.append(_paired_row(f"{a} vs {b}, M = {m}", ps, v, counted=counted))
    control = _true_r_control(data, sc)
    c = data.scenario_config(sc).get("scenario", {})
    body = [
        f"Scenario `{sc}`: the truth is σr = {_f(c.get('sigma_r'))} m, σθ = {_f(c.get('sigma_b_deg'))}°, every "
        f"filter starts from σr = {_f(c.get('filter_sigma_r'))} m, σθ = {_f(c.get('filter_sigma_b_deg'))}°; "
        f"static-R methods keep it. R error = |σ̂/σ − 1| of the final R.\n",
        _table(["", "runs", "final σr (m)", "final σθ (deg)", "median R error r", "median R error θ", "RMSE (m)"], rows)
        if rows
        else "No runs.\n",
        "\nAccuracy with adapted against static R (paired by seed; rows in parentheses are not part of the "
        "verdict):\n\n"
        + _table(
            ["", "pairs", "B median [IQR]", "A median [IQR]", "median diff", "win rate", "Wilcoxon p", "verdict"], comp
        )
        if comp
        else "",
        claim_smoother_table(data, sc, [(x, m) for m in data.particles for x in data.methods]),
        "\n" + _checks_md(checks),
        control,
        _img(fig.r_sigma(sc), f"R over time {sc}"),
    ]
    for m in data.particles:
        body.append(_img(fig.paths(sc, m), f"paths {sc} M={m}"))
        body.append(_img(fig.pose_error(sc, m), f"pose error {sc} M={m}"))
    title = f"(d) with a wrong R the ANFIS drives R to the truth and {prop} beats static R"
    return ClaimResult("d", title, combine(checks), checks, "".join(body), "; ".join(heads) or "no runs")


FILTER_R_FIELDS = ("name", "description", "filter_sigma_r", "filter_sigma_b_deg")
"""Scenario fields that do not change the simulator: two scenarios equal in all others see the same noise."""


def true_r_twin(data: ExperimentData, sc: str) -> str | None:
    """A scenario of the experiment with the simulator of ``sc`` whose filter starts at the true R, if any."""
    ref = {k: v for k, v in data.scenario_config(sc).get("scenario", {}).items() if k not in FILTER_R_FIELDS}
    if not ref:
        return None
    for other in data.scenarios:
        c = data.scenario_config(other).get("scenario", {})
        same_sim = {k: v for k, v in c.items() if k not in FILTER_R_FIELDS} == ref
        if other != sc and same_sim and c.get("filter_sigma_r") is None and c.get("filter_sigma_b_deg") is None:
            return other
    return None


def _true_r_control(data: ExperimentData, sc: str) -> str:
    """What reaching the truth is worth: each static-R method with the true R against the wrong one, by seed.

    The twin scenario has the same simulator, so seed for seed it is the same run with only the filter's
    R changed. Not part of the verdict: it says whether the claim can hold at all, since an adaptation
    that reaches the truth ends where the true-R filter starts.
    """
    twin = true_r_twin(data, sc)
    if twin is None:
        return ""
    rows = []
    for m in data.particles:
        for meth in data.methods:
            if VARIANTS.get(data.variant_of.get(meth, ""), {}).get("adapt_r") != "static":
                continue
            a, b = data.by_seed(twin, meth, m, "rmse_position_m"), data.by_seed(sc, meth, m, "rmse_position_m")
            if a and b:
                ps = paired_stats(a, b)
                rows.append(_paired_row(f"{meth}, M = {m}", ps, comparison_verdict(ps), counted=False))
    if not rows:
        return ""
    return (
        f"\nControl: the static-R methods with the true R from the start (scenario `{twin}`: the same simulator, "
        f"so the same noise seed for seed) against the wrong R they keep in `{sc}`. An adaptation that reaches "
        "the truth ends where the true-R filter starts, so the claim needs the true R to be the better one to "
        "have ('confirmed' in this table).\n\n"
        + _table(
            [
                "",
                "pairs",
                "wrong R median [IQR]",
                "true R median [IQR]",
                "median diff",
                "win rate",
                "Wilcoxon p",
                "verdict",
            ],
            rows,
        )
    )


def _consistency(r: dict[str, Any]) -> float | None:
    """Distance of a run's mean NEES from the ideal 3, in decades: |log10(NEES / 3)|."""
    v = r["nees_pose_mean"]
    return None if v is None or v <= 0 else abs(math.log10(v / 3.0))


def claim_e(
    data: ExperimentData, sc: str, prop: str | None, base: str, fig: Figures, summary: list[dict[str, Any]]
) -> ClaimResult:
    checks: list[tuple[str, Verdict]] = []
    rows = []
    groups = {(g["scenario"], g["method"], g["particles"]): g for g in summary}
    for s in data.scenarios:
        for m in data.particles:
            if prop is None or not (data.group(s, prop, m) and data.group(s, base, m)):
                continue
            ps = paired_stats(data.by_seed(s, prop, m, _consistency), data.by_seed(s, base, m, _consistency))
            v = comparison_verdict(ps)
            if s == sc:
                checks.append((f"{sc}, M = {m}: {prop}'s NEES is closer to 3 than {base}'s", v))
            gp, gb = groups.get((s, prop, m), {}), groups.get((s, base, m), {})
            rows.append(
                [
                    f"{s}, M = {m}",
                    str(ps.n),
                    _iqr(quartiles(r["nees_pose_mean"] for r in data.group(s, base, m)), 1),
                    _iqr(quartiles(r["nees_pose_mean"] for r in data.group(s, prop, m)), 1),
                    _f(ps.win_rate),
                    _p(ps.wilcoxon_p),
                    f"{_f(gb.get('anees_outside_band_fraction'))} / {_f(gp.get('anees_outside_band_fraction'))}",
                    v.md() if s == sc else f"({v.label})",
                ]
            )
    body = [
        f"Consistency of a run: the distance of its mean pose NEES from 3 (the χ²₃ mean), |log10(NEES/3)|, "
        f"paired by seed; the verdict uses scenario `{sc}`, the other rows are for comparison. 'Outside band' is "
        f"the share of scans where the ANEES over the runs lies outside its 95 % χ² band ({base} / {prop}).\n",
        _table(
            [
                "",
                "pairs",
                f"{base} mean NEES median [IQR]",
                f"{prop} mean NEES median [IQR]",
                "win rate",
                "Wilcoxon p",
                "outside band",
                "verdict",
            ],
            rows,
        )
        if rows
        else "No paired runs.\n",
        claim_smoother_table(data, sc, [(x, m) for x in (base, prop) for m in data.particles]),
        "\n" + _checks_md(checks),
        _img(fig.anees(sc), f"ANEES {sc}"),
    ]
    headline = "; ".join(f"{r[0]}: NEES {r[3]} vs {r[2]}" for r in rows if r[0].startswith(f"{sc},"))
    return ClaimResult("e", f"(e) {prop} is more consistent (NEES)", combine(checks), checks, "".join(body), headline)


# ---------------------------------------------------------------------------------------------
# The report


@dataclass
class Report:
    """A rendered report: its path, the claims with their verdicts, and the figures written."""

    path: Path
    claims: list[ClaimResult]
    figures: list[Path]


def render_report(
    out: str | Path, proposed: str | None = None, baseline: str = "fastslam1", main_scenario: str = "paper"
) -> Path:
    """Write DIR/report.md, DIR/figures/*.png and DIR/groups.csv; return the report's path.

    See :func:`build_report` for the arguments.
    """
    return build_report(out, proposed, baseline, main_scenario).path


def build_report(
    out: str | Path, proposed: str | None = None, baseline: str = "fastslam1", main_scenario: str = "paper"
) -> Report:
    """Write the report, figures and group table of an experiment folder; return what was written.

    ``proposed``: the method the claims are about (default nf-pso, or the first NF-PSO method with
    another weighting); ``baseline``: FastSLAM 1.0; ``main_scenario``: where claims (a), (b) and (e)
    are tested (the paper's main setting; the first scenario present if it is absent).
    """
    out = Path(out)
    if not (out / "runs").is_dir():
        raise FileNotFoundError(f"{out} holds no experiment (no runs/ folder): run 'swarmslam experiment' first")
    data = ExperimentData(out)
    if not data.rows:
        raise ValueError(f"{out}: no stored runs")
    if proposed is None:
        cands = [m for m in data.methods if data.variant_of.get(m) == "nf-pso"]
        proposed = "nf-pso" if "nf-pso" in cands else (cands[0] if cands else None)
    elif proposed not in data.methods:
        raise ValueError(f"no runs of the proposed method {proposed!r}: have {', '.join(data.methods)}")
    if baseline not in data.methods:
        raise ValueError(f"no runs of the baseline {baseline!r}: have {', '.join(data.methods)}")
    sc = main_scenario if main_scenario in data.scenarios else data.scenarios[0]
    fig_dir = out / FIGURES_DIR
    fig_dir.mkdir(exist_ok=True)
    for old in fig_dir.glob("*.png"):
        old.unlink()
    fig = Figures(data, fig_dir)
    groups = group_summary(data)
    write_groups_csv(out / GROUPS_CSV, groups)
    claims = [
        claim_a(data, sc, proposed, baseline, fig),
        claim_b(data, sc, proposed, baseline, fig),
        claim_c(data, proposed, baseline, fig),
        claim_d(data, proposed, baseline, fig),
        claim_e(data, sc, proposed, baseline, fig, groups),
    ]
    parts = [_header(data, out, sc, proposed, baseline)]
    parts.append("## Verdicts\n\n")
    parts.append(_table(["claim", "verdict", "numbers"], [(c.title, c.verdict.md(), c.headline) for c in claims]))
    parts.append(f"\n**Verdict rule.** {VERDICT_RULE}\n\n")
    parts.append(smoother_section(data))
    for c in claims:
        parts.append(f"## Claim {c.title}\n\nVerdict: {c.verdict.md()} ({c.verdict.reason}).\n\n{c.body}\n")
    parts.append(worlds_section(data, baseline, fig, prop=proposed))
    parts.append(_overview(data, groups))
    parts.append(_figures_by_scenario(data, fig))
    parts.append(_failures(data))
    path = out / REPORT_NAME
    path.write_text("".join(parts))
    return Report(path, claims, [out / f for f in fig.done.values() if f is not None])


def _header(data: ExperimentData, out: Path, sc: str, prop: str | None, base: str) -> str:
    meta = data.meta
    inv = meta.get("invocations", [])
    seeds = sorted({r["seed"] for r in data.rows})
    done = [i for i in inv if i.get("finished", True)]  # logged before 'finished' existed: only at the end
    unfinished = len(inv) - len(done)
    wall = sum(i.get("wall_s", 0.0) for i in done)
    run_wall = sum(r["wall_s"] or 0.0 for r in data.rows)
    run_cpu = sum(r["cpu_s"] or 0.0 for r in data.rows)
    revisions = data.revisions()
    lines = [
        f"# Monte Carlo experiment `{out.name}`\n\n",
        "Reproduces the claims of Havangi, Teshnehlab and Nekoui, *A Neuro-Fuzzy Multi Swarm FastSLAM "
        "Framework*, section 4. Generated by `swarmslam report`; the data are in `results.parquet` / "
        "`results.csv` (one row per run) and `groups.csv` (one row per configuration).\n\n",
        "## Setup\n\n",
        f"- World: `{world_label(meta.get('world', '?'))}`"
        + (f" ({meta['world_note']})" if meta.get("world_note") else "")
        + (f"; {meta['loops']} loop(s) instead of the scenarios' own" if meta.get("loops") else "")
        + "\n",
        f"- Runs: {len(data.rows)} stored, {len(data.ok)} finished, {len(data.failed)} failed; seeds "
        f"{seeds[0]}-{seeds[-1]} ({len(seeds)} per configuration at most); particles "
        f"{', '.join(map(str, data.particles))}; methods {', '.join(data.methods)}; proposed method "
        f"`{prop}`, baseline `{base}`; claims (a), (b), (e) tested on `{sc}`.\n",
        f"- Wall time: {wall:.0f} s over {len(done)} finished invocation(s) "
        f"({', '.join(str(i.get('workers')) for i in done)} workers; load average at the end "
        f"{', '.join(_f((i.get('load_average') or [math.nan])[0], 1) for i in done)} on "
        f"{inv[-1].get('cpu_count') if inv else '?'} cores)"
        + (f", and {unfinished} interrupted one(s) whose time is not known" if unfinished else "")
        + f"; the runs' own wall times add up to {run_wall:.0f} s (median "
        f"{_f(quartiles(r['wall_s'] for r in data.ok)[1], 1)} s per run), their CPU times to {run_cpu:.0f} s "
        f"(median {_f(quartiles(r['cpu_s'] for r in data.ok if r['cpu_s'] is not None)[1], 1)} s).\n",
        f"- Source revision(s) of the runs: {revisions}; of the invocations: "
        f"{', '.join(sorted({i.get('git_revision', '?') for i in inv})) or 'none logged'}.\n",
        f"- A run *diverged* when its final position error exceeds {_f(data.bound, 1)} m.\n",
        "- Errors are those of the weighted particle mean; RMSE is over all control steps of a run; paired "
        "comparisons use the same seed (the simulator's noise depends on the seed alone). 2σ bounds are per "
        "axis (√Pxx, √Pyy, √Pθθ of the pose covariance) in the single-run figures, and the radial "
        "2√(Pxx + Pyy) in the over-runs figures. Aligned errors: the estimated map is moved onto the true one "
        "by the best 2-D rotation and translation (Umeyama/Horn, no scale) and the path with it.\n",
        "\nScenarios:\n\n",
        _scenario_table(data),
        "\n",
    ]
    return "".join(lines)


def _scenario_table(data: ExperimentData) -> str:
    rows = []
    for sc in data.scenarios:
        c = data.scenario_config(sc).get("scenario", {})
        fr = c.get("filter_sigma_r")
        fb = c.get("filter_sigma_b_deg")
        rows.append(
            [
                f"`{sc}`",
                _f(c.get("max_range"), 0),
                _f(c.get("sigma_r")),
                _f(c.get("sigma_b_deg")),
                "truth"
                if fr is None and fb is None
                else f"{_f(fr if fr is not None else c.get('sigma_r'))} m, "
                f"{_f(fb if fb is not None else c.get('sigma_b_deg'))}°",
                _f(c.get("sigma_v")),
                _f(c.get("sigma_steer_deg")),
                str(c.get("loops", "?")),
            ]
        )
    return _table(
        ["scenario", "range (m)", "σr (m)", "σθ (deg)", "filter's initial R", "σv", "σγ (deg)", "loops"], rows
    )


# ---------------------------------------------------------------------------------------------
# Many worlds: per-world and pooled verdicts, pairs by (world, seed)

WORLD_FEATURE_LABELS = (
    ("landmarks_in_view_mean", "landmarks in view per scan"),
    ("loop_length_m", "loop length (m)"),
    ("revisit_interval_s", "revisit interval (s)"),
)
WORLDS_RULE = (
    "Pairs are (world, seed); per pair the ratio RMSE(method) / RMSE(baseline), per world the median over "
    "its seeds. The pooled verdict takes the world as the unit: **confirmed** (the method is better across "
    f"worlds) when the Wilcoxon signed-rank test of the world medians gives p < {ALPHA} and the hierarchical "
    "bootstrap 95 % interval of their geometric mean (worlds, then seeds within each, resampled) lies below 1; "
    f"**not confirmed** when the same holds the other way, or when p ≥ {ALPHA} over at least {POWER_PAIRS} "
    f"worlds; **inconclusive** otherwise (also with fewer than {MIN_PAIRS} worlds). Per world, the seeds are "
    "judged by the comparison rule above. The stratified signed-rank test (worlds as strata) asks whether there "
    "is an effect within these worlds; the naive test of all pairs, which ignores the grouping, is shown for "
    "comparison only."
)


def grouped_verdict(g: Any) -> Verdict:
    """The pooled verdict over worlds of a :class:`~swarmslam.common.studies.grouped.GroupedStats`."""
    if g.worlds < MIN_PAIRS:
        return Verdict("inconclusive", f"{g.worlds} worlds (< {MIN_PAIRS})")
    lo, hi = g.ci
    if g.across_p < ALPHA and hi < 1:
        return Verdict("confirmed", f"better in {g.worlds_won:g} of {g.worlds} worlds, p = {_p(g.across_p)}")
    if g.across_p < ALPHA and lo > 1:
        return Verdict("not confirmed", f"worse: better in {g.worlds_won:g} of {g.worlds} worlds, p = {_p(g.across_p)}")
    if g.worlds >= POWER_PAIRS:
        return Verdict("not confirmed", f"no significant difference over {g.worlds} worlds (p = {_p(g.across_p)})")
    return Verdict("inconclusive", f"no significant difference over {g.worlds} worlds (p = {_p(g.across_p)})")


def grouped_equivalence_verdict(g: Any) -> Verdict:
    """Over worlds, does the metric hardly change (claim (b))? The equivalence rule of
    :func:`equivalence_verdict` with the world as the unit: the hierarchical bootstrap interval of the
    geometric mean of the world medians against ±25 %, the Wilcoxon test of the world medians."""
    if g.worlds < MIN_PAIRS:
        return Verdict("inconclusive", f"{g.worlds} worlds (< {MIN_PAIRS})")
    lo, hi = g.ci
    bound = EQUIVALENCE_RATIO
    ci = f"{_f(lo)}-{_f(hi)}"
    if 1 / bound <= lo and hi <= bound:
        return Verdict("confirmed", f"the 95 % interval of the ratio over worlds, {ci}, is within ±25 %")
    if lo > bound or hi < 1 / bound or (g.across_p < ALPHA and not 1 / bound <= g.gain <= bound):
        return Verdict("not confirmed", f"ratio {_f(g.gain)} over worlds (95 % CI {ci}, p = {_p(g.across_p)})")
    return Verdict("inconclusive", f"ratio {_f(g.gain)} over worlds, 95 % CI {ci} too wide to tell")


def particle_count_over_worlds(data: ExperimentData, metric: str = "rmse_position_m") -> str:
    """Claim (b) over worlds: per method, RMSE(fewest particles) / RMSE(most) paired by (world, seed)."""
    from swarmslam.common.studies.grouped import feature_correlations, grouped_comparison, pair_by_world

    if len(data.particles) < 2:
        return ""
    lo_m, hi_m = data.particles[0], data.particles[-1]
    rows, corr_rows = [], []
    for sc in data.scenarios:
        for meth in data.methods:
            a, b = data.group(sc, meth, lo_m), data.group(sc, meth, hi_m)
            pairs = pair_by_world(a, b, metric) if a and b else {}
            if not pairs:
                continue
            g = grouped_comparison(pairs)
            v = grouped_equivalence_verdict(g)
            rows.append(
                [f"{meth}, scenario {sc}", v.md(), str(g.worlds), str(g.pairs), _f(g.gain),
                 f"{_f(g.ci[0])}-{_f(g.ci[1])}", f"{g.worlds_won:g}/{g.worlds}", _p(g.across_p), _p(g.within_p)]
            )  # fmt: skip
            corr = feature_correlations(
                g.world_median_ratio, _world_features(a + b), [k for k, _ in WORLD_FEATURE_LABELS]
            )
            corr_rows.append(
                [f"{meth}, {sc}", *(f"{_f(corr[k][0])} (p = {_p(corr[k][1])})" for k, _ in WORLD_FEATURE_LABELS)]
            )
    if not rows:
        return ""
    head = ["method", "verdict", "worlds", "pairs", f"ratio M = {lo_m} / M = {hi_m}", "95 % CI (hier. bootstrap)",
            f"worlds where M = {lo_m} is better", "across worlds: Wilcoxon p", "within worlds: stratified p"]  # fmt: skip
    return (
        f"### Particle count over worlds: claim (b)\n\nPer (world, seed) the ratio RMSE(M = {lo_m}) / RMSE(M = "
        f"{hi_m}) of one method, per world the median over its seeds. The claim is that the proposed method's "
        "accuracy hardly depends on the particle count: **confirmed** when the hierarchical bootstrap 95 % "
        "interval of the geometric mean of the world medians lies within ±25 % (0.8-1.25), **not confirmed** "
        "when it lies outside, or the Wilcoxon test of the world medians gives p < "
        f"{ALPHA} with the ratio outside; **inconclusive** otherwise.\n\n"
        + _table(head, rows)
        + "\nWhich world features go with the ratio (Spearman's ρ over worlds, of the log ratio):\n\n"
        + _table(["", *(label for _, label in WORLD_FEATURE_LABELS)], corr_rows)
    )


def consistency_over_worlds(data: ExperimentData, prop: str | None, base: str) -> str:
    """Claim (e) over worlds: |log10(NEES / 3)| of ``prop`` against ``base``, paired by (world, seed)."""
    from swarmslam.common.studies.grouped import grouped_comparison, pair_by_world

    if prop is None or prop == base:
        return ""
    rows = []
    for sc in data.scenarios:
        for m in data.particles:
            a, b = ([{**r, "consistency": _consistency(r)} for r in data.group(sc, meth, m)] for meth in (prop, base))
            pairs = pair_by_world(a, b, "consistency") if a and b else {}
            if not pairs:
                continue
            g = grouped_comparison(pairs)
            rows.append(
                [f"{sc}, M = {m}", grouped_verdict(g).md(), f"{g.worlds_won:g}/{g.worlds}", f"{g.pairs_won:g}/{g.pairs}",
                 _f(g.gain), f"{_f(g.ci[0])}-{_f(g.ci[1])}", _p(g.across_p), _p(g.within_p)]
            )  # fmt: skip
    if not rows:
        return ""
    head = ["", "pooled verdict", "worlds won", "pairs won", "ratio of distances", "95 % CI (hier. bootstrap)",
            "across worlds: Wilcoxon p", "within worlds: stratified p"]  # fmt: skip
    return (
        f"### Consistency over worlds: claim (e)\n\nPer (world, seed) the ratio of the two runs' distances of "
        f"the mean pose NEES from 3, |log10(NEES / 3)|, {prop} over {base} (below 1: {prop} is the more "
        "consistent), judged by the pooled rule above.\n\n" + _table(head, rows)
    )


def _by_world(rows: Iterable[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Runs grouped by their world, in the order given."""
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(r["world"], []).append(r)
    return out


def claims_cd_per_world(data: ExperimentData, prop: str | None, base: str) -> str:
    """Claims (c) and (d) world by world: where FastSLAM diverges and the proposed method does not
    (scenario paper-lownoise, 5 particles), and where the proposed method's R ends near the truth
    (paper-wrong-r); the thresholds of the claims' own checks, applied per world."""
    if prop is None:
        return ""
    info = _world_info(data)
    parts = []
    m = _pick_particles(data, 5, "paper-lownoise", [prop, base])
    if m is not None:
        rows, holds = [], 0
        runs = {meth: _by_world(data.group("paper-lownoise", meth, m)) for meth in (base, prop)}
        for w in data.worlds:
            k = {
                meth: (sum(bool(r["diverged"]) for r in g), len(g))
                for meth, g in ((x, runs[x].get(w, [])) for x in runs)
            }
            (kb, nb), (kp, np_) = k[base], k[prop]
            if not (nb and np_):
                continue
            ok = kb / nb >= DIVERGES_RATE and kp / np_ <= ROBUST_RATE
            holds += ok
            rows.append([info[w]["name"], f"{kb}/{nb}", f"{kp}/{np_}", "yes" if ok else "no"])
        if rows:
            parts.append(
                f"### Claim (c) per world\n\nScenario `paper-lownoise`, M = {m}: runs whose final position error "
                f"exceeds {_f(data.bound, 1)} m. The claim holds in a world when {base} diverges in at least "
                f"{DIVERGES_RATE:.0%} of its runs and {prop} in at most {ROBUST_RATE:.0%}: in {holds} of "
                f"{len(rows)} worlds.\n\n"
                + _table(["world", f"{base} diverged", f"{prop} diverged", "claim holds"], rows)
            )
    rows, near = [], 0
    wrong_r = {mm: _by_world(data.group("paper-wrong-r", prop, mm)) for mm in data.particles}
    for w in data.worlds:
        for mm in data.particles:
            g = wrong_r[mm].get(w, [])
            er = [abs(r["r_final_rel_err_range"]) for r in g if r.get("r_final_rel_err_range") is not None]
            eb = [abs(r["r_final_rel_err_bearing"]) for r in g if r.get("r_final_rel_err_bearing") is not None]
            if not (er and eb):
                continue
            mr, mb = float(np.median(er)), float(np.median(eb))
            ok = mr <= R_TOLERANCE and mb <= R_TOLERANCE
            near += ok
            rows.append([info[w]["name"], str(mm), str(len(g)), _f(mr), _f(mb), "yes" if ok else "no"])
    if rows:
        parts.append(
            f"\n### Claim (d) per world: does R reach the truth?\n\nScenario `paper-wrong-r`, {prop}: the median "
            f"over seeds of the final |σ̂ / σ - 1| of range and bearing. Within {R_TOLERANCE:.0%} for both in "
            f"{near} of {len(rows)} (world, particle count) cells. Whether it then beats the static R is the "
            f"comparison of {prop} against {base} in scenario `paper-wrong-r` above.\n\n"
            + _table(["world", "M", "runs", "range error", "bearing error", f"within {R_TOLERANCE:.0%}"], rows)
        )
    return "\n".join(parts) + ("\n" if parts else "")


def _world_info(data: ExperimentData) -> dict[str, dict[str, Any]]:
    """Per world id: its name, and its shape and parameters where DIR/worlds/ holds its file."""
    import json

    names = {r["world"]: r.get("world_name") or world_label(r["world"]) for r in data.rows}
    info: dict[str, dict[str, Any]] = {w: {"name": n} for w, n in names.items()}
    by_name = {n: w for w, n in names.items()}
    for path in sorted((data.out / "worlds").glob("*.json")):
        w = by_name.get(path.stem)
        if w is not None:
            d = json.loads(path.read_text())
            info[w].update(shape=d.get("shape", "?"), parameters=d.get("parameters", {}))
    return info


def _world_features(rows: Iterable[dict[str, Any]]) -> dict[str, dict[str, float | None]]:
    """Per world: the median over its runs of each world feature (the simulator's: equal per seed)."""
    out = {}
    for w, rs in _by_world(rows).items():
        vals = {k: [r[k] for r in rs if r.get(k) is not None] for k, _ in WORLD_FEATURE_LABELS}
        out[w] = {k: (float(np.median(v)) if v else None) for k, v in vals.items()}
    return out


def worlds_section(
    data: ExperimentData, base: str, fig: Figures, metric: str = "rmse_position_m", prop: str | None = None
) -> str:
    """Per-world and pooled verdicts of every method against ``base``, and claims (b) and (e) of ``prop``
    over worlds (empty for a single world)."""
    from swarmslam.common.studies.grouped import feature_correlations, grouped_comparison, pair_by_world

    if len(data.worlds) < 2 or base not in data.methods:
        return ""
    info = _world_info(data)
    parts = [
        f"## Many worlds\n\n{len(data.worlds)} worlds ({data.meta.get('world', '?')}). {WORLDS_RULE}\n\n",
    ]
    summary_rows = []
    for sc in data.scenarios:
        for m in data.particles:
            for meth in data.methods:
                if meth == base or not data.group(sc, meth, m) or not data.group(sc, base, m):
                    continue
                a, b = data.group(sc, meth, m), data.group(sc, base, m)
                pairs = pair_by_world(a, b, metric)
                if not pairs:
                    continue
                g = grouped_comparison(pairs)
                v = grouped_verdict(g)
                feats = _world_features(a + b)
                corr = feature_correlations(g.world_median_ratio, feats, [k for k, _ in WORLD_FEATURE_LABELS])
                title = f"{meth} against {base}, M = {m}, scenario {sc}"
                summary_rows.append(
                    [title, v.md(), f"{g.worlds_won:g}/{g.worlds}", f"{g.pairs_won:g}/{g.pairs}", _f(g.gain),
                     f"{_f(g.ci[0])}-{_f(g.ci[1])}", _p(g.across_p), _p(g.within_p), _p(g.naive_p)]
                )  # fmt: skip
                parts.append(f"### {title}\n\nPooled verdict: {v.md()} ({v.reason}).\n\n")
                parts.append(
                    _table(
                        [
                            "worlds won",
                            "pairs won",
                            "gain (geo. mean of world medians)",
                            "95 % CI (hier. bootstrap)",
                            "across worlds: Wilcoxon p",
                            "sign test p",
                            "within worlds: stratified p",
                            "naive p (all pairs)",
                        ],
                        [
                            [
                                f"{g.worlds_won:g}/{g.worlds}",
                                f"{g.pairs_won:g}/{g.pairs}",
                                _f(g.gain),
                                f"{_f(g.ci[0])}-{_f(g.ci[1])}",
                                _p(g.across_p),
                                _p(g.sign_p),
                                _p(g.within_p),
                                _p(g.naive_p),
                            ]
                        ],
                    )  # fmt: skip
                )
                body = []
                for w, ps in sorted(pairs.items(), key=lambda kv: info[kv[0]]["name"]):
                    per = paired_stats({s: x for s, x, _ in ps}, {s: y for s, _, y in ps})
                    f = feats.get(w, {})
                    body.append(
                        [info[w]["name"], info[w].get("shape", "?"), _f(f.get("loop_length_m"), 0),
                         _f(f.get("landmarks_in_view_mean")), _f(f.get("revisit_interval_s"), 0), str(per.n),
                         f"{per.win_rate * per.n:g}", _f(g.world_median_ratio[w]), _p(per.wilcoxon_p),
                         comparison_verdict(per).md()]
                    )  # fmt: skip
                parts.append("\nPer world (ratio = RMSE of the method / RMSE of the baseline, median over seeds):\n\n")
                parts.append(
                    _table(
                        [
                            "world",
                            "shape",
                            "loop (m)",
                            "in view",
                            "revisit (s)",
                            "pairs",
                            "won",
                            "median ratio",
                            "Wilcoxon p",
                            "verdict",
                        ],
                        body,
                    )  # fmt: skip
                )
                parts.append(
                    "\nWhich world features go with the gain (Spearman's ρ over worlds, of the log ratio):\n\n"
                )
                parts.append(
                    _table(
                        ["feature", "ρ", "p", "worlds"],
                        [[label, _f(corr[k][0]), _p(corr[k][1]), str(corr[k][2])] for k, label in WORLD_FEATURE_LABELS],
                    )
                )
                path = _world_gain_figure(
                    fig, f"worlds_gain_{sc}_{meth.replace('/', '-')}_m{m}.png", title, pairs, feats
                )
                parts.append(_img(path, f"paired gain against world features, {title}"))
    parts.append(particle_count_over_worlds(data, metric))
    parts.append(consistency_over_worlds(data, prop, base))
    parts.append(claims_cd_per_world(data, prop, base))
    if summary_rows:
        head = ["comparison", "pooled verdict", "worlds won", "pairs won", "gain", "95 % CI", "across p", "within p",
                "naive p"]  # fmt: skip
        parts.insert(1, "Summary:\n\n" + _table(head, summary_rows) + "\n")
    return "".join(parts)


def _world_gain_figure(
    fig: Figures,
    name: str,
    title: str,
    pairs: dict[Any, list[tuple[int, float, float]]],
    feats: dict[str, dict[str, float | None]],
) -> str | None:
    """The paired ratio per pair (dots) and per world (median, quartiles) against each world feature."""

    def draw() -> Figure:
        from matplotlib.ticker import FuncFormatter

        f = _figure(4.0 * len(WORLD_FEATURE_LABELS), 3.4)
        axes = f.subplots(1, len(WORLD_FEATURE_LABELS), sharey=True)
        for ax, (key, label) in zip(axes, WORLD_FEATURE_LABELS, strict=True):
            for w, ps in pairs.items():
                x = feats.get(w, {}).get(key)
                if x is None:
                    continue
                ratio = np.array([a / b for _, a, b in ps])
                q1, med, q3 = np.percentile(ratio, [25, 50, 75])
                ax.scatter(np.full(len(ratio), x), ratio, s=8, color="tab:gray", alpha=0.4, linewidths=0)
                ax.errorbar([x], [med], yerr=[[med - q1], [q3 - med]], fmt="o", color="tab:red", ms=5, capsize=3)
            ax.axhline(1.0, color="k", lw=0.8, ls="--")
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:g}"[-1] in "25" else ""))
            ax.set_xlabel(label)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("RMSE ratio, method / baseline")
        f.suptitle(f"{title}: per pair (grey) and per world (median, quartiles)", fontsize=10)
        return f

    return fig._once(name, draw)


SMOOTHER_LABELS = {"isam2": "iSAM2 online", "batch": "batch (smoothed)"}


def _smoother_ratios(data: ExperimentData, sc: str, meth: str, m: int) -> list[str]:
    """Per smoother variant: the median over paired seeds of ``meth``'s RMS position error over the
    smoother's (with the pair count), "–" without pairs."""
    own = data.by_seed(sc, meth, m, "rmse_position_m")
    cells = []
    for sm in data.smoother_methods:
        ref = data.by_seed(sc, sm, 0, "rmse_position_m")
        pairs = [(own[k], ref[k]) for k in own if k in ref and own[k] is not None and ref[k] is not None]
        r = [a / b for a, b in pairs if math.isfinite(a) and math.isfinite(b) and b > 0]
        cells.append(f"{_f(float(np.median(r)))} ({len(r)})" if r else "–")
    return cells


def claim_smoother_table(data: ExperimentData, sc: str, entries: Iterable[tuple[str | None, int]]) -> str:
    """A claim's methods in scenario ``sc`` beside the factor-graph smoother: the smoother's rows (iSAM2
    online, batch) and each (method, M) of ``entries`` with its RMS position error as a ratio to each,
    paired by seed; "" when the experiment has no smoother runs in ``sc``."""
    smoothers = [sm for sm in data.smoother_methods if data.group(sc, sm, 0)]
    if not smoothers:
        return ""
    labels = [SMOOTHER_LABELS.get(data.variant_of[sm], sm) for sm in data.smoother_methods]
    rows = []
    for sm in smoothers:
        g = data.group(sc, sm, 0)
        label = SMOOTHER_LABELS.get(data.variant_of[sm], sm)
        nees = quartiles(r["nees_pose_mean"] for r in g if r.get("nees_pose_mean") is not None)
        rows.append([label, "–", str(len(g)), _iqr(quartiles(r["rmse_position_m"] for r in g)), _f(nees[1], 1)])
        rows[-1] += ["–"] * len(labels)
    for meth, m in dict.fromkeys(entries):
        g = data.group(sc, meth, m) if meth is not None else []
        if not g:
            continue
        nees = quartiles(r["nees_pose_mean"] for r in g if r.get("nees_pose_mean") is not None)
        rows.append(
            [meth, str(m), str(len(g)), _iqr(quartiles(r["rmse_position_m"] for r in g)), _f(nees[1], 1)]
            + _smoother_ratios(data, sc, meth, m)
        )
    head = ["method", "M", "runs", "RMSE pos (m) median [IQR]", "mean NEES median", *(f"/ {lab}" for lab in labels)]
    return (
        f"\nAgainst the factor-graph smoother in `{sc}` (not part of the verdict): its rows, then each filter's RMS "
        "position error as a ratio to the smoother's online (iSAM2) and smoothed (batch) error, median over the "
        "paired seeds (pairs in parentheses; above 1: the filter is worse). A filter's error is over every control "
        "step, the smoother's at the scans; the smoother's NEES is its online estimate's.\n" + _table(head, rows)
    )


def smoother_section(data: ExperimentData) -> str:
    """The factor-graph smoother, one row per scenario and smoother variant, and every filter's RMS
    position error as a ratio to the smoother's, paired by seed; "" when the experiment has no smoother runs."""
    if not data.smoother_methods:
        return ""
    rows = []
    for sc in data.scenarios:
        for sm in data.smoother_methods:
            g = data.group(sc, sm, 0)
            if g:
                rmse = quartiles(r["rmse_position_m"] for r in g)
                maps = quartiles(r["map_rmse_m"] for r in g)
                label = SMOOTHER_LABELS.get(data.variant_of[sm], sm)
                rows.append([f"`{sc}`", label, str(len(g)), _iqr(rmse), _f(maps[1])])
    ratios = []
    for sc in data.scenarios:
        for meth in data.methods:
            for m in data.particles:
                if not data.group(sc, meth, m):
                    continue
                own = data.by_seed(sc, meth, m, "rmse_position_m")
                row = [f"`{sc}`", meth, str(m), _f(quartiles(own.values())[1])]
                ratios.append(row + _smoother_ratios(data, sc, meth, m))
    labels = [SMOOTHER_LABELS.get(data.variant_of[sm], sm) for sm in data.smoother_methods]
    return (
        "## Against the factor-graph smoother\n\nWhat a SLAM user would pick instead "
        "(docs/architecture.md, 'The smoother baseline'): iSAM2's online estimate, causal like a filter, and the "
        "batch Levenberg-Marquardt fit of the whole run, both scored at the scan times; its result does not "
        "depend on the particle count. RMS position error (m), median [IQR] over the seeds:\n\n"
        + _table(["scenario", "smoother", "runs", "RMSE pos (m)", "map RMSE (m)"], rows)
        + "Each filter's RMS position error (over every control step, its `rmse_position_m`) as a ratio to the "
        "smoother's, median over the paired seeds (pairs in parentheses; above 1: the filter is worse):\n\n"
        + _table(["scenario", "method", "M", "RMSE pos (m)", *(f"/ {lab}" for lab in labels)], ratios)
    )


def _overview(data: ExperimentData, groups: list[dict[str, Any]]) -> str:
    rows = []
    for g in groups:
        rows.append(
            [
                g["scenario"],
                g["method"],
                str(g["particles"]),
                f"{g['runs']}" + (f" (+{g['failed']} failed)" if g["failed"] else ""),
                _iqr((g["rmse_position_m_q1"], g["rmse_position_m_median"], g["rmse_position_m_q3"])),
                _f(g["rmse_heading_deg_median"]),
                _f(g["final_position_error_m_median"]),
                _f(g["map_rmse_m_median"]),
                _f(g["aligned_rmse_position_m_median"]),
                f"{g['diverged']} ({_f(g['divergence_rate'])})",
                _f(g.get("anees_median_over_scans"), 1),
                _f(g.get("anees_outside_band_fraction")),
                _f(g["wall_s_median"], 1),
            ]
        )
    head = [
        "scenario",
        "method",
        "M",
        "runs",
        "RMSE pos (m)",
        "RMSE head (deg)",
        "final err (m)",
        "map RMSE (m)",
        "aligned RMSE (m)",
        "diverged",
        "ANEES (median over scans)",
        "outside band",
        "wall (s)",
    ]
    return (
        "## All configurations\n\nMedians over the seeds (RMSE position with its quartiles); 'outside band' is the "
        "share of scans where the ANEES over the runs is outside its 95 % χ² band.\n\n" + _table(head, rows) + "\n"
    )


def _figures_by_scenario(data: ExperimentData, fig: Figures) -> str:
    parts = ["## Figures by scenario\n\n"]
    for sc in data.scenarios:
        parts.append(f"### {sc}\n\n")
        for m in data.particles:
            parts.append(_img(fig.paths(sc, m), f"paths {sc} M={m}"))
            parts.append(_img(fig.pose_error(sc, m), f"pose error {sc} M={m}"))
        parts.append(_img(fig.mc_error(sc), f"error over runs {sc}"))
        parts.append(_img(fig.anees(sc), f"ANEES {sc}"))
        parts.append(_img(fig.r_sigma(sc), f"R {sc}"))
        parts.append("\n")
    return "".join(parts)


def _failures(data: ExperimentData) -> str:
    if not data.failed:
        return "## Failed runs\n\nNone.\n"
    rows = [(f"`{r['key']}`", (r["error"] or "").replace("|", "\\|").replace("\n", " ")[:300]) for r in data.failed]
    return (
        f"## Failed runs\n\n{len(rows)} runs failed; they are left out of every table and figure above "
        f"(a rerun of the experiment retries them).\n\n" + _table(["run", "error"], rows)
    )
