"""ANFIS (paper §3.2.1-3.2.2) and the adaptive-R rules built on it (services/mapper/anfis_r.py)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmslam.common.config import make_filter_config
from swarmslam.common.models import observe
from swarmslam.services.mapper.adapt_r import make_adapter
from swarmslam.services.mapper.anfis import TABLE1, Anfis, AnfisGrad, singleton_values
from swarmslam.services.mapper.ekf import ekf_update

R_TRUE = np.diag([0.2**2, np.deg2rad(1.0) ** 2])
N_UPDATES = 3000
CONVERGED_BY = 1600  # updates; the window (1500 samples) is full by then
WINDOW = 1500


# --- the network ---------------------------------------------------------------------------


def test_zero_mismatch_gives_zero_adjustment() -> None:
    assert abs(Anfis.from_table().forward(np.zeros(2))) < 1e-15


def test_table1_layout() -> None:
    # antisymmetric about the Z/Z rule: S_q against S_{8-q}, so the initial output is odd in x
    assert np.all(TABLE1 + TABLE1[::-1, ::-1] == 8)
    s = singleton_values(0.2)
    assert s[3] == 0.0 and np.allclose(s, -s[::-1])


@pytest.mark.parametrize("i", range(5))
@pytest.mark.parametrize("j", range(5))
def test_sign_follows_table1(i: int, j: int) -> None:
    net = Anfis.from_table(gain=0.2)
    y = net.forward(np.array([net.centres[0, j], net.centres[1, i]]))  # at the rule's own MF centres
    q = TABLE1[i, j]
    if q == 4:
        assert abs(y) < 0.02
    else:
        assert np.sign(y) == np.sign(q - 4)


def test_negative_dom_raises_r() -> None:
    """DOM < 0 (actual innovations larger than theory) gives ΔR > 0, monotone along ΔDOM = 0."""
    net = Anfis.from_table(gain=0.2)
    xs = np.linspace(-1.0, 1.0, 41)
    ys = np.array([net.forward(np.array([x, 0.0])) for x in xs])
    assert np.all(ys[xs < 0] > 0) and np.all(ys[xs > 0] < 0)
    assert np.all(np.diff(ys) < 0)
    assert ys[0] == pytest.approx(0.2, rel=0.05)  # closes gain · |DOM| / scale at the L centre


def _perturbed(seed: int) -> Anfis:
    rng = np.random.default_rng(seed)
    net = Anfis.from_table(gain=0.3)
    net.centres = net.centres + rng.normal(0, 0.1, net.centres.shape)
    net.widths = net.widths * rng.uniform(0.7, 1.4, net.widths.shape)
    net.singletons = net.singletons + rng.normal(0, 0.1, net.singletons.shape)
    return net


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gradient_matches_finite_differences(seed: int) -> None:
    """∂E/∂θ = e · ∂y/∂θ with E = ½ e², e = x_0 + y (anfis_r's error after the step), all groups."""
    net = _perturbed(seed)
    x = np.random.default_rng(100 + seed).uniform(-1.0, 1.0, 2)

    def energy(n: Anfis) -> float:
        return 0.5 * (x[0] + n.forward(x)) ** 2

    y, g = net.grad(x)
    e = x[0] + y
    h = 1e-6
    for group in ("centres", "widths", "singletons"):
        theta = getattr(net, group)
        analytic = e * getattr(g, group)
        numeric = np.zeros_like(theta)
        for idx in np.ndindex(theta.shape):
            plus, minus = theta.copy(), theta.copy()
            plus[idx] += h
            minus[idx] -= h
            setattr(net, group, plus)
            ep = energy(net)
            setattr(net, group, minus)
            em = energy(net)
            setattr(net, group, theta)
            numeric[idx] = (ep - em) / (2 * h)
        np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-9, err_msg=group)


def test_learning_reduces_error() -> None:
    """With ∂E/∂y = +e (not the paper's -e) repeated steps drive the error after the step to 0."""
    net = Anfis.from_table(gain=0.2)
    x = np.array([-0.6, 0.1])
    errors = []
    for _ in range(200):
        y, g = net.grad(x)
        errors.append(abs(x[0] + y))
        net.learn(g, x[0] + y, rate=0.5)
    assert errors[-1] < 0.01 * errors[0]
    assert np.all(np.diff(errors) <= 1e-12)


def test_learning_keeps_widths_positive() -> None:
    net = Anfis.from_table()
    g = AnfisGrad(np.zeros((2, 5)), np.ones((2, 5)), np.zeros(25))
    net.learn(g, de_dy=1.0, rate=100.0)
    assert np.all(net.widths > 0)


# --- the rules on a single static landmark seen from a known pose --------------------------


def _static_landmark(rule: str, r0_sigma: tuple[float, float], statistic: str, seed: int = 7) -> np.ndarray:
    """R's diagonal (N_UPDATES, 2) after each update of one landmark EKF (M = 1) fed with true noise.

    ``statistic``: ``paired`` (second differences, the default), ``paired-1`` (first differences)
    or ``innovation`` (the paper's raw innovations).
    """
    name, _, order = statistic.partition("-")
    cfg = make_filter_config(
        rule, window=WINDOW, r_min_samples=100, r_statistic=name, r_pair_order=int(order) if order else None
    )
    adapter = make_adapter(rule, np.diag([r0_sigma[0] ** 2, np.deg2rad(r0_sigma[1]) ** 2]), cfg)
    rng = np.random.default_rng(seed)
    pose = np.array([[1.0, -2.0, 0.4]])
    landmark = np.array([12.0, 4.0])
    mean = (landmark + rng.normal(0.0, 1.0, 2))[None, None]
    cov = np.eye(2)[None, None]
    sd = np.sqrt(np.diag(R_TRUE))
    out = np.empty((N_UPDATES, 2))
    for k in range(N_UPDATES):
        z = observe(pose[0], landmark) + rng.standard_normal(2) * sd
        upd = ekf_update(mean, cov, pose, z[None], adapter.r)
        mean, cov = upd.mean, upd.cov
        r, stats = adapter.update(upd, np.ones(1))
        out[k] = np.diag(r)
        assert stats["r_sigma_r"] == pytest.approx(np.sqrt(r[0, 0]))
    return out


# both rules on the default statistic; the other statistics once, with the cheaper rule
CASES = [("anfis", "paired"), ("covmatch", "paired"), ("covmatch", "innovation"), ("covmatch", "paired-1")]


@pytest.mark.parametrize(("rule", "statistic"), CASES)
@pytest.mark.parametrize("r0_sigma", [(0.5, 3.0), (0.05, 0.25)], ids=["from-above", "from-below"])
def test_static_landmark_converges(rule: str, r0_sigma: tuple[float, float], statistic: str) -> None:
    """Each diagonal element of R within 15 % of the truth from update CONVERGED_BY to N_UPDATES."""
    r = _static_landmark(rule, r0_sigma, statistic)
    rel = r / np.diag(R_TRUE) - 1.0
    assert np.all(np.abs(rel[CONVERGED_BY:]) <= 0.15), np.abs(rel[CONVERGED_BY:]).max(axis=0)
    assert abs(rel[0, 0]) > 0.5  # it did start wrong


def test_paired_statistic_pairs_by_landmark_id() -> None:
    """Two landmarks whose columns swap between scans give the same R as a fixed column order."""
    cfg = make_filter_config("covmatch", window=200, r_min_samples=20)
    r0 = np.diag([0.5**2, np.deg2rad(3.0) ** 2])
    fixed, swapped = make_adapter("covmatch", r0, cfg), make_adapter("covmatch", r0, cfg)
    rng = np.random.default_rng(3)
    pose = np.array([[0.0, 0.0, 0.0]])
    lms = np.array([[8.0, 3.0], [6.0, -5.0]])
    mean = (lms + rng.normal(0.0, 0.5, (2, 2)))[None]
    cov = np.broadcast_to(0.25 * np.eye(2), (1, 2, 2, 2)).copy()
    w = np.ones(1)
    for k in range(300):
        z = observe(pose, lms) + rng.standard_normal((2, 2)) * np.sqrt(np.diag(R_TRUE))
        upd = ekf_update(mean, cov, pose, z, fixed.r)
        order = np.array([1, 0]) if k % 2 else np.array([0, 1])
        fixed.set_context(k, np.array([10, 20]), w)
        r_fixed, _ = fixed.update(upd, w)
        sub = ekf_update(mean[:, order], cov[:, order], pose, z[order], swapped.r)
        swapped.set_context(k, np.array([10, 20])[order], w)
        r_swapped, _ = swapped.update(sub, w)
        np.testing.assert_allclose(r_swapped, r_fixed, rtol=1e-12)
        mean, cov = upd.mean, upd.cov
    assert fixed.window.count == swapped.window.count == 2 * 298  # second differences: from the 3rd scan


def test_floor_and_state() -> None:
    """Noise-free measurements drive R to the floor, never below; state() is arrays and plain values."""
    cfg = make_filter_config("anfis", window=50, r_min_samples=10)
    adapter = make_adapter("anfis", np.diag([0.5**2, np.deg2rad(3.0) ** 2]), cfg)
    pose = np.array([[0.0, 0.0, 0.0]])
    lm = np.array([[10.0, 0.0]])
    mean, cov = lm[None].copy(), np.eye(2)[None, None] * 1e-12
    floor = np.asarray(cfg.r_floor_sigma) ** 2
    for _ in range(400):
        upd = ekf_update(mean, cov, pose, observe(pose, lm), adapter.r)
        r, _ = adapter.update(upd, np.ones(1))
        assert np.all(np.diag(r) >= floor)
    np.testing.assert_allclose(np.diag(adapter.r), floor)
    st = adapter.state()
    assert all(v is None or isinstance(v, (np.ndarray, int, float)) for v in st.values())
    assert st["anfis_r_singletons"].shape == (25,) and st["c_window"].shape == (50, 2)


def test_unknown_statistic_is_rejected() -> None:
    cfg = make_filter_config("anfis", r_statistic="median")
    with pytest.raises(ValueError, match="r_statistic"):
        make_adapter("anfis", R_TRUE, cfg)


def test_run_and_reprocess_warn_when_an_adapted_r_ends_at_its_floor() -> None:
    from swarmslam.common.cli.cmd_run import r_floor_warning

    floor = (0.001, 0.01)  # FilterConfig's default: 1 mm, 0.01 rad = 0.573 deg
    at_floor = {"adapt_r": "anfis", "r_final_sigma": [0.0101, 0.5730]}  # nf-pso on MRCLAM robot 2
    text = r_floor_warning(at_floor, floor)
    assert text is not None and "bearing sigma 0.573 deg" in text and "range" not in text.split("(")[1].split(")")[0]
    assert r_floor_warning({"adapt_r": "covmatch", "r_final_sigma": [0.2, 1.0]}, floor) is None
    assert r_floor_warning({"adapt_r": "static", "r_final_sigma": [0.001, 0.573]}, floor) is None  # not adapted
    assert r_floor_warning({"adapt_r": "anfis", "r_final_sigma": None}, floor) is None  # no map: no R
