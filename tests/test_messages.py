"""Messages: exact round trips, and every kind of malformed input rejected with a reason."""

from __future__ import annotations

import contextlib
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmslam.common import codec, messages
from swarmslam.common.messages import MessageError
from swarmslam.common.node import SequenceError, SequenceTracker


def particles_msg(m: int = 4) -> dict:
    rng = np.random.default_rng(0)
    return {
        "seq": 3,
        "scan": 3,
        "step": 24,
        "t": 0.6,
        "poses": rng.normal(size=(m, 3)),
        "logw": np.full(m, -np.log(m)),
        "ancestors": np.arange(m, dtype=np.int64),
        "resampled": False,
        "neff": float(m),
        "stats": {"pso_iterations": 0},
    }


def test_round_trip_is_bit_exact():
    msg = particles_msg()
    msg["poses"][0, 0] = np.nextafter(1.0, 2.0)
    msg["poses"][1, 1] = -0.0
    msg["poses"][2, 2] = 5e-324
    back = messages.decode("particles", messages.encode("particles", msg))
    for k in ("poses", "logw", "ancestors"):
        assert back[k].dtype == msg[k].dtype and back[k].tobytes() == msg[k].tobytes()
    assert messages.encode("particles", back) == messages.encode("particles", msg)


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda m: m.pop("poses"), "missing field 'poses'"),
        (lambda m: m.update(poses=np.zeros((4, 2))), "shape"),
        (lambda m: m.update(logw=np.zeros(5)), "M=5"),
        (lambda m: m.update(poses=np.full((4, 3), np.nan)), "NaN"),
        (lambda m: m.update(poses=np.zeros((4, 3), dtype=np.float32)), "dtype"),
        (lambda m: m.update(step="24"), "integer"),
        (lambda m: m.update(t=float("inf")), "not finite"),
        (lambda m: m.update(extra=1), "unexpected"),
        (lambda m: m.update(seq=-1), "seq"),
    ],
)
def test_malformed_messages_are_rejected_with_a_reason(mutate, reason):
    msg = particles_msg()
    mutate(msg)
    with pytest.raises(MessageError) as exc:
        messages.decode("particles", codec.pack(msg))
    assert exc.value.topic == "particles" and reason in exc.value.reason


def test_garbage_and_hostile_lengths_are_rejected():
    for data in (b"", b"\xc1", b"\x92\x01", b"\xdd\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xf0abc"):
        with pytest.raises(MessageError):
            messages.decode("scan", data)
    # an array header claiming a huge shape with few bytes behind it
    head = struct.pack("<BB2I", 0, 2, 2**31, 2**31)
    data = msgpack.packb({"seq": 0, "z": msgpack.ExtType(codec.ARRAY_EXT, head + b"\0" * 16)})
    with pytest.raises(MessageError, match="too large|does not match"):
        messages.decode("scan", data)
    with pytest.raises(MessageError, match="unknown topic"):
        messages.decode("nope", codec.pack({"seq": 0}))


def _never_crashes(data: bytes) -> None:
    for topic in messages.SCHEMAS:
        with contextlib.suppress(MessageError):
            messages.decode(topic, data)


# msgpack-shaped garbage reaches the schema checks; plain random bytes mostly stop at msgpack
hostile = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=64),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=6),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_random_bytes_never_crash_the_decoder(data):
    _never_crashes(data)


@settings(max_examples=300, deadline=None)
@given(hostile)
def test_hostile_msgpack_never_crashes_the_decoder(obj):
    _never_crashes(msgpack.packb(obj))


@pytest.mark.slow
@settings(max_examples=10_000, deadline=None)
@given(st.binary(max_size=2048) | hostile.map(msgpack.packb))
def test_fuzz_10000_cases_per_decoder(data):
    _never_crashes(data)


# array extension payloads: a header (dtype code, ndim, dims) that may or may not match its body;
# dims near 0, small and huge (products that overflow, zero-sized axes beside huge ones)
dims = st.lists(st.sampled_from([0, 1, 2, 3, 7, 2**16, 2**31 - 1, 2**32 - 1]) | st.integers(0, 2**32 - 1), max_size=8)


@st.composite
def array_ext(draw) -> msgpack.ExtType:
    code, shape = draw(st.integers(0, 7)), draw(dims)
    ndim = draw(st.sampled_from([len(shape), len(shape), draw(st.integers(0, 255))]))
    head = struct.pack(f"<BB{len(shape)}I", code, ndim % 256, *shape)
    body = draw(st.binary(max_size=64))
    if draw(st.booleans()) and code < 6:  # often a body that matches the header's byte count
        itemsize = [8, 8, 4, 4, 1, 1][code]
        count = 1
        for d in shape:
            count *= d
        if count * itemsize <= 512:
            body = draw(st.binary(min_size=count * itemsize, max_size=count * itemsize))
    cut = draw(st.integers(0, len(head) + len(body)))
    data = (head + body)[:cut] if draw(st.booleans()) else head + body
    return msgpack.ExtType(draw(st.sampled_from([codec.ARRAY_EXT, codec.ARRAY_EXT, 0, 2, 127])), data)


@settings(max_examples=500, deadline=None)
@given(st.lists(array_ext(), min_size=1, max_size=3))
def test_the_array_decoder_raises_decode_error_and_nothing_else(exts):
    """codec.unpack either returns or raises DecodeError: any other exception (a DecoderBugError from
    the array decoder included) fails the test."""
    data = msgpack.packb({"seq": 0, **{f"a{i}": e for i, e in enumerate(exts)}})
    with contextlib.suppress(codec.DecodeError):
        out = codec.unpack(data)
        for i in range(len(exts)):
            assert isinstance(out[f"a{i}"], np.ndarray)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(["<f8", "<i8", "<f4", "<i4", "u1", "?"]),
    st.lists(st.integers(0, 4), max_size=4),
    st.randoms(use_true_random=False),
)
def test_arrays_round_trip_exactly(dtype, shape, rnd):
    raw = bytes(rnd.getrandbits(8) for _ in range(int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize))
    a = np.frombuffer(raw, dtype=dtype).reshape(shape)
    if dtype == "?":
        a = a.astype(bool)
    b = codec.unpack(codec.pack({"a": a}))["a"]
    assert b.dtype == a.dtype and b.shape == a.shape and b.tobytes() == a.tobytes()


def test_a_bug_in_the_array_decoder_is_not_taken_for_bad_input(monkeypatch):
    """The decoder no longer turns every exception into a DecodeError: the fuzzers can see bugs."""

    def broken(code, data):
        raise IndexError("a bug")

    monkeypatch.setattr(codec, "_decode_ext", broken)
    data = codec.pack({"a": np.zeros(3)})
    with pytest.raises(codec.DecoderBugError, match="IndexError"):
        codec.unpack(data)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 300))
def test_truncated_messages_are_rejected(cut):
    data = messages.encode("particles", particles_msg())
    if cut >= len(data):
        return
    with pytest.raises(MessageError):
        messages.decode("particles", data[:cut])


def test_sequence_tracker_rejects_repeats_and_counts_gaps():
    s = SequenceTracker()
    s.check("scan", 0)
    s.check("scan", 1)
    with pytest.raises(SequenceError):
        s.check("scan", 1)
    with pytest.raises(SequenceError):
        s.check("scan", 0)
    s.check("scan", 5)
    assert s.lost == {"scan": 3} and s.received == {"scan": 3}
