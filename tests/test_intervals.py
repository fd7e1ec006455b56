"""Per-step streams one scan interval per message: splitting, joining and framing (common/intervals.py)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmslam.common import codec, messages
from swarmslam.common.config import RunConfig
from swarmslam.common.intervals import (
    interval_stream,
    join_steps,
    last_step,
    split_steps,
    steps_in,
)
from swarmslam.common.tools.offline import sim_source


def _controls(first: int, n: int, scan: bool = True, last: bool = False) -> list[dict]:
    rng = np.random.default_rng(first)
    return [
        {
            "step": first + i,
            "t": 0.025 * (first + i),
            "dt": 0.025,
            "u": rng.standard_normal(2),
            "scan_follows": scan and i == n - 1,
            "last": last and i == n - 1,
        }
        for i in range(n)
    ]


def test_split_undoes_join_for_every_stepped_topic() -> None:
    controls = _controls(9, 8)
    truth = [
        {"step": c["step"], "t": c["t"], "pose": np.arange(3.0) + c["step"], "valid": c["step"] % 3 > 0}
        for c in controls
    ]
    poses = [
        {
            "step": c["step"],
            "t": c["t"],
            "mean": np.full(3, c["t"]),
            "cov": np.eye(3) * c["step"],
            "best": np.zeros(3),
            "neff": 4.5,
            "scans": 1 + (c["step"] == 16),
            "last": False,
        }
        for c in controls
    ]
    for topic, steps in (("control", controls), ("truth", truth), ("pose", poses)):
        msg = join_steps(topic, steps)
        messages.validate(topic, {"seq": 0, **msg})
        assert msg["step"] == 9 and steps_in(msg) == 8 and last_step(msg) == 16
        back = split_steps(topic, msg)
        assert len(back) == len(steps)
        for a, b in zip(back, steps, strict=True):
            assert a.keys() == b.keys()
            for k in a:
                np.testing.assert_array_equal(a[k], b[k])
                assert type(a[k]) is type(b[k]) or isinstance(b[k], np.ndarray), k
    assert join_steps("control", controls)["scan_follows"] is True


def test_join_refuses_what_is_not_one_interval() -> None:
    controls = _controls(1, 4)
    with pytest.raises(ValueError, match="at least one step"):
        join_steps("control", [])
    with pytest.raises(ValueError, match="consecutive"):
        join_steps("control", [controls[0], controls[2]])
    with pytest.raises(ValueError, match="before the batch's last step"):
        join_steps("control", [*controls, *_controls(5, 2)])
    truth = [{"step": 1, "t": 0.1, "pose": np.zeros(3), "valid": True}, {"step": 2, "t": 0.2, "pose": np.zeros(3)}]
    with pytest.raises(ValueError, match="some steps of the batch only"):
        join_steps("truth", truth)


def test_an_empty_or_ragged_batch_is_rejected_on_the_wire() -> None:
    empty = {
        "seq": 0,
        "step": 1,
        "t": np.zeros(0),
        "dt": np.zeros(0),
        "u": np.zeros((0, 2)),
        "scan_follows": True,
        "last": False,
    }
    with pytest.raises(messages.MessageError, match="holds no step"):
        messages.decode("control", codec.pack(empty))
    ragged = {**empty, "t": np.zeros(3), "dt": np.zeros(3), "u": np.zeros((2, 2))}
    with pytest.raises(messages.MessageError, match="T=2"):
        messages.decode("control", codec.pack(ragged))


def test_the_simulator_frames_by_scan_interval() -> None:
    """One truth and one control message per scan, holding every step since the last; nothing else
    in between; the run's last interval ends at its last step; the steps add up."""
    cfg = RunConfig(world="small")
    out = [(topic, msg) for _, topic, msg in sim_source(cfg)]
    topics = [t for t, _ in out]
    assert topics[0] == "world" and topics[-1] == "end"
    body = topics[1:-1]
    scans = body.count("scan")
    assert body.count("control") == body.count("truth") in (scans, scans + 1)
    step = 1
    for i, (topic, msg) in enumerate(out):
        if topic == "control":
            assert out[i - 1][0] == "truth" and out[i - 1][1]["step"] == msg["step"] == step
            np.testing.assert_array_equal(out[i - 1][1]["t"], msg["t"])
            step = last_step(msg) + 1
            if msg["scan_follows"]:
                assert out[i + 1][0] == "scan" and out[i + 1][1]["step"] == last_step(msg)
            assert steps_in(msg) <= cfg.scenario.scan_every
    assert out[-1][1]["step"] == step - 1


def test_an_imported_run_is_framed_by_scan_interval() -> None:
    """Truth, controls and scan per interval, a last interval after the last scan; split and joined
    again, every interval gives its own bytes back."""
    run = dict(
        world={"name": "w"},
        step_t=np.arange(1, 8) * 0.5,
        dt=np.full(7, 0.5),
        u=np.arange(14.0).reshape(7, 2),
        truth=np.arange(21.0).reshape(7, 3),
        valid=np.array([True, False, True, True, True, False, True]),
        scan_step=np.array([2, 5]),
        scan_ids=[np.array([1]), np.array([2, 3])],
        scan_z=[np.ones((1, 2)), np.ones((2, 2))],
    )
    framed = list(interval_stream(**run))
    assert [t for t, _ in framed] == [
        "world",
        "truth",
        "control",
        "scan",
        "truth",
        "control",
        "scan",
        "truth",
        "control",
        "end",
    ]
    for topic, msg in framed:
        if topic in ("truth", "control"):
            assert codec.pack(join_steps(topic, split_steps(topic, msg))) == codec.pack(msg)
    assert [m["step"] for t, m in framed if t == "control"] == [1, 3, 6]
    assert framed[-2][1]["last"] and not framed[-2][1]["scan_follows"] and framed[-2][1]["step"] == 6
