"""The emulation of Bailey's linear-space weights (benchmarks/bailey_weights.py) that the README's finding rests on."""

from __future__ import annotations

import numpy as np

from swarmslam.services.pose_filter import weights as W
from tests.conftest import load_benchmark


def test_linear_weights_agree_until_they_underflow_then_turn_nan() -> None:
    bw = load_benchmark("bailey_weights")
    moderate = np.log([0.1, 0.2, 0.3, 0.4]) - 50.0  # exp() still representable
    np.testing.assert_allclose(bw.normalise_linear(moderate), W.normalise(moderate), rtol=1e-12)
    loop_closure = np.array([-800.0, -760.0, -900.0, -1000.0])  # every product underflows to 0
    assert np.all(np.isnan(bw.normalise_linear(loop_closure)))  # Bailey: 0 / 0, and no resampling after
    assert np.isfinite(W.normalise(loop_closure)).all()  # log space: still a valid distribution
    assert W.neff(bw.normalise_linear(loop_closure)) != W.neff(bw.normalise_linear(loop_closure))  # NaN < x is False


def test_the_swap_is_undone_after_the_block() -> None:
    bw = load_benchmark("bailey_weights")
    shipped = W.normalise
    with bw.linear_weights(True):
        assert W.normalise is bw.normalise_linear
    assert W.normalise is shipped
    with bw.linear_weights(False):
        assert W.normalise is shipped
