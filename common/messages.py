"""Every topic's fields, and the one place messages are encoded, decoded and validated.

A message is a dict. Every message has ``seq`` (the publisher's per-topic sequence number,
from 0). Arrays are float64 or int64 numpy arrays with the shapes below; letters name sizes that
must agree within one message (M particles, K landmarks in a prior, n measurements, ...).
A message that fails any check raises :class:`MessageError` naming the topic and the reason;
services count and log it and keep running.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from swarmslam.common import codec

F, I, S, B, D, ANY = "float", "int", "str", "bool", "dict", "any"


def A(dtype: str, *shape: int | str) -> tuple[str, str, tuple[int | str, ...]]:
    """Array field spec: dtype 'f8', 'i8' or '?' (bool), shape of ints and size letters."""
    return ("array", dtype, shape)


OPT = "?"  # suffix on a field name: may be absent or None

SCHEMAS: dict[str, dict[str, Any]] = {
    # simulator (or importer) -> everyone
    "world": {
        "name": S,
        "landmarks": A("f8", "N", 2),
        "ids": A("i8", "N"),
        "waypoints": A("f8", "W", 2),
        "start_pose": A("f8", 3),
        "motion_model": S,
        "wheelbase": F,
        "r_true?": A("f8", 2, 2),
        # the vehicle, where the source says more than a bicycle or unicycle at the sensor:
        # ackermann's encoder wheel offset H (m, left of the rear axle's centre), the sensor's mount
        # (ahead, left; m) in the vehicle frame, the point the truth refers to, and whether the
        # truth has a heading (GPS has none)
        "encoder_offset?": F,
        "sensor_offset?": A("f8", 2),
        "truth_point?": A("f8", 2),
        "truth_heading?": B,
    },
    # control, truth and pose hold one scan interval each (common/intervals.py): T consecutive
    # control steps from ``step`` on, up to the step a scan follows or the run's last
    "control": {
        "step": I,
        "t": A("f8", "T"),
        "dt": A("f8", "T"),
        "u": A("f8", "T", 2),
        "scan_follows": B,  # a scan follows the last step
        "last": B,  # the last step is the run's last
    },
    # valid: absent for a simulator; an importer of real data sets it, False where the reference
    # has no pose (a Vicon gap, a GPS dropout): the pose is then a placeholder and is not scored
    "truth": {"step": I, "t": A("f8", "T"), "pose": A("f8", "T", 3), "valid?": A("?", "T")},
    "scan": {"scan": I, "step": I, "t": F, "ids": A("i8", "n"), "z": A("f8", "n", 2)},
    "end": {"step": I, "scans": I, "t": F},
    # mapper -> pose filter
    # known association: ``ids`` (K) of the landmarks the scan re-observes; ml: ``labels`` (M, K),
    # every particle's landmarks near its pose, -1 padding (docs/architecture.md, "Unknown data association")
    "map_prior": {
        "scan": I,
        "step": I,
        "t": F,
        "ids?": A("i8", "K"),
        "labels?": A("i8", "M", "K"),
        "seen?": A("f8", "M", "K"),  # ml: sim time each landmark was last associated
        "mean": A("f8", "M", "K", 2),
        "cov": A("f8", "M", "K", 2, 2),
        "r": A("f8", 2, 2),
    },
    # pose filter -> mapper, evaluator
    "particles": {
        "scan": I,
        "step": I,
        "t": F,
        "poses": A("f8", "M", 3),
        "logw": A("f8", "M"),
        "ancestors": A("i8", "M"),
        "resampled": B,
        "neff": F,
        "stats": D,
        # ml association: per particle and observation, the landmark's label, -1 new, -2 rejected;
        # and whether the pair passed the gate without the drift widening (the landmark's age restarts)
        "assoc?": A("i8", "M", "n"),
        "agreed?": A("?", "M", "n"),
    },
    # per control step of the interval: weighted mean, covariance, best particle, Neff, scans done
    "pose": {
        "step": I,
        "t": A("f8", "T"),
        "mean": A("f8", "T", 3),
        "cov": A("f8", "T", 3, 3),
        "best": A("f8", "T", 3),
        "neff": A("f8", "T"),
        "scans": A("i8", "T"),
        "last": B,
    },
    # mapper -> evaluator
    # known association: the mixture estimate of the scan's landmarks by ``ids``; ml: the
    # highest-weight particle's (``particle``) landmarks near its pose by ``labels``
    "map": {
        "scan": I,
        "step": I,
        "t": F,
        "ids?": A("i8", "K"),
        "labels?": A("i8", "K"),
        "particle?": I,
        "mean": A("f8", "K", 2),
        "cov": A("f8", "K", 2, 2),
        "r": A("f8", 2, 2),
        "stats": D,
    },
    # mapper -> evaluator, ml association only, after the last scan: the highest-weight particle's
    # whole map in chunks of at most MAP_CHUNK landmarks
    "map_final": {
        "scan": I,
        "chunk": I,
        "chunks": I,
        "particle": I,
        "labels": A("i8", "N"),
        "mean": A("f8", "N", 2),
        "cov": A("f8", "N", 2, 2),
        "evidence": A("f8", "N"),
    },
    # evaluator -> everyone
    "metrics": {
        "scan": I,
        "step": I,
        "t": F,
        # None where the scan's step has no truth (a gap in real data's reference)
        "pos_err?": F,
        "head_err_deg?": F,
        "best_pos_err?": F,
        "nees?": F,
        "map_rmse?": F,
        "landmarks": I,
    },
    "summary": {"summary": D},
    # smoother -> evaluator (docs/architecture.md, "The smoother baseline"): per scan the online
    # estimate, right after the scan's own iSAM2 update; ml association adds the landmark each
    # observation went to (the smoother's own label, -2 rejected)
    "smoother_pose": {
        "scan": I,
        "step": I,
        "t": F,
        "pose": A("f8", 3),
        "cov": A("f8", 3, 3),
        "landmarks": I,
        "new": I,
        "assoc?": A("i8", "n"),
    },
    # after the last scan, in chunks of at most SMOOTHER_CHUNK rows: the smoothed pose of every scan
    # and the smoothed map; ``final`` says which estimate (isam2 or batch)
    "smoother_path": {
        "chunk": I,
        "chunks": I,
        "final": S,
        "scans": A("i8", "N"),
        "steps": A("i8", "N"),
        "times": A("f8", "N"),
        "poses": A("f8", "N", 3),
    },
    "smoother_map": {"chunk": I, "chunks": I, "final": S, "ids": A("i8", "N"), "mean": A("f8", "N", 2), "stats": D},
    # every service -> supervisor, recorder
    "status": {"service": S, "state": S, "scan": I, "counters": D, "detail": S},
    # pose filter, mapper -> recorder, on keyframe/<service>: the node's whole state right after
    # scan ``scan`` (common/runtime/resume.py). ``inputs``: input topic -> sequence number of the last
    # message of that topic the state has consumed (topics absent are replayed whole on resume);
    # ``sent``: output topic -> messages the node had produced before this keyframe; ``state``: the
    # node's arrays and counters (its module docstring lists them; its ``restore`` checks them).
    "keyframe": {"service": S, "scan": I, "step": I, "t": F, "inputs": D, "sent": D, "state": D},
}

# Topics whose bytes must be reproduced by replay (simulator inputs are copied, not recomputed).
OUTPUT_TOPICS = ("map_prior", "particles", "pose", "map", "map_final", "metrics", "summary")
MAP_CHUNK = 1000  # landmarks per map_final message
ONE_OF = {"map_prior": ("ids", "labels"), "map": ("ids", "labels")}  # exactly one of these fields
NONEMPTY = {"control": "T", "truth": "T", "pose": "T"}  # a size letter that must be at least 1
INPUT_TOPICS = ("world", "control", "truth", "scan", "end")
# State keyframes (RunConfig.keyframe_every): recomputed by replay like the outputs, byte for byte.
KEYFRAME_PREFIX = "keyframe/"
KEYFRAME_TOPICS = ("keyframe/pose_filter", "keyframe/mapper")
# The smoother's outputs (``swarmslam run --smoother``, ``--variant isam2|batch``): recomputed too.
SMOOTHER_TOPICS = ("smoother_pose", "smoother_path", "smoother_map")
SMOOTHER_CHUNK = 1000  # poses per smoother_path message, landmarks per smoother_map message
RECOMPUTED_TOPICS = OUTPUT_TOPICS + KEYFRAME_TOPICS + SMOOTHER_TOPICS
MAX_SIZE = 10_000_000  # no array dimension may claim more than this


def sim_time(msg: dict[str, Any]) -> float | None:
    """A message's simulated time: its ``t``, or its last step's for a batched one (None without)."""
    t = msg.get("t")
    if isinstance(t, float):
        return t
    if isinstance(t, np.ndarray) and t.ndim == 1 and len(t):
        return float(t[-1])
    return None


def keyframe_topic(service: str) -> str:
    """The topic a service publishes its state keyframes on."""
    return KEYFRAME_PREFIX + service


def schema_of(topic: str) -> str:
    """The schema a topic's messages follow: ``status/<service>`` -> status, ``keyframe/<service>`` -> keyframe."""
    if topic.startswith("status/"):
        return "status"
    if topic.startswith(KEYFRAME_PREFIX):
        return "keyframe"
    return topic


class MessageError(ValueError):
    """A rejected message: ``topic`` and ``reason`` say which and why."""

    def __init__(self, topic: str, reason: str) -> None:
        super().__init__(f"{topic}: {reason}")
        self.topic = topic
        self.reason = reason


def _check_field(topic: str, name: str, spec: Any, value: Any, sizes: dict[str, int]) -> None:
    if type(spec) is tuple:
        _check_array(topic, name, spec, value, sizes)
        return
    if spec == ANY:
        return
    if spec == F:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise MessageError(topic, f"field {name!r} must be a number, got {type(value).__name__}")
        if isinstance(value, float) and not math.isfinite(value):
            raise MessageError(topic, f"field {name!r} is not finite")
        return
    if spec == I:
        if isinstance(value, bool) or not isinstance(value, int):
            raise MessageError(topic, f"field {name!r} must be an integer, got {type(value).__name__}")
        if not -(2**62) < value < 2**62:
            raise MessageError(topic, f"field {name!r} is out of range")
        return
    if spec in (S, B, D):
        want = _PY_TYPES[spec]
        if not isinstance(value, want):
            raise MessageError(topic, f"field {name!r} must be {want.__name__}, got {type(value).__name__}")
        return


def _check_array(topic: str, name: str, spec: Any, value: Any, sizes: dict[str, int]) -> None:
    _, dtype, shape, np_dtype = spec
    if not isinstance(value, np.ndarray):
        raise MessageError(topic, f"field {name!r} must be an array, got {type(value).__name__}")
    if value.dtype != np_dtype:
        raise MessageError(topic, f"field {name!r} must have dtype {dtype}, got {value.dtype}")
    if value.ndim != len(shape):
        raise MessageError(topic, f"field {name!r} must have {len(shape)} dimensions, got shape {value.shape}")
    for dim, want_dim in zip(value.shape, shape, strict=True):
        if isinstance(want_dim, int):
            if dim != want_dim:
                raise MessageError(topic, f"field {name!r} has shape {value.shape}, expected {shape}")
        else:
            if dim > MAX_SIZE:
                raise MessageError(topic, f"field {name!r} size {want_dim}={dim} is too large")
            if sizes.setdefault(want_dim, dim) != dim:
                raise MessageError(
                    topic, f"field {name!r} has {want_dim}={dim}, other fields say {want_dim}={sizes[want_dim]}"
                )
    if dtype == "f8" and not np.isfinite(value).all():
        raise MessageError(topic, f"field {name!r} holds NaN or inf")


_PY_TYPES = {S: str, B: bool, D: dict}
# topic -> (allowed field names, [(name, optional, spec)]), array specs with their numpy dtype
_COMPILED: dict[str, tuple[frozenset[str], list[tuple[str, bool, Any]]]] = {}


def _compiled(topic: str) -> tuple[frozenset[str], list[tuple[str, bool, Any]]] | None:
    """The topic's schema prepared once: names split from the optional marker, dtypes built."""
    c = _COMPILED.get(topic)
    if c is None:
        schema = SCHEMAS.get(topic)
        if schema is None:
            return None
        fields = []
        for key, spec in schema.items():
            if isinstance(spec, tuple):
                spec = (*spec, np.dtype("<" + spec[1]))
            fields.append((key.rstrip(OPT), key.endswith(OPT), spec))
        c = _COMPILED[topic] = (frozenset(["seq", *(f[0] for f in fields)]), fields)
    return c


def validate(topic: str, msg: Any) -> dict[str, Any]:
    """Check ``msg`` against the topic's schema; return it or raise :class:`MessageError`."""
    compiled = _compiled(topic)
    if compiled is None:
        raise MessageError(topic, "unknown topic")
    if not isinstance(msg, dict):
        raise MessageError(topic, f"message must be a map, got {type(msg).__name__}")
    seq = msg.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2**62:
        raise MessageError(topic, "missing or invalid 'seq'")
    allowed, fields = compiled
    sizes: dict[str, int] = {}
    for name, optional, spec in fields:
        if name not in msg or (optional and msg[name] is None):
            if optional:
                continue
            raise MessageError(topic, f"missing field {name!r}")
        _check_field(topic, name, spec, msg[name], sizes)
    if len(msg) > len(allowed) or not allowed.issuperset(msg):
        extra = set(msg) - allowed
        raise MessageError(topic, f"unexpected fields {sorted(map(str, extra))}")
    if sizes.get(NONEMPTY.get(topic, ""), 1) < 1:
        raise MessageError(topic, "holds no step: a batch holds at least one")
    either = ONE_OF.get(topic)
    if either is not None and sum(msg.get(name) is not None for name in either) != 1:
        raise MessageError(topic, f"exactly one of {' and '.join(map(repr, either))} must be present")
    return msg


def encode(topic: str, msg: dict[str, Any]) -> bytes:
    """Validate and encode a message for ``topic``. Raises MessageError on a bad message."""
    validate(topic, msg)
    return codec.pack(msg)


def decode(topic: str, data: bytes) -> dict[str, Any]:
    """Decode and validate bytes received on ``topic``. Raises MessageError on any defect."""
    try:
        msg = codec.unpack(bytes(data))
    except codec.DecodeError as exc:
        raise MessageError(topic, str(exc)) from None
    return validate(topic, msg)
