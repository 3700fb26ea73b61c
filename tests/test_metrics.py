"""Analytic tests of gipipe.scoring.metrics: known inputs with known answers, then the two image
gates on constructed deterministic and (seeded) Monte Carlo images."""
from __future__ import annotations

import math

import numpy as np
import pytest

import gipipe  # noqa: F401  (sets up drjit's LLVM before anything else)
from gipipe.scoring import metrics as M

RNG_SEED = 20261213


@pytest.fixture
def rng():
    return np.random.default_rng(RNG_SEED)


@pytest.fixture(params=["ao", "beauty"])
def pair(request, rng):
    """(aov, reference) with an (h, w) image for AO and (h, w, 3) radiance otherwise."""
    shape = (24, 32) if request.param == "ao" else (24, 32, 3)
    scale = 1.0 if request.param == "ao" else 5.0
    return request.param, rng.uniform(0.05, 0.95, shape) * scale


def test_identical_images_score_perfectly(pair):
    aov, y = pair
    values = M.score_image(y, y, aov)
    for name in ("mse", "rmse", "relmse", "smape"):
        assert values[name] == 0.0
    assert values["psnr"] == math.inf
    assert values["ssim"] == pytest.approx(1.0, abs=1e-12)
    mode = M.flip_mode(aov)
    for key in ("", "_q1", "_median", "_q3"):
        assert values[f"flip_{mode}{key}"] == 0.0


def test_constant_offset_gives_known_values(pair):
    aov, y = pair
    d = 0.1
    x = y + d
    assert M.mse(x, y) == pytest.approx(d * d, rel=1e-12)
    assert M.rmse(x, y) == pytest.approx(d, rel=1e-12)
    assert M.relmse(x, y) == pytest.approx(0.5 * np.mean(d * d / (y * y + 0.01)), rel=1e-12)
    assert M.smape(x, y) == pytest.approx(np.mean(d / (np.abs(x) + np.abs(y) + 0.01)), rel=1e-12)
    peak = 1.0 if aov == "ao" else y.max()
    assert M.psnr(x, y) == pytest.approx(10 * math.log10(peak ** 2 / d ** 2), rel=1e-12)
    values = M.score_image(x, y, aov)
    assert values["mse"] == pytest.approx(d * d, rel=1e-12)
    assert 0 < values[f"flip_{M.flip_mode(aov)}"] < 1
    assert values["ssim"] < 1.0


def test_analytic_values_on_tiny_arrays():
    y = np.array([[0.0, 1.0], [2.0, 3.0]])
    x = np.array([[1.0, 1.0], [2.0, 1.0]])
    assert M.mse(x, y) == pytest.approx((1 + 4) / 4)
    assert M.relmse(x, y) == pytest.approx(0.5 * (1 / 0.01 + 4 / 9.01) / 4)
    assert M.smape(x, y) == pytest.approx((1 / 1.01 + 2 / 4.01) / 4)
    assert M.psnr(x, y, peak=2.0) == pytest.approx(10 * math.log10(4 / 1.25))


def test_psnr_scales_with_twenty_log_of_error(rng):
    y = rng.uniform(0, 1, (16, 16))
    assert M.psnr(y + 0.01, y) - M.psnr(y + 0.1, y) == pytest.approx(20.0, rel=1e-9)


def test_ssim_decreases_with_noise(rng):
    y = rng.uniform(0.2, 0.8, (32, 32))
    small = M.ssim(y + rng.normal(0, 0.01, y.shape), y)
    large = M.ssim(y + rng.normal(0, 0.2, y.shape), y)
    assert 1.0 > small > large


def test_flip_grows_with_error_and_quartiles_are_ordered(rng):
    y = rng.uniform(0.2, 0.6, (32, 32, 3))
    low = M.flip_statistics(M.flip_map(y * 1.02, y, "hdr"))
    high = M.flip_statistics(M.flip_map(y * 1.5, y, "hdr"))
    assert 0 < low["mean"] < high["mean"] <= 1
    assert high["q1"] <= high["median"] <= high["q3"]


def test_weighted_percentile_weights_values_by_themselves():
    # mass 1 + 1 + 2 = 4; half the mass (2) is reached at the second value.
    assert M.weighted_percentile(np.array([1.0, 1.0, 2.0]), 0.5) == 1.0
    assert M.weighted_percentile(np.array([1.0, 1.0, 2.0]), 0.75) == 2.0
    assert M.weighted_percentile(np.zeros(5), 0.5) == 0.0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_is_rejected(bad):
    y = np.ones((8, 8))
    x = y.copy()
    x[3, 4] = bad
    with pytest.raises(M.MetricError, match="NaN/Inf"):
        M.mse(x, y)
    with pytest.raises(M.MetricError, match="NaN/Inf"):
        M.score_image(y, x, "ao")


def test_mismatched_shapes_and_empty_masks_are_rejected():
    with pytest.raises(M.MetricError, match="differ in shape"):
        M.mse(np.ones((4, 4)), np.ones((4, 5)))
    with pytest.raises(M.MetricError, match="no pixel"):
        M.mse(np.ones((4, 4)), np.ones((4, 4)), mask=np.zeros((4, 4), bool))


def test_mask_restricts_the_statistic():
    y = np.zeros((10, 10))
    x = y.copy()
    x[:, :5] = 1.0
    mask = np.zeros((10, 10), bool)
    mask[:, :5] = True
    assert M.mse(x, y, mask) == 1.0
    assert M.mse(x, y, ~mask) == 0.0
    assert M.mse(x, y) == 0.5


def test_edge_band_around_a_depth_step():
    depth = np.full((20, 20), 10.0)
    depth[:, 10:] = 2.0  # a silhouette between columns 9 and 10
    band = M.edge_band(depth, k=2)
    expected = np.zeros((20, 20), bool)
    expected[:, 7:13] = True  # columns 9, 10 and two more on each side
    np.testing.assert_array_equal(band, expected)


def test_edge_band_sees_background_and_ignores_smooth_slopes():
    rows = np.linspace(5.0, 6.0, 16)[:, None]
    depth = np.repeat(rows, 16, axis=1)  # a gentle slope: 0.4% per pixel
    assert not M.edge_band(depth, k=1).any()
    depth[:, 12:] = np.inf  # background
    band = M.edge_band(depth, k=0)
    assert band[:, 11].all() and band[:, 12].all() and not band[:, :11].any()


def test_error_maps():
    y = np.array([[0.0, 1.0]])
    x = np.array([[0.5, 0.5]])
    maps = M.error_maps(x, y)
    np.testing.assert_allclose(maps["error_abs"], [[0.5, 0.5]])
    np.testing.assert_allclose(maps["error_rel"], [[0.5 / 0.01, 0.5 / 1.01]], rtol=1e-6)


# --------------------------------------------------------------------------------------------
# Gates
# --------------------------------------------------------------------------------------------

def test_blender_gate_pass_and_fail(rng):
    y = rng.uniform(0, 1, (50, 50, 3))
    x = y.copy()
    x.reshape(-1, 3)[:25, 1] += 0.02  # 1% of the pixels over threshold: still passes
    assert M.blender_gate(x, y).passed
    x.reshape(-1, 3)[25:26, 0] += 0.02  # one pixel more: fails
    result = M.blender_gate(x, y)
    assert not result.passed and result.fraction == pytest.approx(26 / 2500)
    assert M.blender_gate(y + 0.015, y).passed  # everywhere under the threshold


def _monte_carlo(truth: np.ndarray, spp: int, rng, bias: float = 0.0):
    """A pixel-mean estimate from ``spp`` exponential samples of mean ``truth`` (+ bias), and the
    variance of that mean estimated from the same samples."""
    samples = rng.exponential(truth[..., None], size=truth.shape + (spp,)) + bias
    return samples.mean(axis=-1), samples.var(axis=-1, ddof=1) / spp


def test_mitsuba_gate_accepts_independent_estimates_of_the_same_image(rng):
    truth = rng.uniform(0.2, 1.0, (40, 40))
    a, var_a = _monte_carlo(truth, 256, rng)
    b, var_b = _monte_carlo(truth, 256, rng)
    result = M.mitsuba_gate(a, b, var_a, var_b)
    assert result.passed, result.detail


def test_mitsuba_gate_rejects_a_biased_estimate(rng):
    truth = rng.uniform(0.2, 1.0, (40, 40))
    a, var_a = _monte_carlo(truth, 256, rng)
    b, var_b = _monte_carlo(truth, 256, rng, bias=0.5)  # ~ 10 standard errors off
    result = M.mitsuba_gate(b, a, var_b, var_a)
    assert not result.passed, result.detail
    assert result.fraction < 0.5


def test_mitsuba_gate_zero_variance_needs_equality():
    y = np.ones((10, 10))
    assert M.mitsuba_gate(y, y).passed
    assert not M.mitsuba_gate(y + 1e-6, y).passed
    with pytest.raises(M.MetricError, match="negative variance"):
        M.mitsuba_gate(y, y, -np.ones_like(y))


def test_compare_estimates_passes_independent_estimates_at_every_seed():
    """Over 20 seeds of two independent 64-spp estimates, no pixel is an outlier in more than
    one seed (family-wise level 1 %) and the pooled z stays within 3.5."""
    outliers, pooled = [], []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        truth = rng.uniform(0.2, 1.0, (24, 24, 3))
        a, var_a = _monte_carlo(truth, 64, rng)
        b, var_b = _monte_carlo(truth, 64, rng)
        result = M.compare_estimates(a, b, var_a, var_b, 64, 64)
        outliers.append(result.outlier_fraction)
        pooled.append(np.max(np.abs(result.pooled_z)))
    assert sum(f > 0 for f in outliers) <= 1 and max(outliers) <= 1 / 576, outliers
    assert max(pooled) < 3.5, pooled


def test_compare_estimates_of_a_constant_emitter_differing_by_round_off_is_finite():
    """Pixel-centre sampling gives an emitter's pixel the variance 0, and another vector
    width's float32 sum moves its mean by an ulp or two: no outlier, a small finite z."""
    le = np.full((8, 8, 3), 17.5, np.float32)
    moved = np.nextafter(np.nextafter(le, np.float32(np.inf)), np.float32(np.inf))
    zero = np.zeros_like(le)
    result = M.compare_estimates(moved, le, zero, zero, 256, 256)
    assert result.outlier_fraction == 0.0
    assert np.all(np.isfinite(result.pooled_z)) and np.max(np.abs(result.pooled_z)) < 3
    # ... while a real change of the light is seen by both tests.
    brighter = M.compare_estimates(le * np.float32(1.001), le, zero, zero, 256, 256)
    assert brighter.outlier_fraction == 1.0


def test_compare_estimates_isolates_stray_pixels_and_pools_a_small_bias(rng):
    truth = rng.uniform(0.2, 1.0, (48, 48))
    a, var_a = _monte_carlo(truth, 256, rng)
    b, var_b = _monte_carlo(truth, 256, rng)
    stray = a.copy()
    stray[np.arange(6), np.arange(6)] = 5.0    # rays through a crease that hit another wall
    result = M.compare_estimates(stray, b, var_a, var_b, 256, 256)
    assert result.outliers[np.arange(6), np.arange(6)].all()
    assert result.outlier_fraction == 6 / 48 ** 2
    assert abs(result.pooled_z[0]) < 3.5          # the stray pixels left out of the pooled sum
    # A bias of 1.5 % of every pixel: no pixel on its own, the pooled z far over any threshold.
    biased = M.compare_estimates(a * 1.015, b, var_a * 1.015 ** 2, var_b, 256, 256)
    assert biased.outlier_fraction < 0.01 and biased.pooled_z[0] > 6


def test_compare_estimates_welch_widens_the_test_at_few_samples(rng):
    """At 4 samples a pixel's variance is itself a rough estimate: Welch's t (3-6 degrees of
    freedom) flags fewer pixels than a z-test of the same numbers."""
    truth = rng.uniform(0.2, 1.0, (40, 40))
    a, var_a = _monte_carlo(truth, 4, rng)
    b, var_b = _monte_carlo(truth, 4, rng)
    welch = M.compare_estimates(a, b, var_a, var_b, 4, 4)
    z_test = M.compare_estimates(a, b, var_a, var_b)
    assert welch.outlier_fraction < z_test.outlier_fraction
    assert welch.outlier_fraction <= 0.0025
    with pytest.raises(M.MetricError, match="negative variance"):
        M.compare_estimates(a, b, -var_a, var_b)


def test_hdr_flip_survives_black_and_uniform_references():
    # flip-evaluator aborts the process on a black HDR reference unless gipipe steps in.
    black = np.zeros((16, 16, 3))
    lit = np.full((16, 16, 3), 0.5)
    assert np.all(M.flip_map(black, black, "hdr") == 0)
    assert M.flip_map(lit, black, "hdr").mean() > 0.1      # light where there should be none
    assert M.flip_map(black, lit, "hdr").mean() > 0.1
    assert np.all(M.flip_map(lit, lit, "hdr") == 0)        # uniform: start == stop exposure
    tiny = np.full((16, 16, 3), 1e-9)
    assert np.isfinite(M.flip_map(lit, tiny, "hdr")).all()


# --------------------------------------------------------------------------------------------
# Leak: indirect light on surfaces the reference sees dark
# --------------------------------------------------------------------------------------------

def _two_rooms(dark_value: float = 0.0, shape=(24, 32)):
    """(reference indirect (h, w, 3), surfaces (h, w)): the left half lit at 1.0, the right half
    at ``dark_value``, the top row background (black, not a surface)."""
    h, w = shape
    reference = np.zeros((h, w, 3))
    reference[:, : w // 2] = 1.0
    reference[:, w // 2:] = dark_value
    surfaces = np.ones(shape, bool)
    surfaces[0] = False
    reference[0] = 0.0
    return reference, surfaces


def test_leak_is_the_mean_indirect_over_the_dark_room():
    reference, surfaces = _two_rooms()
    test = reference.copy()
    test[1:, 16:] = (0.2, 0.25, 0.3)            # light leaked into the dark room, mean 0.25
    test[0] = 5.0                               # the background is never part of the region
    values = M.leak_metrics(test, reference, surfaces)
    assert values["leak"] == pytest.approx(0.25, rel=1e-12)
    # The reference's mean over the surfaces is 0.5 (half lit at 1, half at 0).
    assert values["leak_rel"] == pytest.approx(0.25 / 0.5, rel=1e-12)
    dark, mean = M.dark_region(reference, surfaces)
    assert mean == pytest.approx(0.5, rel=1e-12)
    # The room less its rim: column 16's neighbours in column 15 are lit.
    np.testing.assert_array_equal(dark, surfaces & (np.arange(32) >= 17)[None, :])
    # A backend that matches the reference leaks nothing.
    assert M.leak_metrics(reference, reference, surfaces) == {"leak": 0.0, "leak_rel": 0.0}


def test_dark_means_below_the_fraction_of_the_stage_mean():
    # The surfaces' mean is about 0.5 (a little more with the dim half's own light): a dim half
    # just under 1 % of it is dark, just over is not.
    for dim, dark in ((0.0049, True), (0.0052, False)):
        reference, surfaces = _two_rooms(dim)
        mean = reference[surfaces].mean()
        assert (dim < M.LEAK_DARK_FRACTION * mean) == dark
        assert (M.dark_region(reference, surfaces) is not None) == dark
    # A backend that draws the dim half exactly leaks less than the fraction of the mean, so a
    # leak_rel above it cannot be real light.
    reference, surfaces = _two_rooms(0.0049)
    assert M.leak_metrics(reference, reference, surfaces)["leak_rel"] < M.LEAK_DARK_FRACTION


def test_no_rooms_no_leak():
    lit = np.full((24, 32, 3), 0.7)
    surfaces = np.ones((24, 32), bool)
    assert M.leak_metrics(lit, lit, surfaces) == {}                  # nothing dark
    black = np.zeros((24, 32, 3))
    assert M.leak_metrics(lit, black, surfaces) == {}                # no indirect anywhere
    reference, surfaces = _two_rooms()
    assert M.leak_metrics(lit, reference, None) == {}                # no surfaces known
    # A dark crease, not a room: under LEAK_MIN_PIXELS dark pixels, or under LEAK_MIN_SHARE of
    # the surfaces (counted after the rim, see below).
    crease = lit.copy()
    crease[5:10, 5:11] = 0.0                                         # 3x4 without its rim
    assert M.leak_metrics(lit, crease, surfaces) == {}
    crease[5:11, 5:11] = 0.0                                         # 4x4
    assert set(M.leak_metrics(lit, crease, surfaces)) == {"leak", "leak_rel"}
    big = np.full((100, 100, 3), 0.7)
    big[:11, :20] = 0.0                  # 10 x 19 = 190 of 10 000 (the image border is no rim)
    assert M.leak_metrics(big, big, np.ones((100, 100), bool)) == {}
    big[:11, :22] = 0.0                                              # 210: over 2 %
    assert M.leak_metrics(big, big, np.ones((100, 100), bool))["leak"] == 0.0


def test_a_lone_unlucky_pixel_is_no_room():
    """A lit pixel whose few reference paths all missed (exactly 0) is not dark: the whole 3x3
    neighbourhood must be. A background pixel (not a surface) does not count as lit."""
    rng = np.random.default_rng(RNG_SEED)
    lit = np.full((24, 32, 3), 0.5)
    surfaces = np.ones((24, 32), bool)
    holes = rng.random((24, 32)) < 0.1                      # 10 % zeros, scattered
    holes[10:13, 10:13] = False
    noisy = np.where(holes[..., None], 0.0, lit)
    found = M.dark_region(noisy, surfaces, min_pixels=1, min_share=0.0)
    assert found is None or not found[0][~holes].any()
    patch = noisy.copy()
    patch[10:13, 10:13] = 0.0
    dark, _ = M.dark_region(patch, surfaces, min_pixels=1, min_share=0.0)
    assert dark[11, 11]
    # A firefly in a dark room (a rare path, 5x the threshold) leaves its neighbours dark.
    room = np.zeros((24, 32, 3))
    room[:, :8] = 1.0
    mean = room.mean()
    room[12, 20] = 5 * M.LEAK_DARK_FRACTION * mean
    dark, _ = M.dark_region(room, surfaces, min_pixels=1, min_share=0.0)
    assert dark[11:14, 19:22].all()
    edge = lit.copy()
    edge[:, :16] = 0.0
    surfaces[:, 16] = False                                  # a column of background
    dark, _ = M.dark_region(edge, surfaces, min_pixels=1, min_share=0.0)
    assert dark[5, 15] and not dark[5, 16] and not dark[5, 17]


def test_leak_rejects_non_finite_and_mismatched_input():
    reference, surfaces = _two_rooms()
    bad = reference.copy()
    bad[3, 20, 1] = np.nan
    with pytest.raises(M.MetricError, match="NaN/Inf"):
        M.leak_metrics(bad, reference, surfaces)
    with pytest.raises(M.MetricError, match="NaN/Inf"):
        M.leak_metrics(reference, bad, surfaces)
    with pytest.raises(M.MetricError, match="does not match"):
        M.leak_metrics(reference, reference, surfaces[:, :8])


def test_squared_differences_that_overflow_are_an_error_not_a_domain_error():
    """Finite float32 images 1e20 apart square to inf in float32: one MetricError saying so
    (before: an inf MSE, then PSNR's logarithm raised "math domain error"); so does a relMSE
    that overflows over a black reference. 1e15 against 1 scores, every value finite."""
    reference = np.ones((4, 4, 3), np.float32)
    with pytest.raises(M.MetricError, match="mse, relmse overflow float32"):
        M.pointwise_metrics(np.full((4, 4, 3), 1e20, np.float32), reference)
    with pytest.raises(M.MetricError, match="relmse overflow float32"):
        M.pointwise_metrics(np.full((4, 4, 3), 1e19, np.float32), np.zeros_like(reference))
    values = M.pointwise_metrics(np.full((4, 4, 3), 1e15, np.float32), reference)
    assert all(math.isfinite(v) for v in values.values()), values
