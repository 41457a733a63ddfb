"""learner/rate_limiter.py: the samples-per-insert rule against numbers worked out by hand."""

import pytest

from learner.rate_limiter import RateLimit, can_sample, inserts_needed, samples_allowed


def test_nothing_before_the_warm_up_size():
    limit = RateLimit(samples_per_insert=4.0, min_steps_to_sample=100, tolerance=64)
    assert samples_allowed(limit, inserted=99, sampled=0) == 0
    assert not can_sample(limit, inserted=99, sampled=0, n=1)
    # at exactly 100 steps only the tolerance is available: 4 * (100 - 100) + 64 - 0 = 64
    assert samples_allowed(limit, inserted=100, sampled=0) == 64
    assert can_sample(limit, inserted=100, sampled=0, n=64)
    assert not can_sample(limit, inserted=100, sampled=0, n=65)


def test_ratio_with_tolerance():
    limit = RateLimit(samples_per_insert=8.0, min_steps_to_sample=1000, tolerance=32)
    # 1200 steps inserted: 8 * 200 + 32 = 1632 samples in all; 50 updates of 32 rows = 1600 taken
    assert samples_allowed(limit, inserted=1200, sampled=1600) == 32
    assert can_sample(limit, 1200, 1600, n=32)
    assert not can_sample(limit, 1200, 1632, n=32)  # one more batch needs 4 more steps: 8 * 4 = 32
    assert can_sample(limit, 1204, 1632, n=32)
    assert samples_allowed(limit, inserted=1200, sampled=5000) == 0  # far ahead: never negative


def test_fractional_ratio_rounds_down_exactly():
    limit = RateLimit(samples_per_insert=0.1, min_steps_to_sample=1)
    # 0.1 * 30 = 3.0000000000000004 or 2.9999999999999996 in floats: 3 either way
    assert samples_allowed(limit, inserted=31, sampled=0) == 3
    assert samples_allowed(limit, inserted=30, sampled=0) == 2


@pytest.mark.parametrize("sampled, n", [(0, 32), (1600, 32), (1632, 32), (10_000, 64), (0, 1)])
def test_inserts_needed_is_the_first_insert_count_that_allows(sampled, n):
    limit = RateLimit(samples_per_insert=8.0, min_steps_to_sample=1000, tolerance=32)
    need = inserts_needed(limit, sampled, n)
    assert can_sample(limit, need, sampled, n)
    assert need == limit.min_steps_to_sample or not can_sample(limit, need - 1, sampled, n)


def test_inserts_needed_by_hand():
    limit = RateLimit(samples_per_insert=8.0, min_steps_to_sample=1000, tolerance=32)
    assert inserts_needed(limit, sampled=1632, n=32) == 1204  # (1632 + 32 - 32) / 8 = 204 past the warm-up
    assert inserts_needed(limit, sampled=0, n=16) == 1000  # within the tolerance: the warm-up size alone


@pytest.mark.parametrize("kwargs", [
    dict(samples_per_insert=0.0), dict(samples_per_insert=-1.0), dict(samples_per_insert=float("inf")),
    dict(samples_per_insert=1.0, min_steps_to_sample=0), dict(samples_per_insert=1.0, min_steps_to_sample=True),
    dict(samples_per_insert=1.0, tolerance=-1.0), dict(samples_per_insert=1.0, tolerance=float("nan")),
])
def test_invalid_limits_are_refused(kwargs):
    with pytest.raises(ValueError):
        RateLimit(**kwargs)
