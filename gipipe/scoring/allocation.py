"""Where the reference's next samples go: Neyman allocation over pixels, from the questions a
ranking still asks (``gipipe score --until-resolved``, docs/scoring.md).

The standard error of a pair's delta (`gipipe.scoring.metrics.mse_delta`) is
Var(delta) = 4 sum_p (sum_c |a_pc - b_pc| s_pc)^2 / (n_p N^2), with s_pc the per-sample spread
of the reference at pixel p, channel c, n_p its samples and N the pixel channels of the region;
a debiased MSE's (`gipipe.scoring.metrics.mse_debiased`) has the same form with |x - r| (its
quadratic term is left out: it is small wherever the MSE is worth resolving). So each question k has
a per-pixel weight U_kp and Var_k = sum_p U_kp / n_p. For one question and a budget of B samples
the variance is smallest with n_p proportional to sqrt(U_kp) (Neyman allocation). For several,
minimising sum_k lambda_k Var_k gives n_p proportional to sqrt(sum_k lambda_k U_kp); here
lambda_k = 1 / T_k, T_k the variance at which question k is decided (`decided_variance`), so the
allocation minimises the sum of each question's variance relative to what deciding it needs:
the nearly tied pairs, which need the smallest variance, get most of the samples. lambda_k is
capped at `MAX_LAMBDA_GAIN` / Var_k, so a question that no budget in sight can decide (a true
tie, a debiased MSE near 0) does not take every sample.

`allocate` turns the per-pixel weight into integer counts: a floor on every pixel (keeps each
pixel's variance estimate defined, and keeps pixels that no open question weighs from
starving), the rest in proportion to the weight, no pixel above `MAX_PIXEL_FACTOR` times the
batch's mean (a firefly's huge spread must not attract the whole budget), largest remainders
rounded up so the counts add up to the budget exactly. Pure numpy; deterministic.
"""
from __future__ import annotations

import math

import numpy as np

# lambda_k <= MAX_LAMBDA_GAIN / Var_k: no question asks for more than sqrt(64) = 8x its present
# standard error in one batch's weighting (a true tie's |delta| ~ 0 would otherwise set T ~ 0).
MAX_LAMBDA_GAIN = 64.0
# Every pixel gets at least this fraction of the batch's mean samples per pixel (and at least
# MIN_FLOOR_SAMPLES): the variance estimate of every pixel stays defined (>= 2 samples), and a
# pixel that the pilot saw as noise-free (spread 0 in 32 samples) still gets samples.
FLOOR_FRACTION = 1.0 / 8.0
MIN_FLOOR_SAMPLES = 2
# No pixel gets more than 32x the batch's mean samples per pixel (a share of 32 / pixels of the
# batch): a firefly's spread, or one pixel of a nearly tied pair, cannot take the batch.
MAX_PIXEL_FACTOR = 32.0


def pilot_spread(variance_of_mean: np.ndarray, samples: int) -> np.ndarray:
    """The per-sample spread s_p from a pilot's variance of the mean (``samples`` per pixel):
    sqrt(samples V), each pixel's variance raised to at least the mean over its 3x3
    neighbourhood. A pilot of a few dozen samples sees no spread in a pixel whose rare events
    it missed (an AO pixel that is 0.9 on average, all 32 samples 1), and Neyman allocation
    would then leave that pixel at the floor; light transport's variance is spatially
    coherent, so the neighbours' says more than zero. (Only the allocation reads this: the
    estimates never do.) variance_of_mean: (h, w) or (h, w, 3); returns the same shape."""
    per_sample = np.maximum(np.asarray(variance_of_mean, np.float64), 0.0) * samples
    padded = np.pad(per_sample, [(1, 1), (1, 1)] + [(0, 0)] * (per_sample.ndim - 2),
                    mode="edge")
    h, w = per_sample.shape[:2]
    around = sum(padded[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)) / 9.0
    return np.sqrt(np.maximum(per_sample, around))


def pixel_weight(difference: np.ndarray, spread: np.ndarray, mask=None) -> np.ndarray:
    """U_p = 4 (sum_c |difference_pc| spread_pc)^2 / N^2 over ``mask`` (0 outside), N the pixel
    channels in the mask: Var = sum_p U_p / n_p. difference, spread: (h, w) or (h, w, 3);
    mask: (h, w) bool or None (every pixel). Returns (h, w) float64."""
    d = np.abs(np.asarray(difference, np.float64)) * np.asarray(spread, np.float64)
    if d.ndim == 3:
        channels, d = d.shape[2], d.sum(axis=2)
    else:
        channels = 1
    keep = np.ones(d.shape, bool) if mask is None else np.asarray(mask, bool)
    count = int(keep.sum()) * channels
    if count == 0:
        return np.zeros(d.shape)
    return np.where(keep, 4.0 * d * d / float(count) ** 2, 0.0)


def decided_variance(delta: float, mse_a: float, mse_b: float, z_threshold: float,
                     equivalence_rel: float, equivalence_abs: float) -> float:
    """T: the variance of a pair's delta at which it is decided, the larger of (|delta| / z)^2
    (significant) and ((tolerance - |delta|) / 2)^2 (equivalent: |delta| + 2 SE < tolerance)."""
    tolerance = equivalence_rel * max(abs(mse_a), abs(mse_b)) + equivalence_abs
    significant = (abs(delta) / z_threshold) ** 2
    equivalent = ((tolerance - abs(delta)) / 2.0) ** 2 if tolerance > abs(delta) else 0.0
    return max(significant, equivalent)


def question_lambda(decided_var: float, variance: float) -> float:
    """lambda_k = 1 / max(T_k, Var_k / MAX_LAMBDA_GAIN); 0 when both are 0 (nothing to ask).
    A non-finite T or Var (an error that overflowed upstream) raises: no weight stands for it."""
    # Both checked, not their max: max(0.0, nan) is 0.0, which would hide a NaN variance.
    if not (math.isfinite(decided_var) and math.isfinite(variance)):
        raise ValueError(f"question_lambda: non-finite input (decided variance {decided_var}, "
                         f"variance {variance})")
    bound = max(decided_var, variance / MAX_LAMBDA_GAIN)
    return 1.0 / bound if bound > 0 else 0.0


def combined_weight(questions) -> np.ndarray | None:
    """sqrt(sum_k lambda_k U_kp) over ``questions`` ((lambda, U) pairs); None for none."""
    total = None
    for lam, weight in questions:
        if lam > 0:
            total = lam * weight if total is None else total + lam * weight
    return None if total is None else np.sqrt(np.maximum(total, 0.0))


def allocate(weight: np.ndarray | None, budget: int, shape: tuple[int, int],
             floor: int | None = None, cap: int | None = None) -> np.ndarray:
    """Integer samples per pixel adding up to ``budget`` (module doc): ``floor`` on every pixel
    (default `FLOOR_FRACTION` of the mean, at least `MIN_FLOOR_SAMPLES`), the rest in
    proportion to ``weight`` ((h, w), >= 0; None or all zero: the floor alone, fewer than
    ``budget``), no pixel above ``cap`` (default `MAX_PIXEL_FACTOR` x the mean; when the
    weighted pixels all reach it, the rest of the budget is not spent). Returns (h, w) int64."""
    pixels = int(np.prod(shape))
    mean = budget / pixels
    if floor is None:
        floor = max(MIN_FLOOR_SAMPLES, int(math.ceil(FLOOR_FRACTION * mean)))
    if cap is None:
        cap = max(floor, int(MAX_PIXEL_FACTOR * mean))
    counts = np.full(shape, floor, np.float64)
    rest = budget - floor * pixels
    if weight is None or rest <= 0:
        return counts.astype(np.int64)
    weight = np.asarray(weight, np.float64)
    if not np.all(np.isfinite(weight)):
        # The weights come from finite images and variances (Backend.render refuses any
        # other), so a NaN or Inf here is a bug upstream: say so rather than starve the pixel.
        raise ValueError(f"allocate: {int(np.count_nonzero(~np.isfinite(weight)))} non-finite "
                         "pixel weight(s)")
    weight = np.maximum(weight, 0.0)
    if not weight.any():
        return counts.astype(np.int64)
    # water-filling: share the rest by weight; pixels that reach the cap keep the cap and the
    # others share what is left (at most one pass per capped pixel group, bounded here)
    free = np.ones(shape, bool)
    for _ in range(64):
        share = np.where(free, weight, 0.0)
        total = share.sum()
        if total <= 0:
            break
        room = rest - (counts[~free] - floor).sum()
        extra = room * share / total
        over = free & (floor + extra > cap)
        if not over.any():
            counts = np.where(free, floor + extra, counts)
            break
        counts[over] = cap
        free &= ~over
    whole = np.floor(counts)
    missing = int(round(counts.sum() - whole.sum()))
    if missing > 0:   # largest remainders first (ties in pixel order): deterministic
        remainder = np.where(whole < cap, counts - whole, -1.0).ravel()
        order = np.argsort(-remainder, kind="stable")[:missing]
        flat = whole.ravel()
        flat[order] += 1
        whole = flat.reshape(shape)
    return whole.astype(np.int64)
