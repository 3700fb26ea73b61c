"""`gipipe.scoring.allocation`: Neyman allocation of reference samples over pixels (pure numpy).

Known answers: the counts add up to the budget, every pixel has the floor, no pixel is above
the cap; away from both the counts are proportional to the weight; that allocation's variance
sum_p U_p / n_p is the Neyman minimum (sum_p sqrt(U_p))^2 / B, below the uniform one; a pixel
the pilot saw as noise-free beside noisy ones still gets a spread.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from gipipe.scoring import allocation as A


def test_counts_add_up_with_floor_and_cap():
    rng = np.random.default_rng(3)
    weight = rng.random((16, 16)) ** 4
    weight[5, 5] = 1e6                               # a firefly
    budget = 64 * weight.size
    counts = A.allocate(weight, budget, weight.shape)
    floor = max(A.MIN_FLOOR_SAMPLES, int(np.ceil(A.FLOOR_FRACTION * 64)))
    cap = int(A.MAX_PIXEL_FACTOR * 64)
    assert counts.dtype == np.int64 and counts.shape == weight.shape
    assert int(counts.sum()) == budget
    assert counts.min() >= floor and counts.max() <= cap
    assert counts[5, 5] == cap                       # the firefly takes no more than the cap
    assert (counts == cap).sum() == 1


def test_counts_follow_the_weight_and_reach_the_neyman_variance():
    rng = np.random.default_rng(4)
    u = rng.random((12, 12)) + 0.5                   # U_p; weights sqrt(U_p)
    budget = 1000 * u.size
    counts = A.allocate(np.sqrt(u), budget, u.shape, floor=2, cap=10 ** 9)
    free = budget - 2 * u.size
    expected = 2 + free * np.sqrt(u) / np.sqrt(u).sum()
    assert np.abs(counts - expected).max() <= 1.0    # largest-remainder rounding only
    variance = float((u / counts).sum())
    neyman = float(np.sqrt(u).sum() ** 2 / budget)
    uniform = float(u.sum() / (budget / u.size))
    assert variance == pytest.approx(neyman, rel=5e-3)
    assert variance < uniform


def test_no_weight_gives_the_floor_alone():
    counts = A.allocate(None, 64 * 100, (10, 10))
    assert (counts == int(np.ceil(A.FLOOR_FRACTION * 64))).all()
    assert (A.allocate(np.zeros((10, 10)), 6400, (10, 10)) == counts).all()


def test_pair_weight_is_the_variance_of_the_delta():
    """sum_p U_p / n is mse_delta's squared standard error with per-pixel variance s^2 / n."""
    from gipipe.scoring import metrics as M

    rng = np.random.default_rng(5)
    a, b = rng.random((8, 8, 3)), rng.random((8, 8, 3))
    spread = rng.random((8, 8, 3)) + 0.1
    mask = rng.random((8, 8)) > 0.3
    n = 37
    u = A.pixel_weight(a - b, spread, mask)
    _, se = M.mse_delta(a, b, (a + b) / 2, spread ** 2 / n, mask)
    assert float(u.sum() / n) == pytest.approx(se ** 2, rel=1e-9)
    assert not u[~mask].any()


def test_pilot_spread_fills_a_pixel_whose_rare_events_the_pilot_missed():
    variance = np.full((5, 5), 0.01)
    variance[2, 2] = 0.0
    spread = A.pilot_spread(variance, 32)
    assert spread[2, 2] > 0.5 * np.sqrt(0.32)
    assert np.allclose(spread[0, 0], np.sqrt(0.32))


def test_decided_variance_and_lambda():
    # significant at z 3: |delta| = 0.3 decides at SE 0.1
    assert A.decided_variance(0.3, 10.0, 10.3, 3.0, 0.0, 0.0) == pytest.approx(0.01)
    # equivalent: tolerance 0.1, |delta| 0.02 -> SE (0.1 - 0.02) / 2
    assert A.decided_variance(0.02, 10.0, 10.0, 3.0, 0.01, 0.0) == pytest.approx(0.04 ** 2)
    # lambda is capped at MAX_LAMBDA_GAIN / Var
    assert A.question_lambda(0.0, 1.0) == pytest.approx(A.MAX_LAMBDA_GAIN)
    assert A.question_lambda(0.0, 0.0) == 0.0
    for broken in ((math.inf, 1.0), (0.0, math.nan)):
        with pytest.raises(ValueError, match="non-finite"):
            A.question_lambda(*broken)
