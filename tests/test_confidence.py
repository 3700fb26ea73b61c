"""Calibration of the confidence `gipipe score` puts on its numbers.

The standard errors of `gipipe.scoring.metrics.mse_debiased` and `mse_delta` are only worth printing
when they are the real spread of the estimate. Tested here with the real path tracer on tiny frames:
over independent seed pairs of a low-spp reference (the mean of two renders, as `score` uses),
the z-score of each measurement against the same quantity from a high-spp reference has a
standard deviation within 0.8-1.2, for AO and for RGB beauty (pooled over the pairs; each pair
within the sampling interval of its own spread), and the debiased MSE's mean over
the seeds matches the high-spp value within 2 standard errors (the raw MSE does not: its bias is
the reference's variance).

The same holds with the adaptive allocation of ``--until-resolved``
(`gipipe.scoring.score.allocate_batch`): each seed pair's low-spp reference is the pilot; a batch of
the same total samples is spread over pixels by the Neyman weights of every pair (all held open) and
the debiased MSEs, traced with fresh sample streams, and its z against the high-spp value has unit
spread too.

``GIPIPE_CALIBRATION_SEEDS`` (default 24) sets the number of seed pairs; 100 gave the figures in
docs/scoring.md.
"""
from __future__ import annotations

import itertools
import math
import os
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401
from gipipe.scoring import metrics as M
from gipipe.backends.registry import available_backends, get_backend

ROOT = Path(__file__).resolve().parents[1]
# The pooled spread of z over n seeds has a standard error of about 1 / sqrt(2 n): at 24 seeds
# 0.14, so the 0.8-1.2 band was 1.4 standard errors wide and a code change that only reshuffles
# random numbers moved beauty's adaptive spread to 1.27 (80 and 100 seeds: inside). At 100 it is
# 0.07, the band 2.8 of them; the fixture costs about 20 s at 100.
SEEDS = int(os.environ.get("GIPIPE_CALIBRATION_SEEDS", "100"))
RESOLUTION = (16, 16)
LOW_SPP = 16        # per render; the mean reference has 32
HIGH_SPP = 4096     # per render: its variance is 1/256 of the low one's, negligible in z
TWIN = 500_000      # seed offset of each pair's second render
ADAPTIVE = 250_000  # seed offset of the adaptive batch (its streams differ from the pilot's)
Z_STD_RANGE = (0.8, 1.2)


def test_mse_delta_of_identical_images_is_exactly_zero():
    image = np.linspace(0.0, 1.0, 64, dtype=np.float32).reshape(8, 8)
    variance = np.full_like(image, 1e-3)
    assert M.mse_delta(image, image, image * 0.9, variance) == (0.0, 0.0)


def test_channel_correlation_bound_is_never_below_the_true_spread():
    """Correlated RGB noise (what a path tracer gives: one path lights all three channels):
    the Cauchy-Schwarz bound on the delta's standard error is at least the spread of delta over
    draws, and within 1.5x of it at correlation 0.8."""
    rng = np.random.default_rng(7)
    shape = (24, 24, 3)
    truth = rng.uniform(0.2, 0.8, shape)
    a, b = truth + 0.05, truth + rng.normal(0.0, 0.05, shape)
    sigma = np.array([0.02, 0.03, 0.04])
    correlation = 0.8
    cov = correlation * np.outer(sigma, sigma) + (1 - correlation) * np.diag(sigma ** 2)
    draws = []
    for _ in range(400):
        noise = rng.multivariate_normal(np.zeros(3), cov, size=shape[:2])
        draws.append(M.mse_delta(a, b, truth + noise, np.broadcast_to(sigma ** 2, shape))[0])
    _, se = M.mse_delta(a, b, truth, np.broadcast_to(sigma ** 2, shape))
    spread = float(np.std(draws, ddof=1))
    assert spread <= se <= 1.5 * spread, (spread, se)


@pytest.fixture(scope="module")
def calibration():
    """Per (aov, pair) the z of each seed's delta, per (aov, backend) the debiased and raw MSE
    with their standard errors, against the high-spp values (surfaces region)."""
    if "reference" not in available_backends():
        pytest.skip("the Mitsuba reference backend is not available")
    from gipipe.render import render_scene
    from gipipe.scene import load_stage
    from gipipe.scoring import score
    from gipipe.backends.base import RenderResult
    from gipipe.scoring.regions import geometry_regions

    scene = load_stage(ROOT / "stages" / "cornell_box.usda", resolution=RESOLUTION)
    regions = geometry_regions(scene)
    if regions is None:
        pytest.skip("no GL context for the real-time backends")
    surfaces = regions[1]

    def reference(seed: int, spp: int) -> RenderResult:
        # Sampled as `gipipe score` samples its references (the pixel centre).
        pair = [render_scene(scene, "reference", "default", spp=spp, seed=s, cache_dir="off",
                             pixel_sampling=score.SCORE_PIXEL_SAMPLING)
                for s in (seed, seed + TWIN)]
        return RenderResult.mean_of(*pair)

    def adaptive(seed: int, pilot: RenderResult) -> tuple[RenderResult, dict]:
        """The adaptive batch after ``pilot``: LOW_SPP x pixels samples per integrator and
        reference, by `score.allocate_batch` with every pair held open."""
        from gipipe.scoring.allocation import pilot_spread

        regions = {"surfaces": surfaces}
        rows = score.decide_rankings(score.rank_pairs("calibration", results, pilot, regions))
        for row in rows:
            row["verdict"], row["equivalent"] = "tie", False
        spread = {aov: pilot_spread((pilot.halves[0].aovs[aov].variance.astype(np.float64)
                                     + pilot.halves[1].aovs[aov].variance) / 2, LOW_SPP)
                  for aov in pilot.aovs}
        backend = get_backend("reference")
        groups = {aov: backend.integrator_of(aov) for aov in pilot.aovs}
        counts, _ = score.allocate_batch(results, pilot, spread, regions, rows, groups,
                                         LOW_SPP * surfaces.size)
        pair = []
        for s in (seed + ADAPTIVE, seed + ADAPTIVE + TWIN):
            settings = backend.settings_for("default", scene, seed=s, cache_dir="off",
                                            pixel_sampling=score.SCORE_PIXEL_SAMPLING)
            pair.append(backend.render_samples(scene, settings, counts).result(settings))
        return RenderResult.mean_of(*pair), counts

    # Every real-time backend of the registry: deterministic images, scored as they are.
    names = sorted(n for n in available_backends()
                   if type(get_backend(n)).__module__.startswith("gipipe.backends.gl"))
    results = {(n, "default"): render_scene(scene, n, "default") for n in names}
    renders = {n: results[(n, "default")].images for n in names}
    high = reference(10 ** 6, HIGH_SPP)
    found = {"z": {}, "mse": {}, "z_adaptive": {}, "counts": []}
    for seed in range(SEEDS):
        low = reference(seed, LOW_SPP)
        spent, counts = adaptive(seed, low)
        found["counts"].append(counts)
        for aov in ("ao", "beauty"):
            have = [n for n in names if aov in renders[n]]
            for a, b in itertools.combinations(have, 2):
                xa, xb = renders[a][aov], renders[b][aov]
                delta, se = M.mse_delta(xa, xb, low.images[aov], low.variances[aov], surfaces)
                truth, _ = M.mse_delta(xa, xb, high.images[aov], high.variances[aov], surfaces)
                found["z"].setdefault((aov, a, b), []).append((delta - truth) / se)
                delta, se = M.mse_delta(xa, xb, spent.images[aov], spent.variances[aov],
                                        surfaces)
                found["z_adaptive"].setdefault((aov, a, b), []).append((delta - truth) / se)
            for n in have:
                x = renders[n][aov]
                debiased, se = M.mse_debiased(x, low.images[aov], low.variances[aov], surfaces)
                raw = M.mse(x, low.images[aov], surfaces)
                found["mse"].setdefault((aov, n), []).append((debiased, se, raw))
    found["high"] = {(aov, n): M.mse_debiased(renders[n][aov], high.images[aov],
                                              high.variances[aov], surfaces)
                     for aov, n in found["mse"]}
    return found


def _judge_unit_spread(zs: dict) -> None:
    """Pooled per AOV within `Z_STD_RANGE`, each pair within its chi^2 sampling interval
    (`test_pair_z_scores_have_unit_spread_for_ao_and_rgb` says why)."""
    from scipy.stats import chi2

    assert {aov for aov, _, _ in zs} == {"ao", "beauty"}, sorted(zs)
    pooled = {aov: float(np.std(np.concatenate([z for (a, _, _), z in zs.items() if a == aov]),
                                ddof=1)) for aov in ("ao", "beauty")}
    bad = {k: v for k, v in pooled.items() if not Z_STD_RANGE[0] <= v <= Z_STD_RANGE[1]}
    assert not bad, f"pooled z spreads outside {Z_STD_RANGE} over {SEEDS} seed pairs: {bad}"
    alpha = 1.0 - (1.0 - 0.01) ** (1.0 / len(zs))
    dof = SEEDS - 1
    low, high = (math.sqrt(chi2.ppf(q, dof) / dof) for q in (alpha / 2, 1 - alpha / 2))
    spreads = {key: float(np.std(z, ddof=1)) for key, z in zs.items()}
    bad = {k: round(v, 3) for k, v in spreads.items() if not low <= v <= high}
    assert not bad, (f"pair z spreads outside their sampling interval [{low:.2f}, {high:.2f}] "
                     f"over {SEEDS} seed pairs: {bad}")


def test_pair_z_scores_with_adaptive_allocation_have_unit_spread_for_ao_and_rgb(calibration):
    """The adaptive batch (pixels weighted by where the pairs differ and the pilot is noisy,
    fresh sample streams): the same judgement as for the whole-frame reference, and the
    allocation is far from uniform (else this would test nothing new)."""
    assert SEEDS >= 20, f"the adaptive calibration needs at least 20 seed pairs, not {SEEDS}"
    for counts in calibration["counts"]:
        for integrator, c in counts.items():
            assert c.max() >= 8 * c.min(), (integrator, int(c.min()), int(c.max()))
    _judge_unit_spread(calibration["z_adaptive"])


def test_pair_z_scores_have_unit_spread_for_ao_and_rgb(calibration):
    """Per AOV, the spread of every pair's z over the seeds, pooled, is within 0.8-1.2. Each
    pair's own spread is judged by its sampling law: with n seeds, (n - 1) s^2 ~ chi^2(n - 1)
    for a calibrated z, so one pair is out when s falls outside that law's two-sided interval at
    a family-wise 0.01 (Sidak over the pairs). A fixed band per pair would not do: at 24 seeds
    s itself has a standard error of about 0.15, so each added backend adds pairs that land
    outside 0.8-1.2 by chance (1.22 for one pair at 24 seeds, 0.93-1.03 at 100)."""
    _judge_unit_spread(calibration["z"])


def test_debiased_mse_at_low_spp_matches_high_spp_within_two_standard_errors(calibration):
    raw_biased = 0
    for key, values in calibration["mse"].items():
        debiased, se, raw = (np.array(v) for v in zip(*values))
        high, high_se = calibration["high"][key]
        # The standard error of the mean over the seeds, from the per-seed standard errors.
        se_mean = math.sqrt(float(np.mean(se ** 2)) / len(se) + high_se ** 2)
        assert abs(debiased.mean() - high) < 2 * se_mean, (key, debiased.mean(), high, se_mean)
        raw_biased += abs(raw.mean() - high) > 2 * se_mean
    # The same test on the raw MSE fails where the reference's noise is a visible part of it
    # (AO at 32 spp), so the debiasing is what makes it pass.
    assert raw_biased >= sum(aov == "ao" for aov, _ in calibration["mse"])
