"""Adaptive measurement covariance R from innovation statistics (paper §3.2): ANFIS and covmatch.

Both rules share one interface (``adapt_r``): built from ``(r0, cfg)``, they hold the sensor's one
diagonal R (range, bearing) and ``update(upd, w)`` once per scan with the EKF updates of the
re-observed landmarks. They differ only in how R follows the mismatch DOM = S - Ĉ (eq. 34):
``covmatch`` sets R̂ = Ĉ - mean G Σ Gᵀ (Mohamed & Schwarz 1999); ``anfis`` adds the output of an
ANFIS per diagonal element (eqs. 36-40), learning online (eqs. 41-44). Measurements of both, and
of the choices below, are in docs/results/r_adaptation.md.

Which innovations feed Ĉ (``FilterConfig.r_statistic``)
--------------------------------------------------------
``innovation`` is the paper's literal statistic: each re-observation gives the innovation
r = z - ẑ of every particle, pooled over particles with the particle weights w (posterior, as the
mapper receives them): c = Σ_m w_m r_m r_mᵀ, with theory S = Σ_m w_m G Σ_m Gᵀ + R (eq. 32). In a
linear-Gaussian, consistent filter the posterior-weighted pool has expectation exactly
G Σ Gᵀ + R, the particles' pose spread included. In SLAM the filter is not consistent: after a
loop closure every particle carries the same metres of drift relative to the landmark (the
particle spread is centimetres), the landmark is mature so its EKF barely moves, and the same
large innovation repeats scan after scan. Ĉ then absorbs the drift and R inflates.

``paired`` (the default) differences consecutive observations of the same landmark so that
everything slowly varying cancels. With ε = z - h(x, μ⁺) the posterior residual of the last
update (linearised: ε = R S⁻¹ r, computable from the update itself since G K = G Σ Gᵀ S⁻¹), the
next innovation against the same landmark estimate is r' = z' - h(x', μ⁺), and::

    d = r' - ε = v' - v + Hv (pose error increment over one scan) + (G' - G)(l - μ⁺)

The map error and the accumulated pose error cancel exactly to first order; what is left is the
noise of two scans plus one scan's motion noise (centimetres, ignored). So ½ d dᵀ has
expectation R whatever R the filter used: this holds for a wrong R too, because ε is formed with
the R of its own update. The pooling over particles uses the weights each side was formed with:
ε̄ = Σ w_m ε_m with the posterior weights of its scan, r̄' = Σ w'_m r'_m with the weights the
particles carried *before* the new scan's likelihood (the prior weights: uniform after a
resampling, else the previous posterior). Posterior weights on r̄' would let the particle
selection absorb part of v' and bias the bearing low. The node passes landmark ids, scan number and
prior weights through ``set_context``; without it, column k of every call is taken as the same
landmark and consecutive calls as consecutive scans (the single-landmark case of the tests).
Theory for this statistic: S = R (the (G' - G) term is neglected), so ``covmatch`` is R̂ = Ĉ.

The neglected term is not small when the particle's pose and its map disagree by metres (after a
divergence: the parallax of the wrong landmark position differs from the true one's by degrees per
scan), and it is then coherent over consecutive scans, like a constant error in the predicted
motion. ``cfg.r_pair_order`` = 2 (the default) therefore differences once more: with d and d' from
consecutive scans, e = d' - d = v'' - 2 v' + v and e eᵀ / 6 has expectation R, while a slowly
varying systematic d cancels; the price is a noisier sample (lag-1 correlation -2/3 against -1/2).
Finally a bearing near ±180° makes d wrap, and gross samples remain when the filter is lost: a
paired sample is dropped when an element exceeds ``cfg.r_gate`` times the window's robust scale,
median over median(χ²₁) (a sample over R is χ²₁ when the pairing holds). The default 15 is the χ²₁
99.99 % point. The paper's ``innovation`` statistic is left literal: no pairing, no gate.

Window, scaling and the ANFIS step
----------------------------------
Ĉ (eq. 33) is the mean of the last N = ``cfg.window`` samples, pooled over landmarks (one sample per
paired re-observation); S is R now plus the window's mean map part. R adapts only on scans that add
a sample and once the window holds ``cfg.r_min_samples``. N = 500 by default: the truth is
stationary, so a long window costs no tracking and keeps R steadier than a short one.

Per diagonal element the ANFIS sees x = (DOM, ΔDOM) / σ with σ = max(S, Ĉ): DOM/σ lies in [-1, 1]
whichever side is larger (so one set of MFs at 0, ±0.5, ±1 serves DOM and ΔDOM; ΔDOM/σ is small once
R has settled and the Z row of Table 1 then does the work), and the output is in the same units, ΔR
= σ · y. The error after the step, with Ĉ held, is e⁺ = (S + ΔR - Ĉ) / σ = x_0 + y; E = ½ e⁺² (eqs.
41-42) has ∂E/∂y = +e⁺ (ΔR raises S, so it raises e), and the ANFIS learns θ ← θ - η e⁺ ∂y/∂θ (eq.
43). Learning therefore pulls y toward -DOM/σ, the one-step covariance match; the initial Table 1
network closes ``cfg.anfis_gain`` = 0.2 of the mismatch per step, so R settles within about 10
updates of the window reaching ``r_min_samples``. With the default η = 0.01 the singletons barely
move over a run: the ANFIS acts as a rate-limited covariance match, and its final R equals
``covmatch``'s. R is kept at or above the floor ``cfg.r_floor_sigma``².
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common import state as saved
from swarmslam.common.config import FilterConfig
from swarmslam.common.models import inv2, wrap
from swarmslam.services.mapper.anfis import Anfis
from swarmslam.services.mapper.ekf import EkfUpdate

STATISTICS = ("paired", "innovation")
CHI2_1_MEDIAN = 0.454936  # median of χ²₁: window median / this = robust scale of a paired sample


class InnovationWindow:
    """The last N innovation samples pooled over landmarks, and the moments Ĉ and S (eqs. 32-35)."""

    def __init__(self, cfg: FilterConfig) -> None:
        if cfg.r_statistic not in STATISTICS:
            raise ValueError(f"unknown r_statistic {cfg.r_statistic!r}: use {' or '.join(STATISTICS)}")
        if cfg.window < 1 or cfg.r_min_samples < 1:
            raise ValueError("need window >= 1 and r_min_samples >= 1")
        if cfg.r_pair_order not in (1, 2):
            raise ValueError(f"r_pair_order must be 1 or 2, not {cfg.r_pair_order}")
        self.cfg = cfg
        n = int(cfg.window)
        self.c_win = np.zeros((n, 2))  # samples of the actual covariance, diagonal (eq. 33)
        self.h_win = np.zeros((n, 2))  # their theoretical map part, diagonal (0 for paired samples)
        self.count = 0
        # landmark id -> (scan, ε̄ of its last update, its last difference d or NaN)
        self.last: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
        self.calls = 0
        self.context: tuple[int, np.ndarray, np.ndarray] | None = None

    def set_context(self, scan: int, ids: np.ndarray, w_prior: np.ndarray) -> None:
        """Name the next update's scan number, landmark ids (K,) and prior particle weights (M,)."""
        self.context = (int(scan), np.asarray(ids, dtype=np.int64), np.asarray(w_prior, dtype=np.float64))

    @property
    def size(self) -> int:
        return min(self.count, len(self.c_win))

    def samples(self, upd: EkfUpdate, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """This scan's samples: actual (n, 2) and theoretical map part (n, 2), diagonals."""
        v = upd.innovation
        if self.cfg.r_statistic == "innovation":
            c = fm.weighted_sum(w, v * v)
            h = fm.weighted_sum(w, np.diagonal(upd.hph, axis1=-2, axis2=-1))
            return c, h
        k = v.shape[1]
        if self.context is None:
            scan, ids, w_prior = self.calls, np.arange(k, dtype=np.int64), w
        else:
            scan, ids, w_prior = self.context
            if len(ids) != k or len(w_prior) != len(w):
                raise ValueError(
                    f"context names {len(ids)} landmarks and {len(w_prior)} particles, the update has {k} and {len(w)}"
                )
        s_inv, _ = inv2(upd.s)
        eps = fm.matvec(fm.matmul(upd.s - upd.hph, s_inv), v)  # ε = R S⁻¹ r, posterior residual
        eps_bar = fm.weighted_sum(w, eps)
        r_bar = fm.weighted_sum(w_prior, v)
        out = []
        for j, lid in enumerate(ids.tolist()):
            prev = self.last.get(lid)
            d = np.full(2, np.nan)
            if prev is not None and scan - prev[0] <= self.cfg.r_pair_max_gap:
                d = r_bar[j] - prev[1]
                d[1] = wrap(d[1])
                if self.cfg.r_pair_order == 1:
                    out.append(0.5 * d * d)  # E = R
                elif not np.isnan(prev[2][0]):
                    e = d - prev[2]
                    e[1] = wrap(e[1])
                    out.append(e * e / 6.0)  # v' - 2 v + v'': E = R
            self.last[lid] = (scan, eps_bar[j].copy(), d)
        c = np.array(out).reshape(-1, 2)
        return c, np.zeros_like(c)

    def gate(self, c: np.ndarray) -> np.ndarray:
        """Which paired samples (n, 2) to keep: each element within ``cfg.r_gate`` robust scales."""
        if self.cfg.r_statistic != "paired" or self.cfg.r_gate <= 0 or self.size < self.cfg.r_min_samples:
            return np.ones(len(c), dtype=bool)
        scale = np.median(self.c_win[: self.size], axis=0) / CHI2_1_MEDIAN
        return np.all(c <= self.cfg.r_gate * scale, axis=1)

    def add(self, upd: EkfUpdate, w: np.ndarray) -> tuple[int, int]:
        """Add this scan's samples (the context, if any, is used up); return how many were added
        and how many the gate dropped."""
        c, h = self.samples(upd, np.asarray(w, dtype=np.float64))
        keep = self.gate(c)
        c, h = c[keep], h[keep]
        self.context = None
        self.calls += 1
        n = len(self.c_win)
        for ci, hi in zip(c, h, strict=True):
            self.c_win[self.count % n] = ci
            self.h_win[self.count % n] = hi
            self.count += 1
        return len(c), int(np.sum(~keep))

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        """Ĉ (eq. 33) and the mean map part of S over the window, diagonals (2,)."""
        n = self.size
        return self.c_win[:n].mean(axis=0), self.h_win[:n].mean(axis=0)

    def state(self) -> dict[str, Any]:
        ids = sorted(self.last)
        return {
            "c_window": self.c_win.copy(),
            "h_window": self.h_win.copy(),
            "count": int(self.count),
            "calls": int(self.calls),
            "pair_ids": np.array(ids, dtype=np.int64),
            "pair_scans": np.array([self.last[i][0] for i in ids], dtype=np.int64),
            "pair_eps": np.array([self.last[i][1] for i in ids], dtype=np.float64).reshape(-1, 2),
            "pair_d": np.array([self.last[i][2] for i in ids], dtype=np.float64).reshape(-1, 2),
        }

    def load_state(self, state: dict[str, Any]) -> None:
        """Put back what :meth:`state` returned; the window length must be this configuration's."""
        n = len(self.c_win)
        self.c_win = saved.array(state, "c_window", "f8", n, 2)
        self.h_win = saved.array(state, "h_window", "f8", n, 2)
        self.count = saved.integer(state, "count")
        self.calls = saved.integer(state, "calls")
        sizes: dict[str, int] = {}
        ids = saved.array(state, "pair_ids", "i8", "P", sizes=sizes)
        scans = saved.array(state, "pair_scans", "i8", "P", sizes=sizes)
        eps = saved.array(state, "pair_eps", "f8", "P", 2, sizes=sizes)
        d = saved.array(state, "pair_d", "f8", "P", 2, sizes=sizes, finite=False)  # NaN: no difference yet
        self.last = {
            int(i): (int(k), e.copy(), x.copy())
            for i, k, e, x in zip(ids.tolist(), scans.tolist(), eps, d, strict=True)
        }
        self.context = None


def _sigma_stats(r: np.ndarray) -> dict[str, float]:
    return {"r_sigma_r": float(np.sqrt(r[0, 0])), "r_sigma_b_deg": float(np.degrees(np.sqrt(r[1, 1])))}


def _moment_stats(s: np.ndarray, c_hat: np.ndarray) -> dict[str, float]:
    dom = s - c_hat
    return {
        "dom_r": float(dom[0]),
        "dom_b": float(dom[1]),
        "c_r": float(c_hat[0]),
        "c_b": float(c_hat[1]),
        "s_r": float(s[0]),
        "s_b": float(s[1]),
    }


class CovMatchR:
    """Covariance matching: R̂ = Ĉ - mean G Σ Gᵀ over the window, clipped at the floor
    (Mohamed & Schwarz 1999; with the paired statistic the map part is 0 and R̂ = Ĉ)."""

    def __init__(self, r0: np.ndarray, cfg: FilterConfig) -> None:
        self.cfg = cfg
        self.r = np.diag(np.diag(np.asarray(r0, dtype=np.float64)))
        self.floor = np.asarray(cfg.r_floor_sigma, dtype=np.float64) ** 2
        self.window = InnovationWindow(cfg)

    def set_context(self, scan: int, ids: np.ndarray, w_prior: np.ndarray) -> None:
        self.window.set_context(scan, ids, w_prior)

    def update(self, upd: EkfUpdate, w: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Add the scan's samples; once the window holds enough, R = max(Ĉ - mean G Σ Gᵀ, floor)."""
        added, dropped = self.window.add(upd, w)
        stats: dict[str, Any] = {"r_samples": added, "r_dropped": dropped, "r_window": self.window.size}
        if added and self.window.size >= self.cfg.r_min_samples:
            c_hat, h_bar = self.window.moments()
            stats.update(_moment_stats(np.diag(self.r) + h_bar, c_hat))  # S before the step, eq. 32
            self.r = np.diag(np.maximum(c_hat - h_bar, self.floor))
        stats.update(_sigma_stats(self.r))
        return self.r, stats

    def state(self) -> dict[str, Any]:
        return {"r": self.r.copy(), **self.window.state()}

    def load_state(self, state: dict[str, Any]) -> None:
        self.r = saved.array(state, "r", "f8", 2, 2)
        self.window.load_state(state)


class AnfisR:
    """R ← R + ΔR with ΔR from one ANFIS per diagonal element (eqs. 29, 34-44)."""

    def __init__(self, r0: np.ndarray, cfg: FilterConfig) -> None:
        self.cfg = cfg
        self.r = np.diag(np.diag(np.asarray(r0, dtype=np.float64)))
        self.floor = np.asarray(cfg.r_floor_sigma, dtype=np.float64) ** 2
        self.window = InnovationWindow(cfg)
        self.nets = [Anfis.from_table(cfg.anfis_gain), Anfis.from_table(cfg.anfis_gain)]
        self.dom_prev: np.ndarray | None = None

    def set_context(self, scan: int, ids: np.ndarray, w_prior: np.ndarray) -> None:
        self.window.set_context(scan, ids, w_prior)

    def update(self, upd: EkfUpdate, w: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Add the scan's samples; once the window holds enough, one ANFIS step and one learning
        step per diagonal element (scaling and error as in the module docstring)."""
        added, dropped = self.window.add(upd, w)
        stats: dict[str, Any] = {"r_samples": added, "r_dropped": dropped, "r_window": self.window.size}
        if added and self.window.size >= self.cfg.r_min_samples:
            c_hat, h_bar = self.window.moments()
            s = np.diag(self.r) + h_bar  # eq. 32
            dom = s - c_hat  # eq. 34
            ddom = np.zeros(2) if self.dom_prev is None else dom - self.dom_prev  # eq. 35
            new = np.diag(self.r).copy()
            for i, (net, key) in enumerate(zip(self.nets, ("r", "b"), strict=True)):
                scale = max(s[i], c_hat[i])
                x = np.array([dom[i], ddom[i]]) / scale
                y, g = net.grad(x)
                e_after = x[0] + y  # (S + ΔR - Ĉ) / scale with Ĉ held; ∂E/∂y = +e_after
                net.learn(g, e_after, self.cfg.anfis_learning_rate)  # eq. 43
                new[i] += scale * y  # eq. 29
                stats[f"dr_{key}"] = float(scale * y)
            self.dom_prev = dom
            self.r = np.diag(np.maximum(new, self.floor))
            stats.update(_moment_stats(s, c_hat))
        stats.update(_sigma_stats(self.r))
        return self.r, stats

    def state(self) -> dict[str, Any]:
        st: dict[str, Any] = {"r": self.r.copy(), "dom_prev": None if self.dom_prev is None else self.dom_prev.copy()}
        st.update(self.window.state())
        for key, net in zip(("r", "b"), self.nets, strict=True):
            st.update({f"anfis_{key}_{k}": v for k, v in net.state().items()})
        return st

    def load_state(self, state: dict[str, Any]) -> None:
        self.r = saved.array(state, "r", "f8", 2, 2)
        self.dom_prev = None if saved.field(state, "dom_prev") is None else saved.array(state, "dom_prev", "f8", 2)
        self.window.load_state(state)
        for key, net in zip(("r", "b"), self.nets, strict=True):
            prefix = f"anfis_{key}_"
            net.load_state({k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)})


ADAPTERS: dict[str, type] = {"anfis": AnfisR, "covmatch": CovMatchR}
