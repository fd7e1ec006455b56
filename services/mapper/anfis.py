"""A two-input, one-output ANFIS with a hand-derived gradient (paper §3.2.1-3.2.2). Pure numpy.

The network maps the normalised degree of mismatch and its change, x = (DOM, ΔDOM) / scale
(eqs. 34-35; the scaling is the caller's, see ``anfis_r``), to an adjustment y (eq. 40):

- layer 1 passes the inputs on (eq. 36);
- layer 2: five Gaussian membership functions per input, terms L, LM, Z, HM, H,
  μ_ij = exp(-(x_i - m_ij)² / δ_ij²) (eq. 37);
- layer 3: 25 rule nodes, product inference f_l = μ_0j · μ_1i for the rule in Table 1's row i
  (ΔDOM term) and column j (DOM term), l = 5 i + j (eq. 38);
- layer 4: normalised firing φ_l = f_l / Σ f (eq. 39);
- layer 5: weighted sum of singleton consequents y = Σ φ_l w_l (eq. 40).

Table 1 gives each rule one of seven output terms S1..S7; here S_q = gain · (q - 4) / 2, so S4 = 0
and the table, being antisymmetric (rule (i, j) says S_q where rule (4 - i, 4 - j) says S_{8-q}),
gives exactly y = 0 at x = 0 with the symmetric initial membership functions. DOM < 0 (the actual
innovations are larger than the theory says) lands in the L / LM columns, S5..S7, so y > 0: the
caller raises R. Along the Z row the initial network is close to y = -gain · DOM/scale for
|DOM/scale| <= 1: a proportional step that closes ``gain`` of the mismatch.

Gradient (all three parameter groups), with F = Σ_l f_l::

    ∂y/∂w_l   = φ_l
    ∂y/∂f_l   = (w_l - y) / F
    ∂y/∂μ_0j  = Σ_i (w_{5i+j} - y) μ_1i / F        ∂y/∂μ_1i = Σ_j (w_{5i+j} - y) μ_0j / F
    ∂μ_ij/∂m_ij = μ_ij · 2 (x_i - m_ij) / δ_ij²     ∂μ_ij/∂δ_ij = μ_ij · 2 (x_i - m_ij)² / δ_ij³

Learning (eqs. 41-43) is gradient descent θ ← θ - η ∂E/∂θ with ∂E/∂θ = (∂E/∂y) ∂y/∂θ; the caller
supplies ∂E/∂y (for E = ½ e² with e = S - Ĉ it is +e, because ΔR enters S with a plus sign:
see ``anfis_r``; the paper's eq. 44 writes -e, which would climb the error instead).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common import state as saved

TERMS = ("L", "LM", "Z", "HM", "H")

# Table 1: output term q (of S1..S7) for row i = ΔDOM term, column j = DOM term.
TABLE1 = np.array(
    [
        [7, 7, 6, 5, 4],
        [7, 6, 5, 4, 3],
        [6, 5, 4, 3, 2],
        [5, 4, 3, 2, 1],
        [4, 3, 2, 1, 1],
    ],
    dtype=np.int64,
)

MIN_WIDTH = 0.05  # δ is kept above this so that no membership function collapses to a spike


def singleton_values(gain: float) -> np.ndarray:
    """The seven output terms S1..S7 as numbers (7,): S_q = gain · (q - 4) / 2, so S4 = 0."""
    return gain * (np.arange(1, 8) - 4) / 2.0


@dataclass
class AnfisGrad:
    """∂y/∂θ for each parameter group: centres (2, 5), widths (2, 5), singletons (25,)."""

    centres: np.ndarray
    widths: np.ndarray
    singletons: np.ndarray


@dataclass
class Anfis:
    """Parameters θ = (m, δ, w): centres (2, 5) and widths (2, 5) of the membership functions
    (row 0: DOM, row 1: ΔDOM) and the 25 rule singletons (25,), rule l = 5 · (ΔDOM term) + (DOM term).
    """

    centres: np.ndarray
    widths: np.ndarray
    singletons: np.ndarray

    @classmethod
    def from_table(cls, gain: float = 0.2, spacing: float = 0.5) -> Anfis:
        """The network of Table 1: MF centres at 0, ±spacing, ±2 spacing on both inputs, widths
        such that neighbouring MFs cross at 0.5, singletons S1..S7 from ``singleton_values``."""
        c = spacing * np.arange(-2, 3, dtype=np.float64)
        width = 0.5 * spacing / math.sqrt(math.log(2.0))  # exp(-(spacing/2)² / δ²) = 0.5
        s = singleton_values(gain)
        return cls(np.tile(c, (2, 1)), np.full((2, 5), width), s[TABLE1.reshape(-1) - 1].copy())

    def memberships(self, x: np.ndarray) -> np.ndarray:
        """Layer 2: μ_ij (2, 5) of inputs x (2,) (eq. 37)."""
        d = np.asarray(x, dtype=np.float64)[:, None] - self.centres
        return fm.exp(-(d * d) / (self.widths * self.widths))

    def forward(self, x: np.ndarray) -> float:
        """The output y of inputs x = (DOM, ΔDOM) normalised (eqs. 36-40)."""
        return self.grad(x)[0]

    def grad(self, x: np.ndarray) -> tuple[float, AnfisGrad]:
        """The output y and ∂y/∂θ for every parameter (derivation in the module docstring)."""
        x = np.asarray(x, dtype=np.float64)
        mu = self.memberships(x)
        f = mu[1][:, None] * mu[0][None, :]  # (ΔDOM term i, DOM term j), eq. 38
        total = float(f.sum())
        if total < 1e-300:  # inputs far outside every MF: no rule fires, no adjustment
            zero = np.zeros((2, 5))
            return 0.0, AnfisGrad(zero, zero.copy(), np.zeros(25))
        phi = f / total  # eq. 39
        w = self.singletons.reshape(5, 5)
        y = float(np.sum(phi * w))  # eq. 40
        dy_df = (w - y) / total
        dy_dmu = np.stack([(dy_df * mu[1][:, None]).sum(axis=0), (dy_df * mu[0][None, :]).sum(axis=1)])
        d = x[:, None] - self.centres
        inv_w2 = 1.0 / (self.widths * self.widths)
        g_c = dy_dmu * mu * 2.0 * d * inv_w2
        g_w = dy_dmu * mu * 2.0 * d * d * inv_w2 / self.widths
        return y, AnfisGrad(g_c, g_w, phi.reshape(-1).copy())

    def learn(self, g: AnfisGrad, de_dy: float, rate: float) -> None:
        """One step of eq. 43: θ ← θ - rate · (∂E/∂y) · ∂y/∂θ, widths kept >= MIN_WIDTH."""
        self.centres = self.centres - rate * de_dy * g.centres
        self.widths = np.maximum(self.widths - rate * de_dy * g.widths, MIN_WIDTH)
        self.singletons = self.singletons - rate * de_dy * g.singletons

    def state(self) -> dict[str, Any]:
        return {"centres": self.centres.copy(), "widths": self.widths.copy(), "singletons": self.singletons.copy()}

    def load_state(self, state: dict[str, Any]) -> None:
        """Put back what :meth:`state` returned (a keyframe's), checking shapes."""
        self.centres = saved.array(state, "centres", "f8", 2, 5)
        self.widths = saved.array(state, "widths", "f8", 2, 5)
        self.singletons = saved.array(state, "singletons", "f8", 25)
