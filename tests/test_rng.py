"""``rng.StepSeed`` against NumPy's SeedSequence: the same words, so ``step_rng`` draws the same
streams as ``np.random.default_rng([seed, stream, step])`` (every recording depends on it)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmslam.common.rng import StepSeed, step_rng


def _cases() -> list[tuple[int, ...]]:
    rng = np.random.default_rng(2026)
    fixed = [(1, 3, 5), (0, 0, 0), (0,), (2**32 - 1, 7, 2**33 + 5), (123456789012345, 1, 0), (2**64 + 3, 2, 1)]
    triples = [tuple(int(x) for x in rng.integers(0, 2**40, 3)) for _ in range(300)]
    small = [tuple(int(x) for x in rng.integers(0, 2**20, k)) for k in (1, 2, 4, 5, 9) for _ in range(40)]
    return fixed + triples + small


@pytest.mark.parametrize(("n_words", "dtype"), [(4, np.uint64), (8, np.uint32), (3, np.uint32), (5, np.uint64)])
def test_step_seed_words_equal_seed_sequences(n_words, dtype):
    for values in _cases():
        want = np.random.SeedSequence(list(values)).generate_state(n_words, dtype)
        got = StepSeed(values).generate_state(n_words, dtype)
        assert got.dtype == want.dtype and np.array_equal(got, want), values


def test_step_rng_draws_default_rngs_stream():
    for seed, stream, step in [(1, 3, 5), (7, 1, 0), (2**40 + 1, 6, 17382)]:
        a = np.random.default_rng([seed, stream, step])
        b = step_rng(seed, stream, step)
        assert np.array_equal(a.standard_normal(64), b.standard_normal(64))
        assert np.array_equal(a.random(9), b.random(9))
        assert np.array_equal(a.integers(0, 1000, 9), b.integers(0, 1000, 9))
        for _ in range(2):  # spawned children, twice: the second call continues the numbering
            for ca, cb in zip(a.spawn(3), b.spawn(3), strict=True):
                assert np.array_equal(ca.standard_normal(8), cb.standard_normal(8))


def test_negative_values_are_refused_as_numpy_does():
    with pytest.raises(ValueError):
        np.random.SeedSequence([-1])
    with pytest.raises(ValueError, match="non-negative"):
        StepSeed((1, -1, 0))
