"""gipipe.scoring.metrics' shortcuts against the slow, obvious computations they replace: float32
arithmetic against float64, one-pass statistics against the per-metric functions, and the HDR-FLIP
exposure rule against the parameters flip-evaluator itself reports."""
from __future__ import annotations

import numpy as np
import pytest

import gipipe  # noqa: F401  (sets up drjit's LLVM before anything else)
from gipipe.scoring import metrics as M

RNG_SEED = 20261213
SHAPE = (48, 64)
# Float32 differences with float64 sums (SSIM in float64): every metric within this of the
# all-float64 value (measured: under 4e-8 on the CI scores).
FLOAT32_RELATIVE_TOLERANCE = 1e-6


@pytest.fixture
def rng():
    return np.random.default_rng(RNG_SEED)


def cornell_like(rng) -> np.ndarray:
    """(h, w, 3) radiance: a lit box in the middle, a small emitter of radiance 18, and a black
    background over most of the frame (what makes HDR-FLIP pick a wide exposure range)."""
    image = np.zeros(SHAPE + (3,), np.float32)
    image[8:40, 20:44] = rng.uniform(0.02, 0.6, (32, 24, 3))
    image[8:11, 28:36] = 18.0
    return image


def flip_evaluator_parameters(reference: np.ndarray) -> dict:
    import flip_evaluator

    image = np.ascontiguousarray(reference, np.float32)
    _, _, parameters = flip_evaluator.evaluate(image, image, "HDR", inputsRGB=False,
                                               applyMagma=False, computeMeanError=False,
                                               parameters={"ppd": M.FLIP_PIXELS_PER_DEGREE})
    return parameters


@pytest.mark.parametrize("kind", ["cornell", "uniform_noise", "tiny_median", "dim"])
def test_hdr_exposure_rule_matches_flip_evaluator(rng, kind):
    if kind == "cornell":
        reference = cornell_like(rng)
    elif kind == "uniform_noise":
        reference = rng.uniform(0, 4, SHAPE + (3,)).astype(np.float32)
    elif kind == "tiny_median":     # median under FLIP's floor of 2^-23
        reference = np.full(SHAPE + (3,), 1e-9, np.float32)
        reference[:10] = rng.uniform(0, 2, (10, SHAPE[1], 3))
    else:
        reference = rng.uniform(0, 0.01, SHAPE + (3,)).astype(np.float32)
    ours = M.hdr_flip_exposures(reference)
    theirs = flip_evaluator_parameters(reference)
    assert ours["numExposures"] == theirs["numExposures"]
    for key in ("startExposure", "stopExposure"):
        assert ours[key] == pytest.approx(theirs[key], abs=1e-5), key


def test_cornell_like_reference_needs_many_exposures(rng):
    # A zero median (black background on most pixels) takes FLIP's floor: c_stop = log2(x_max) + 23.
    parameters = M.hdr_flip_exposures(cornell_like(rng))
    assert parameters["numExposures"] > 20


def test_black_reference_uses_the_test_images_range(rng):
    import flip_evaluator

    lit = cornell_like(rng)
    black = np.zeros_like(lit)
    ours = M.flip_map(lit, black, "hdr")
    # What gipipe did before: ask flip-evaluator for the test image's range with a second call.
    parameters = {k: v for k, v in flip_evaluator_parameters(lit).items() if k != "tonemapper"}
    expected, _, _ = flip_evaluator.evaluate(black, lit, "HDR", inputsRGB=False, applyMagma=False,
                                             computeMeanError=False, parameters=parameters)
    np.testing.assert_allclose(ours, np.asarray(expected).reshape(ours.shape), atol=1e-6)
    assert ours.mean() > 0.1


@pytest.mark.parametrize("aov", ["ao", "beauty"])
@pytest.mark.parametrize("masked", [False, True])
def test_float32_images_score_as_float64_ones(rng, aov, masked):
    if aov == "ao":
        y = rng.uniform(0.2, 1.0, SHAPE).astype(np.float32)
        x = np.clip(y + rng.normal(0, 0.05, SHAPE), 0, 1).astype(np.float32)
    else:
        y = cornell_like(rng)
        x = np.clip(y * rng.normal(1.0, 0.1, y.shape), 0, None).astype(np.float32)
    mask = None
    if masked:
        mask = np.zeros(SHAPE, bool)
        mask[10:20, 5:60] = True
    single = M.score_image(x, y, aov, mask)
    double = M.score_image(x.astype(np.float64), y.astype(np.float64), aov, mask)
    assert single.keys() == double.keys()
    for name, value in double.items():
        assert single[name] == pytest.approx(value, rel=FLOAT32_RELATIVE_TOLERANCE, abs=1e-12), name


def test_one_pass_statistics_equal_the_separate_functions(rng):
    y = rng.uniform(0.0, 3.0, SHAPE + (3,))
    x = y + rng.normal(0, 0.1, y.shape)
    mask = rng.uniform(size=SHAPE) < 0.3
    together = M.pointwise_metrics(x, y, mask)
    assert together["mse"] == pytest.approx(np.mean(((x - y) ** 2)[mask]), rel=1e-12)
    assert together["rmse"] == pytest.approx(M.rmse(x, y, mask), rel=1e-12)
    assert together["relmse"] == pytest.approx(
        0.5 * np.mean(((x - y) ** 2 / (y * y + 0.01))[mask]), rel=1e-12)
    assert together["smape"] == pytest.approx(
        np.mean((np.abs(x - y) / (np.abs(x) + np.abs(y) + 0.01))[mask]), rel=1e-12)
    assert together["psnr"] == pytest.approx(M.psnr(x, y, mask), rel=1e-12)
    error = rng.uniform(0, 1, SHAPE).astype(np.float32) ** 3
    statistics = M.flip_statistics(error, mask)
    assert statistics["mean"] == pytest.approx(np.mean(error[mask].astype(np.float64)), rel=1e-12)
    for key, fraction in (("q1", 0.25), ("median", 0.5), ("q3", 0.75)):
        assert statistics[key] == M.weighted_percentile(error[mask], fraction)


def test_reused_maps_must_match_the_image(rng):
    y = rng.uniform(0, 1, SHAPE)
    with pytest.raises(M.MetricError, match="flip"):
        M.score_image(y, y, "ao", flip_error=np.zeros((4, 4), np.float32),
                      ssim_full=np.ones(SHAPE))
    with pytest.raises(M.MetricError, match="ssim"):
        M.score_image(y, y, "ao", flip_error=np.zeros(SHAPE, np.float32),
                      ssim_full=np.ones((4, 4)))


def test_ssim_of_float32_images_is_computed_in_float64():
    # Bright, nearly flat AO is where float32 SSIM loses digits (its variances cancel).
    y = np.full(SHAPE, 0.98, np.float32)
    y[:, ::7] = 0.9
    x = (y + np.float32(1e-4) * np.arange(SHAPE[1], dtype=np.float32)).astype(np.float32)
    single = M.ssim_map(x, y, 1.0)
    double = M.ssim_map(x.astype(np.float64), y.astype(np.float64), 1.0)
    assert single.dtype == np.float64
    np.testing.assert_array_equal(single, double)


def test_threaded_ssim_equals_scikit_images_channel_axis(rng):
    from skimage.metrics import structural_similarity

    y = cornell_like(rng).astype(np.float64)
    x = np.clip(y + rng.normal(0, 0.05, y.shape), 0, None)
    peak = float(y.max())
    _, full = structural_similarity(x, y, data_range=peak, win_size=7, full=True, channel_axis=2)
    np.testing.assert_array_equal(M.ssim_map(x, y, peak), full.mean(axis=2))
