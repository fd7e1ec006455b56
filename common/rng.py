"""Per-step random generators, so one step's draws can never shift another's (docs/architecture.md, "Determinism").

``step_rng(seed, stream, step)`` depends only on its three numbers: the simulator's noise depends
on the seed alone, never on the filter variant or the particle count, and a resumed service draws
exactly what an uninterrupted one would have.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.random.bit_generator import ISpawnableSeedSequence

SIM_CONTROL = 1
SIM_SCAN = 2
POSE_PREDICT = 3
POSE_SCAN = 4
POSE_RESAMPLE = 5
MAPPER = 6
SIM_DETECTION = 7  # missed detections and clutter (scenarios that have them)


def step_rng(seed: int, stream: int, step: int) -> np.random.Generator:
    """A fresh generator for (seed, stream, step): ``np.random.default_rng([seed, stream, step])``,
    the same stream, seeded through ``StepSeed`` (about a quarter of ``SeedSequence``'s cost)."""
    return np.random.Generator(np.random.PCG64(StepSeed((int(seed), int(stream), int(step)))))


# --- SeedSequence's hash, compiled -----------------------------------------------------------
# NumPy's SeedSequence (after M. E. O'Neill's seed_seq) costs about 20 µs, most of it Python
# around four 32-bit words; the simulator and the filters make one per step or scan. ``StepSeed``
# computes the same words (tests/test_rng.py compares them with NumPy's) for a PCG64 to take.

_INIT_A, _MULT_A = 0x43B0D7E5, 0x931E8875
_INIT_B, _MULT_B = 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_POOL = 4


@njit(cache=True)
def _pool(entropy: np.ndarray) -> np.ndarray:
    """SeedSequence's entropy pool (4 words) from the assembled entropy (uint32 words)."""
    mask = np.uint64(0xFFFFFFFF)
    pool = np.zeros(_POOL, dtype=np.uint64)  # uint32 values held in uint64, masked after each product
    h = np.uint64(_INIT_A)

    def hashmix(value: np.uint64, h: np.uint64) -> tuple[np.uint64, np.uint64]:
        value = value ^ h
        h = (h * np.uint64(_MULT_A)) & mask
        value = (value * h) & mask
        return value ^ (value >> np.uint64(16)), h

    def mix(x: np.uint64, y: np.uint64) -> np.uint64:
        r = (np.uint64(_MIX_L) * x - np.uint64(_MIX_R) * y) & mask
        return r ^ (r >> np.uint64(16))

    n = entropy.shape[0]
    for i in range(_POOL):
        pool[i], h = hashmix(np.uint64(entropy[i]) if i < n else np.uint64(0), h)
    for i_src in range(_POOL):
        for i_dst in range(_POOL):
            if i_src != i_dst:
                v, h = hashmix(pool[i_src], h)
                pool[i_dst] = mix(pool[i_dst], v)
    for i_src in range(_POOL, n):
        for i_dst in range(_POOL):
            v, h = hashmix(np.uint64(entropy[i_src]), h)
            pool[i_dst] = mix(pool[i_dst], v)
    return pool


@njit(cache=True)
def _state(pool: np.ndarray, n_words: int) -> np.ndarray:
    """SeedSequence.generate_state's 32-bit words from the pool."""
    mask = np.uint64(0xFFFFFFFF)
    out = np.zeros(n_words, dtype=np.uint32)
    h = np.uint64(_INIT_B)
    for i in range(n_words):
        v = pool[i % _POOL] ^ h
        h = (h * np.uint64(_MULT_B)) & mask
        v = (v * h) & mask
        out[i] = np.uint32(v ^ (v >> np.uint64(16)))
    return out


def _words(values: tuple[int, ...]) -> np.ndarray:
    """Non-negative integers as SeedSequence assembles them: each in 32-bit words, low word first."""
    if all(0 <= v <= 0xFFFFFFFF for v in values):
        return np.array(values, dtype=np.uint32)
    words: list[int] = []
    for v in values:
        if v < 0:
            raise ValueError(f"seed values must be non-negative, got {v}")
        words.append(v & 0xFFFFFFFF)
        v >>= 32
        while v:
            words.append(v & 0xFFFFFFFF)
            v >>= 32
    return np.array(words, dtype=np.uint32)


class StepSeed(ISpawnableSeedSequence):
    """``SeedSequence(values)`` for a tuple of non-negative integers, reduced to what a bit
    generator asks of it: ``generate_state``, bit for bit NumPy's, and ``spawn`` (NumPy's own
    children, as ``Generator.spawn`` would make them)."""

    def __init__(self, values: tuple[int, ...]) -> None:
        self.values = values
        self.pool = _pool(_words(values))
        self.n_children_spawned = 0

    def spawn(self, n_children: int) -> list[np.random.SeedSequence]:
        start = self.n_children_spawned
        self.n_children_spawned += n_children
        return [np.random.SeedSequence(list(self.values), spawn_key=(i,)) for i in range(start, start + n_children)]

    def generate_state(self, n_words: int, dtype: type = np.uint32) -> np.ndarray:
        if dtype is np.uint64 or np.dtype(dtype) == np.uint64:  # PCG64 asks for uint64
            return _state(self.pool, 2 * n_words).view(np.uint64)  # low word first, as NumPy's on x86-64
        if np.dtype(dtype) == np.uint32:
            return _state(self.pool, n_words)
        raise ValueError(f"StepSeed gives uint32 or uint64 words, not {np.dtype(dtype)}")
