"""Image error metrics and the two standard image gates, as pure functions over numpy arrays.

Every function takes ``test`` and ``reference`` of the same shape, (h, w) for scalar AOVs (``ao``)
or (h, w, 3) for radiance, and an optional ``mask`` (h, w) bool that restricts the statistic to
some pixels (the depth-edge band, `edge_band`). NaN or Inf input is rejected with `MetricError`,
never propagated.

Precision: two float32 images (what every backend writes) are differenced in float32, each
pixel's term correct to float32 rounding, and every mean accumulates in float64; against an
all-float64 computation the pointwise metrics move by under 4e-8 relative (measured on the CI
scores and on 1280x720 renders), at a third of the cost. The FLIP mean, now summed in float64
rather than float32, moved by up to 1.2e-7. SSIM always runs in float64, unchanged (see
`ssim_map`). Other dtypes, or a float32/float64 mix: float64.

=================  ========================================================  ===============
metric             definition (means over pixels and channels)               better
=================  ========================================================  ===============
``mse``            mean((x - y)^2)                                           lower
``rmse``           sqrt(mse)                                                 lower
``relmse``         0.5 * mean((x - y)^2 / (y^2 + 0.01))                      lower
``smape``          mean(|x - y| / (|x| + |y| + 0.01))                        lower
``psnr``           10 log10(peak^2 / mse) [dB]; peak = 1 for AO, max(y) for  higher
                   radiance; +inf for identical images
``ssim``           scikit-image SSIM, data range = peak (as PSNR)            higher
``flip_<mode>``    NVIDIA FLIP (``flip-evaluator``) mean; ``_q1``,           lower
                   ``_median``, ``_q3`` its weighted quartiles. mode
                   ``ldr`` for AO (display values in [0, 1]), ``hdr``
                   for radiance
``leak``           indirect light on surfaces the reference sees dark:       lower
                   mean(x) over `dark_region` (radiance units)
``leak_rel``       ``leak`` / the reference's mean received light over the   lower
                   surfaces; below `LEAK_DARK_FRACTION` for any backend
                   that puts no light where the reference has none
=================  ========================================================  ===============

x is the test image, y the reference. The 0.01 terms keep relMSE and SMAPE finite in black
regions (the convention of Rousselle et al. 2011 and of the denoising literature).

Gates (`blender_gate`, `mitsuba_gate`) follow the image tests of Blender (a per-pixel threshold
and a fraction of pixels allowed over it, for deterministic images) and of Mitsuba 3's
``test_render.py`` (a per-pixel z-test of the difference of two Monte Carlo estimates against
their variances, Sidak-corrected over all pixels, for noisy images).
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from gipipe.errors import GipipeError

# The regulariser of relMSE and SMAPE (see the module table).
EPSILON = 0.01
# FLIP's default viewing condition: a 0.7 m viewing distance from a 3840-pixel, 0.7 m wide
# monitor (flip-evaluator's own default, 67 pixels per degree).
FLIP_PIXELS_PER_DEGREE = 67.0
LOWER_IS_BETTER = frozenset({"mse", "rmse", "relmse", "smape", "leak", "leak_rel"})
HIGHER_IS_BETTER = frozenset({"psnr", "ssim"})
# Blender's render tests: a pixel "differs" above this (display-referred) difference ...
BLENDER_PIXEL_THRESHOLD = 0.016
# ... and the image fails when more than this fraction of its pixels differ.
BLENDER_FAIL_FRACTION = 0.01
# Mitsuba 3's render tests: family-wise significance level and required passing fraction.
MITSUBA_ALPHA = 0.01
MITSUBA_PASS_FRACTION = 0.9975


class MetricError(GipipeError):
    """Metric input that cannot be scored (NaN/Inf, shapes that disagree, empty masks)."""


# --------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------

def _as_image(name: str, image) -> np.ndarray:
    x = np.asarray(image)
    if x.dtype != np.float32:
        x = x.astype(np.float64, copy=False)
    if x.ndim not in (2, 3) or (x.ndim == 3 and x.shape[2] not in (1, 3)) or x.size == 0:
        raise MetricError(f"{name}: expected an (h, w) or (h, w, 3) image, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = int(np.count_nonzero(~np.isfinite(x)))
        raise MetricError(f"{name}: {bad} NaN/Inf value(s); metrics need finite images")
    return x[..., 0] if x.ndim == 3 and x.shape[2] == 1 else x


def _pair(test, reference, mask=None):
    x, y = _as_image("test", test), _as_image("reference", reference)
    if x.shape != y.shape:
        raise MetricError(f"test {x.shape} and reference {y.shape} differ in shape")
    if x.dtype != y.dtype:  # float32 only when both are (see the module doc)
        x, y = x.astype(np.float64), y.astype(np.float64)
    if mask is None:
        return x, y, None
    m = np.asarray(mask, dtype=bool)
    if m.shape != x.shape[:2]:
        raise MetricError(f"mask {m.shape} does not match the image {x.shape[:2]}")
    if not m.any():
        raise MetricError("mask selects no pixel")
    return x, y, m


def _masked_mean(values: np.ndarray, mask: np.ndarray | None) -> float:
    """Mean over pixels (and channels) of ``values``, restricted to ``mask`` (h, w); float64 sum."""
    return float((values if mask is None else values[mask]).mean(dtype=np.float64))


def _check_map(name: str, values: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    if values.shape != shape:
        raise MetricError(f"{name}: map {values.shape} does not match the image {shape}")
    return values


# --------------------------------------------------------------------------------------------
# Pointwise metrics
# --------------------------------------------------------------------------------------------

def _pointwise(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """mse, relmse, smape of the module table over every element of ``x`` and ``y`` (checked
    arrays of one dtype, already restricted to the pixels that count): one difference, reused."""
    # In place, in three image-sized buffers: at 1280x720x3 the allocations cost as much as the
    # arithmetic.
    eps = x.dtype.type(EPSILON)
    diff = np.subtract(x, y)
    square = np.multiply(diff, diff)
    mse_value = float(square.mean(dtype=np.float64))
    scratch = np.multiply(y, y)
    scratch += eps
    np.divide(square, scratch, out=scratch)
    relmse_value = 0.5 * float(scratch.mean(dtype=np.float64))
    np.abs(diff, out=diff)
    np.abs(x, out=scratch)
    scratch += np.abs(y, out=square)
    scratch += eps
    np.divide(diff, scratch, out=scratch)
    values = {"mse": mse_value, "relmse": relmse_value,
              "smape": float(scratch.mean(dtype=np.float64))}
    overflowed = [name for name, value in values.items() if not math.isfinite(value)]
    if overflowed:
        # Finite images (checked) whose squared (or relative squared) differences overflow the
        # dtype: an error to report, not an inf to carry into a score or PSNR's logarithm
        # ("math domain error").
        raise MetricError(f"{', '.join(overflowed)} overflow {x.dtype}: the images are too "
                          f"bright to score (largest |value| "
                          f"{float(max(np.max(np.abs(x)), np.max(np.abs(y)))):.3g})")
    return values


def _restrict(x: np.ndarray, y: np.ndarray, mask: np.ndarray | None):
    """The pixels of ``mask`` (n, [3]), or the whole images."""
    return (x, y) if mask is None else (x[mask], y[mask])


def mse(test, reference, mask=None) -> float:
    x, y = _restrict(*_pair(test, reference, mask))
    return _pointwise(x, y)["mse"]


def rmse(test, reference, mask=None) -> float:
    return math.sqrt(mse(test, reference, mask))


def relmse(test, reference, mask=None) -> float:
    x, y = _restrict(*_pair(test, reference, mask))
    return _pointwise(x, y)["relmse"]


def smape(test, reference, mask=None) -> float:
    x, y = _restrict(*_pair(test, reference, mask))
    return _pointwise(x, y)["smape"]


def default_peak(reference, scalar: bool) -> float:
    """Peak value for PSNR/SSIM: 1 for AO (its range), else the reference's maximum (> 0)."""
    if scalar:
        return 1.0
    peak = float(np.max(reference))
    return peak if peak > 0 else 1.0


def psnr(test, reference, mask=None, peak: float | None = None) -> float:
    """Peak signal-to-noise ratio in dB; +inf when the images are identical."""
    x, y, m = _pair(test, reference, mask)
    peak = default_peak(y, y.ndim == 2) if peak is None else float(peak)
    return _psnr(_pointwise(*_restrict(x, y, m))["mse"], peak)


def _psnr(mse_value: float, peak: float) -> float:
    return math.inf if mse_value == 0.0 else 10.0 * math.log10(peak * peak / mse_value)


def pointwise_metrics(test, reference, mask=None, peak: float | None = None) -> dict[str, float]:
    """mse, rmse, relmse, smape and psnr together, from one difference image (the five
    separate functions above each pay for their own)."""
    x, y, m = _pair(test, reference, mask)
    return _pointwise_metrics(x, y, m, default_peak(y, y.ndim == 2) if peak is None else peak)


def _pointwise_metrics(x, y, mask, peak: float) -> dict[str, float]:
    values = _pointwise(*_restrict(x, y, mask))
    return {"mse": values["mse"], "rmse": math.sqrt(values["mse"]), "relmse": values["relmse"],
            "smape": values["smape"], "psnr": _psnr(values["mse"], float(peak))}


def ssim_map(test, reference, peak: float | None = None) -> np.ndarray:
    """(h, w) structural similarity map (scikit-image, Gaussian-free 7x7 window).

    Radiance: the mean of the three channels' maps, computed on up to three threads (exactly the
    per-channel calls scikit-image's ``channel_axis`` makes one after another, so bit-identical;
    1280x720 measured 339 -> 200 ms with a second core free, no gain with both cores busy).

    Always float64: scikit-image would run float32 images in float32, and its variances
    (E[x^2] - E[x]^2 over the window) cancel where an image is bright and flat relative to the
    data range, moving the SSIM of a 32x32 AO edge band by 2e-6 relative (per pixel the bound is
    ~1e-4). Float32 would save ~40 % of this, the largest non-FLIP cost.
    """
    from skimage.metrics import structural_similarity

    x, y, _ = _pair(test, reference)
    peak = default_peak(y, y.ndim == 2) if peak is None else float(peak)
    window = min(7, *x.shape[:2])
    window -= 1 - window % 2  # odd, as scikit-image requires
    if window < 3:
        raise MetricError(f"SSIM needs an image of at least 3x3 pixels, got {x.shape[:2]}")
    x, y = x.astype(np.float64, copy=False), y.astype(np.float64, copy=False)

    def channel_map(channel: int | None) -> np.ndarray:
        a, b = (x, y) if channel is None else (x[..., channel], y[..., channel])
        return structural_similarity(a, b, data_range=peak, win_size=window, full=True)[1]

    if x.ndim == 2:
        return channel_map(None)
    with ThreadPoolExecutor(max_workers=min(x.shape[2], os.cpu_count() or 1)) as pool:
        maps = list(pool.map(channel_map, range(x.shape[2])))
    return np.mean(maps, axis=0)


def ssim(test, reference, mask=None, peak: float | None = None) -> float:
    """Mean SSIM (1 for identical images), over ``mask`` when given."""
    x, y, m = _pair(test, reference, mask)
    return _masked_mean(ssim_map(x, y, peak), m)


# --------------------------------------------------------------------------------------------
# FLIP
# --------------------------------------------------------------------------------------------

def flip_mode(aov: str) -> str:
    """``ldr`` for AO (a [0, 1] display quantity), ``hdr`` for radiance AOVs."""
    return "ldr" if aov == "ao" else "hdr"


def flip_map(test, reference, mode: str, exposures: dict | None = None) -> np.ndarray:
    """(h, w) float32 FLIP error in [0, 1] (flip-evaluator, 67 pixels per degree).

    LDR: linear values clipped to [0, 1] (FLIP encodes them as sRGB, as they are displayed).
    HDR: linear radiance clipped at 0; the exposure range is ``exposures`` (`hdr_flip_exposures`
    of some image: `gipipe.scoring.score` takes it from the mean reference over the surfaces, so one
    noisy maximum does not decide it) or, without it, FLIP's own rule on the reference.
    Scalar images are replicated to grey RGB.
    """
    import flip_evaluator

    if mode not in ("ldr", "hdr"):
        raise MetricError(f"FLIP mode {mode!r}: expected 'ldr' or 'hdr'")
    x, y = (_flip_input(a, mode) for a in _pair(test, reference)[:2])
    parameters = {"ppd": FLIP_PIXELS_PER_DEGREE}
    if mode == "hdr" and exposures is not None:
        parameters.update(exposures)
    elif mode == "hdr" and _max_luminance(y) < FLIP_DARK_LUMINANCE:
        # HDR-FLIP takes its exposure range from the reference's maximum luminance; on a black
        # reference that range is empty and the C++ library aborts the whole process. Take
        # the range from the test image instead (what a viewer would have to expose for), by
        # FLIP's own rule (`hdr_flip_exposures`), not by a second FLIP evaluation.
        if _max_luminance(x) < FLIP_DARK_LUMINANCE:
            return np.zeros(x.shape[:2], np.float32)  # both black at every exposure
        parameters.update(hdr_flip_exposures(x))
    error, _, _ = flip_evaluator.evaluate(y, x, mode.upper(), inputsRGB=False, applyMagma=False,
                                          computeMeanError=False, parameters=parameters)
    error = np.asarray(error, dtype=np.float32)
    return error[..., 0] if error.ndim == 3 else error


def _flip_input(image: np.ndarray, mode: str) -> np.ndarray:
    """(h, w, 3) C-contiguous float32, clipped to FLIP's input range: [0, 1] (LDR), [0, inf)."""
    clipped = np.clip(image, 0.0, 1.0 if mode == "ldr" else None)
    if clipped.ndim == 2:
        clipped = np.repeat(clipped[..., None], 3, axis=2)
    return np.ascontiguousarray(clipped, dtype=np.float32)


# Below this maximum luminance a reference is black to HDR-FLIP: its automatic exposure range
# (from log2(0.85-point / max luminance) up to FLIP's floor for a zero median, 2^-23) is empty.
FLIP_DARK_LUMINANCE = 1e-6

# HDR-FLIP's exposure rule (Andersson et al., "Visualizing Errors in Rendered High Dynamic Range
# Images", Eurographics 2021; flip-evaluator's `computeExposures`): tone-map with ACES at
# exposures 2^c for c from c_start = log2(x_max / Y_max) to c_stop = log2(x_max / Y_median), where
# x_max is the radiance the ACES curve maps to 0.85, in ceil(c_stop - c_start) steps (at least 2).
# flip-evaluator 1.7 takes the upper median of all pixels and floors it at FLT_EPSILON (2^-23,
# measured: tests/test_metrics_precision.py checks this rule against the library's own parameters).
# ACES(x) = (p0 x^2 + p1 x + p2) / (q0 x^2 + q1 x + q2): flip-evaluator's coefficients (p0..q2).
FLIP_ACES = (0.6 * 0.6 * 2.51, 0.6 * 0.03, 0.0, 0.6 * 0.6 * 2.43, 0.6 * 0.59, 0.14)
FLIP_EXPOSURE_TARGET = 0.85
FLIP_MEDIAN_FLOOR = float(np.finfo(np.float32).eps)
_FLIP_LUMINANCE = (0.2126, 0.7152, 0.0722)


def _flip_luminance(rgb: np.ndarray) -> np.ndarray:
    """FLIP's linear-sRGB luminance, in its own float32 order of operations."""
    r, g, b = (np.float32(weight) * rgb[..., channel].astype(np.float32)
               for channel, weight in enumerate(_FLIP_LUMINANCE))
    return r + g + b


def _max_luminance(rgb: np.ndarray) -> float:
    """Maximum of FLIP's linear-sRGB luminance Y = 0.2126 R + 0.7152 G + 0.0722 B."""
    return float(np.max(_flip_luminance(rgb)))


def hdr_flip_exposures(reference) -> dict[str, float | int]:
    """The exposure range HDR-FLIP picks for ``reference`` ((h, w, 3) linear RGB, >= 0):
    {"startExposure", "stopExposure", "numExposures"}, as flip-evaluator computes them (the
    third value `flip_evaluator.evaluate` returns), without running FLIP. HDR-FLIP costs one
    LDR-FLIP per exposure, so this is also its cost in LDR-FLIP units."""
    p0, p1, p2, q0, q1, q2 = (np.float32(v) for v in FLIP_ACES)
    t = np.float32(FLIP_EXPOSURE_TARGET)
    a, b, c = p0 - t * q0, p1 - t * q1, p2 - t * q2   # ACES(x) = 0.85 as a x^2 + b x + c = 0
    half = np.float32(-0.5) * (b / a)
    x_max = half + np.sqrt(half * half - c / a)
    luminance = _flip_luminance(np.asarray(reference)).ravel()
    y_max = luminance.max()
    median = np.partition(luminance, luminance.size // 2)[luminance.size // 2]
    median = max(median, np.float32(FLIP_MEDIAN_FLOOR))
    with np.errstate(divide="ignore"):
        start = float(np.log2(x_max / y_max))
        stop = float(np.log2(x_max / median))
    return {"startExposure": start, "stopExposure": stop,
            "numExposures": int(max(2.0, math.ceil(stop - start)))}


def weighted_percentile(values: np.ndarray, fraction: float) -> float:
    """FLIP's weighted percentile: each error weighted by itself, so large errors count more.

    The value below which ``fraction`` of the total error mass lies. FLIP's tool approximates
    this with a 100-bucket histogram; this is the exact version over sorted values.
    """
    return _weighted_percentiles(values, (fraction,))[0]


def _weighted_percentiles(values: np.ndarray, fractions) -> list[float]:
    """`weighted_percentile` for several fractions from one sort and one running sum."""
    v = np.sort(np.asarray(values).ravel())
    if v.dtype != np.float32:
        v = v.astype(np.float64, copy=False)
    total = v.sum(dtype=np.float64)
    if total <= 0:
        return [0.0 for _ in fractions]
    cumulative = np.cumsum(v, dtype=np.float64)
    indices = np.searchsorted(cumulative, np.asarray(fractions, np.float64) * total, side="left")
    return [float(v[min(int(i), len(v) - 1)]) for i in indices]


def flip_statistics(error: np.ndarray, mask=None) -> dict[str, float]:
    """mean, q1, median, q3 (weighted quartiles) of a FLIP map, over ``mask`` when given."""
    e = np.asarray(error) if mask is None else np.asarray(error)[np.asarray(mask, bool)]
    q1, median, q3 = _weighted_percentiles(e, (0.25, 0.5, 0.75))
    return {"mean": float(e.mean(dtype=np.float64)), "q1": q1, "median": median, "q3": q3}


# --------------------------------------------------------------------------------------------
# Leak: indirect light where the reference has (almost) none
# --------------------------------------------------------------------------------------------
#
# Approximations that interpolate light through space (probe grids, voxel cones, screen-space
# gathers across a thin wall) put light on surfaces that no path reaches. The dark region is
# where the light the reference's surfaces receive (direct + indirect) is below
# LEAK_DARK_FRACTION of its mean over the surfaces; the leak is the test's mean indirect there.
# Received light rather than indirect alone: a sunlit plane with nothing to bounce light onto it
# has no indirect light, but it is not a dark room. 1 % is far below what a viewer reads as lit
# (6.6 stops under the mean) yet far above the reference's value where no path reaches a light
# (exactly 0), and it bounds what real light can contribute: a backend that matches the
# reference has leak_rel below the fraction, so a leak_rel above it cannot be real light. A
# stage "has rooms" when that region is a room's worth of pixels, not a few crease pixels: at
# least LEAK_MIN_PIXELS and LEAK_MIN_SHARE of the surfaces.
LEAK_DARK_FRACTION = 0.01
LEAK_MIN_PIXELS = 16          # a 4x4 patch: fewer is no room, and its mean is noise
LEAK_MIN_SHARE = 0.02         # of the surfaces pixels
DARK_REGION = "dark"          # the region name of the leak rows in metrics.csv
DARK_NEIGHBOURHOOD_PX = 3     # a dark pixel's 3x3 neighbourhood is dark on average (`dark_region`)


def _channel_mean(image: np.ndarray) -> np.ndarray:
    """(h, w): the mean over channels of an (h, w) or (h, w, 3) image, in its own precision
    (float32 for float32: the threshold it is compared with is 1 % of a mean)."""
    if image.ndim == 2:
        return image
    return (image[..., 0] + image[..., 1] + image[..., 2]) / image.dtype.type(3)


def dark_region(reference, surfaces, fraction: float = LEAK_DARK_FRACTION,
                min_pixels: int = LEAK_MIN_PIXELS,
                min_share: float = LEAK_MIN_SHARE) -> tuple[np.ndarray, float] | None:
    """((h, w) bool dark mask, the reference's mean received light over ``surfaces``), or None
    when the stage has no rooms to measure a leak in.

    reference: (h, w, 3) the light the mean reference's surfaces receive, direct + indirect
    radiance (or (h, w)); surfaces: (h, w) bool, the pixels that see non-emitting geometry (never
    the background, which is black in every backend). A pixel is dark when that light, the mean
    of its channels averaged over the surface pixels of its 3x3 neighbourhood, is below
    ``fraction`` of its mean over the surfaces. None when the surfaces receive no light at all
    (nothing is darker than anything else), or the dark region holds fewer than ``min_pixels``
    pixels or ``min_share`` of the surfaces. A 3x3 patch of lit pixels whose few paths all
    missed at this spp still counts as dark, a bias the reference-noise row's leak bounds.
    """
    y = _as_image("reference", reference)
    if surfaces is None:
        return None
    m = np.asarray(surfaces, bool)
    if m.shape != y.shape[:2]:
        raise MetricError(f"surfaces {m.shape} does not match the image {y.shape[:2]}")
    if not m.any():
        return None
    from scipy.ndimage import uniform_filter

    level = _channel_mean(y)
    mean = float(level[m].mean(dtype=np.float64))
    if not mean > 0:
        return None
    needed = max(min_pixels, min_share * np.count_nonzero(m))
    size = DARK_NEIGHBOURHOOD_PX
    # A neighbourhood's mean is under the threshold only if one of its pixels is, and each such
    # pixel is in size^2 neighbourhoods: with fewer than needed / size^2 of them no region can
    # be big enough (a lit stage mostly stops here, before any filter).
    if size * size * np.count_nonzero(m & (level < fraction * mean)) < needed:
        return None
    # Dark when the mean over the surface pixels of its 3x3 neighbourhood is: a lit pixel whose
    # few paths all missed at a low spp is no room (the Cornell box's 4-spp reference has 6.2 %
    # of its surfaces at exactly 0, never 3x3 of them), a lone firefly in a dark room (a rare
    # path, up to 9x the threshold) does not light its neighbours, and a room loses the pixels
    # of its rim that border a lit one.
    weight = uniform_filter(m.astype(level.dtype), size=size, mode="constant", cval=0.0)
    total = uniform_filter(np.where(m, level, level.dtype.type(0)), size=size, mode="constant",
                           cval=0.0)
    neighbourhood = total / np.maximum(weight, level.dtype.type(1e-6))
    dark = m & (neighbourhood < fraction * mean)
    if np.count_nonzero(dark) < needed:
        return None
    return dark, mean


def leak_metrics(test, reference, surfaces, **region) -> dict[str, float]:
    """{"leak", "leak_rel"}: the mean of ``test`` ((h, w, 3) indirect radiance) over the pixels
    and channels of `dark_region` of ``reference`` (the light the reference's surfaces receive,
    direct + indirect, the same shape), and that divided by the reference's mean over
    ``surfaces``; {} when the stage has no dark region. ``region``: `dark_region`'s
    thresholds."""
    x, y, _ = _pair(test, reference)
    found = dark_region(y, surfaces, **region)
    if found is None:
        return {}
    dark, mean = found
    value = _masked_mean(x, dark)
    return {"leak": value, "leak_rel": value / mean}


# --------------------------------------------------------------------------------------------
# Depth discontinuities and error maps
# --------------------------------------------------------------------------------------------

# A pixel is on a discontinuity when the screen-linear depth quantity (1/z in perspective, z in
# orthographic: both are affine across a plane) bends by more than this fraction of its value
# between its two neighbours. Planes, even at grazing angles, bend by ~0; a silhouette by ~1.
EDGE_RELATIVE_BEND = 0.05


def depth_edges(depth: np.ndarray, perspective: bool = True,
                relative_bend: float = EDGE_RELATIVE_BEND) -> np.ndarray:
    """(h, w) bool: pixels on either side of a depth discontinuity.

    depth: (h, w) view distance along the camera axis, world units; +inf (or NaN, or <= 0) where
    the pixel sees no geometry, so the border between geometry and background is an edge too.
    Uses the second difference of 1/z (perspective) or z (orthographic), which is zero on any
    plane, so a wall seen at a grazing angle is not mistaken for a silhouette.
    """
    z = np.asarray(depth, np.float64)
    if z.ndim != 2:
        raise MetricError(f"depth: expected (h, w), got {z.shape}")
    geometry = np.isfinite(z) & (z > 0)
    linear = np.zeros_like(z)
    linear[geometry] = 1.0 / z[geometry] if perspective else z[geometry]
    edges = np.zeros(z.shape, bool)
    for axis in (0, 1):
        g, a, e = (np.moveaxis(v, axis, 0) for v in (geometry, linear, edges))
        border = g[1:] != g[:-1]
        e[1:] |= border
        e[:-1] |= border
        inside = g[2:] & g[1:-1] & g[:-2]
        bend = np.abs(a[2:] - 2.0 * a[1:-1] + a[:-2])
        e[1:-1] |= inside & (bend > relative_bend * np.abs(a[1:-1]))
    return edges


def edge_band(depth: np.ndarray, k: int = 3, perspective: bool = True,
              relative_bend: float = EDGE_RELATIVE_BEND) -> np.ndarray:
    """(h, w) bool: every pixel within ``k`` pixels (Chebyshev distance) of a depth edge."""
    from scipy.ndimage import binary_dilation

    edges = depth_edges(depth, perspective, relative_bend)
    if k <= 0 or not edges.any():
        return edges
    return binary_dilation(edges, structure=np.ones((2 * k + 1, 2 * k + 1), bool))


def error_maps(test, reference) -> dict[str, np.ndarray]:
    """Per-pixel error images, float32, the shape of the inputs.

    error_abs = |x - y|;  error_rel = |x - y| / (|y| + 0.01) (the SMAPE/relMSE regulariser).
    """
    x, y, _ = _pair(test, reference)
    diff = np.abs(x - y)
    scale = np.abs(y)
    scale += x.dtype.type(EPSILON)
    return {"error_abs": diff.astype(np.float32, copy=False),
            "error_rel": np.divide(diff, scale, out=scale).astype(np.float32, copy=False)}


# --------------------------------------------------------------------------------------------
# The reference's own noise: debiased MSE, paired differences, their standard errors
# --------------------------------------------------------------------------------------------
#
# The reference r is a Monte Carlo estimate of the truth mu with per-pixel variance V (the
# variance of the pixel *estimate*, the ``<aov>_var`` layer); write e = r - mu and d = x - mu.
# Means run over the N pixel channels (as `mse` does).
#
#   mse(x, r) = mean(d^2) - 2 mean(d e) + mean(e^2),  E[mse(x, r)] = mean(d^2) + mean(V)
#
# so mean((x - r)^2) - mean(V) is unbiased for the true MSE. Its noise, -2 mean(d e) +
# mean(e^2 - V), has variance (4 sum_p d_p' S_p d_p + 2 sum_p tr(S_p^2)) / N^2 with S_p the 3x3
# channel covariance of pixel p. The reference stores only the diagonal of S_p, and its channels
# are strongly correlated (0.74-0.999 measured on radiance), so both terms use the Cauchy-Schwarz
# bound: d' S d <= (sum_c |d_c| sigma_c)^2 and tr(S^2) <= (sum_c sigma_c^2)^2 (equalities at
# correlation 1, an overestimate of at most 3x, typically 1.1-1.2x, below it). d is estimated per
# channel by sqrt(max((x - r)^2 - V, 0)).
#
# For two approximations a, b the noise terms of mean(e^2) cancel:
#
#   delta = mse(a, r) - mse(b, r) = mean((a - b)(a + b - 2 mu)) - 2 mean((a - b) e)
#
# with variance 4 sum_p (a - b)_p' S_p (a - b)_p / N^2 (bounded the same way), exactly known
# from the images: no estimate of d is needed.

def _sigma_weighted(weights: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Per pixel, the Cauchy-Schwarz bound sum_c |w_c| sigma_c on the noise of sum_c w_c e_c
    ((n,) or (n, 3) inputs; float64)."""
    term = np.abs(weights) * np.sqrt(np.maximum(variance, 0.0))
    return term if term.ndim == 1 else term.sum(axis=1)


def _noise_inputs(name: str, variance, shape, mask):
    v = _as_image(name, variance)
    if v.shape != shape:
        raise MetricError(f"{name} {v.shape} does not match the image {shape}")
    if np.any(v < 0):
        raise MetricError(f"{name}: negative variance")
    v = v.astype(np.float64, copy=False)
    return v.reshape(-1, *v.shape[2:]) if mask is None else v[mask]


def _flat(image: np.ndarray, mask) -> np.ndarray:
    a = image.astype(np.float64, copy=False)
    return a.reshape(-1, *a.shape[2:]) if mask is None else a[mask]


def mse_debiased(test, reference, reference_variance, mask=None) -> tuple[float, float]:
    """(debiased MSE, its standard error) of ``test`` against a Monte Carlo ``reference`` whose
    per-pixel estimate variance is ``reference_variance`` (same shape): mean((x - r)^2) -
    mean(V), unbiased for the MSE against the converged truth (see the section comment). It may
    be negative when the true error is below the reference's noise."""
    x, r, m = _pair(test, reference, mask)
    v = _noise_inputs("reference_variance", reference_variance, x.shape, m)
    x, r = _flat(x, m), _flat(r, m)
    count = x.size
    square = (x - r) ** 2
    value = float(square.mean() - v.mean())
    d = np.sqrt(np.maximum(square - v, 0.0))
    cross = _sigma_weighted(d, v) ** 2
    quadratic = v if v.ndim == 1 else v.sum(axis=1)
    variance = (4.0 * cross.sum() + 2.0 * (quadratic ** 2).sum()) / count ** 2
    return value, math.sqrt(variance)


def mse_delta(a, b, reference, reference_variance, mask=None) -> tuple[float, float]:
    """(delta, standard error): delta = mse(a, r) - mse(b, r) against one Monte Carlo reference
    (the debiasing terms cancel), its standard error 2 sqrt(sum_p (sum_c |a - b| sigma)^2) / N
    (see the section comment)."""
    x, r, m = _pair(a, reference, mask)
    y, _, _ = _pair(b, reference, mask)
    v = _noise_inputs("reference_variance", reference_variance, x.shape, m)
    x, y, r = _flat(x, m), _flat(y, m), _flat(r, m)
    diff = x - y
    value = float(np.mean(diff * (x + y - 2.0 * r)))
    se = 2.0 * math.sqrt(float((_sigma_weighted(diff, v) ** 2).sum())) / x.size
    return value, se


# The noise of a lightmap is spatially correlated on screen (a texel covers several pixels:
# neighbouring pixels' bake noise correlated 0.95 at lag 1, 0.7 at lag 3 on the 32x32 wall-foot
# frame), so `mse_delta_self_noise` sums its variance over blocks of this many pixels a side.
SELF_NOISE_BLOCK_PX = 8


def mse_delta_self_noise(a, b, reference, mask=None, block: int = SELF_NOISE_BLOCK_PX) -> float:
    """Standard error that the noise of ``a`` and ``b`` themselves adds to `mse_delta`, when
    they are two independent Monte Carlo renders (other seeds) with no variance layer of their
    own (the bake's screen images): their difference n = a - b is then one sample of the sum of
    their noises. With m the mean render, delta's noise is 2 mean(n . (m - r)) +
    mean(n_a^2 - n_b^2), and its variance is estimated as (4 sum_B (sum_{p in B} n_p . (m_p -
    r_p))^2 + sum_B (sum_{p in B} |n_p|^2)^2) / N^2 over ``block`` x ``block`` pixel blocks B
    (independent blocks rather than independent pixels: the noise is spatially correlated).
    Where a and b differ for another reason than noise this overstates the error, so the test
    only loses power. Measured on the CI bake (wall-foot AO, seeds 4, 6, 7 against 0): |z| 5.4-6.1
    with single pixels, 1.1-1.3 with 8-pixel blocks."""
    x, r, m = _pair(a, reference, mask)
    y, _, _ = _pair(b, reference, mask)
    x, y, r = (v.astype(np.float64) for v in (x, y, r))
    noise = x - y
    linear = noise * ((x + y) / 2 - r)
    quadratic = noise * noise
    if noise.ndim == 3:
        linear, quadratic = linear.sum(axis=2), quadratic.sum(axis=2)
    if m is not None:
        linear, quadratic = np.where(m, linear, 0.0), np.where(m, quadratic, 0.0)
    count = x[m].size if m is not None else x.size
    h, w = linear.shape
    pad = ((0, -h % block), (0, -w % block))
    shape = ((h + pad[0][1]) // block, block, (w + pad[1][1]) // block, block)
    linear = np.pad(linear, pad).reshape(shape).sum(axis=(1, 3))
    quadratic = np.pad(quadratic, pad).reshape(shape).sum(axis=(1, 3))
    return math.sqrt(float(4.0 * (linear ** 2).sum() + (quadratic ** 2).sum())) / count


def sidak_z(family_size: int, alpha: float = MITSUBA_ALPHA) -> float:
    """Two-sided critical |z| at family-wise level ``alpha`` over ``family_size`` tests (Sidak:
    each at 1 - (1 - alpha)^(1/n))."""
    from scipy.special import ndtri

    per_test = 1.0 - (1.0 - alpha) ** (1.0 / max(int(family_size), 1))
    return float(-ndtri(per_test / 2.0))


def reference_peak(reference, mask=None) -> float:
    """PSNR/SSIM peak of a radiance reference: its maximum over ``mask`` (the surfaces), > 0 (1
    when that is black). Taken from the mean of the two references, so the peak is not the
    largest noise spike of one of them."""
    y = np.asarray(reference)
    values = y if mask is None or not np.any(mask) else y[np.asarray(mask, bool)]
    peak = float(np.max(values)) if values.size else 0.0
    return peak if peak > 0 else 1.0


def reference_exposures(reference, mask=None) -> dict[str, float | int] | None:
    """HDR-FLIP's exposure range (`hdr_flip_exposures`) from a radiance reference's pixels in
    ``mask`` (the surfaces; all pixels when the mask is empty or None); None when those are
    black (FLIP then takes the range from the test image, see `flip_map`)."""
    y = np.asarray(reference)
    if mask is not None and np.any(mask):
        y = y[np.asarray(mask, bool)][:, None, :]
    if _max_luminance(y) < FLIP_DARK_LUMINANCE:
        return None
    return hdr_flip_exposures(y)


# --------------------------------------------------------------------------------------------
# All metrics of one AOV
# --------------------------------------------------------------------------------------------

def score_image(test, reference, aov: str, mask=None, flip_error: np.ndarray | None = None,
                ssim_full: np.ndarray | None = None, flip: bool = True,
                peak: float | None = None) -> dict[str, float]:
    """Every metric of the module table for one AOV: {metric name: value} (without the FLIP
    ones when ``flip`` is False: FLIP is most of the cost, see docs/scoring.md).

    ``flip_error`` / ``ssim_full``: maps already computed for these images (so the edge region
    reuses the full-image maps instead of recomputing them; both are neighbourhood filters, so
    restricting the map, not the input, is also the right definition). With both maps given, a
    masked call only touches the masked pixels. ``peak``: PSNR's peak (default `default_peak`;
    `gipipe.scoring.score` passes `reference_peak` of the mean reference over the surfaces).
    """
    x, y, m = _pair(test, reference, mask)
    peak = default_peak(y, aov == "ao") if peak is None else float(peak)
    values = _pointwise_metrics(x, y, m, peak)
    full = ssim_map(x, y, peak) if ssim_full is None else _check_map("ssim", ssim_full, x.shape[:2])
    values["ssim"] = _masked_mean(full, m)
    if not flip:
        return values
    mode = flip_mode(aov)
    error = (flip_map(x, y, mode) if flip_error is None
             else _check_map("flip", np.asarray(flip_error), x.shape[:2]))
    for key, value in flip_statistics(error, m).items():
        values[f"flip_{mode}" if key == "mean" else f"flip_{mode}_{key}"] = value
    return values


def higher_is_better(metric: str) -> bool:
    return metric in HIGHER_IS_BETTER


# --------------------------------------------------------------------------------------------
# Image gates
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GateResult:
    """passed: the verdict; fraction: the statistic it was decided on; detail: one line."""

    passed: bool
    fraction: float
    detail: str


def blender_gate(test, reference, threshold: float = BLENDER_PIXEL_THRESHOLD,
                 fail_fraction: float = BLENDER_FAIL_FRACTION) -> GateResult:
    """Deterministic images: fail when more than ``fail_fraction`` of the pixels differ (in any
    channel) by more than ``threshold``."""
    x, y, _ = _pair(test, reference)
    diff = np.abs(x - y)
    over = diff.max(axis=2) if diff.ndim == 3 else diff
    fraction = float(np.mean(over > threshold))
    passed = fraction <= fail_fraction
    return GateResult(passed, fraction,
                      f"{fraction:.4%} of pixels differ by more than {threshold} "
                      f"(allowed {fail_fraction:.2%})")


def mitsuba_gate(test, reference, test_variance=None, reference_variance=None,
                 alpha: float = MITSUBA_ALPHA,
                 pass_fraction: float = MITSUBA_PASS_FRACTION) -> GateResult:
    """Monte Carlo images: per-pixel two-sided z-test of test - reference against the sum of
    their variances (the variance of each *estimate*, i.e. of the pixel mean), at the
    Sidak-corrected level 1 - (1 - alpha)^(1/N) over N pixel channels; passes when at least
    ``pass_fraction`` of them are consistent. Where the combined variance is 0, a pixel is
    consistent only when the values are equal.
    """
    from scipy.special import erfc

    x, y, _ = _pair(test, reference)
    var = np.zeros_like(x)
    for name, v in (("test_variance", test_variance), ("reference_variance", reference_variance)):
        if v is not None:
            v = _as_image(name, v)
            if v.shape != x.shape:
                raise MetricError(f"{name} {v.shape} does not match the image {x.shape}")
            if np.any(v < 0):
                raise MetricError(f"{name}: negative variance")
            var = var + v
    n = x.size
    corrected = 1.0 - (1.0 - alpha) ** (1.0 / n)
    diff = np.abs(x - y)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(var > 0, diff / np.sqrt(var), np.where(diff == 0, 0.0, np.inf))
    p_value = erfc(z / math.sqrt(2.0))
    fraction = float(np.mean(p_value > corrected))
    passed = fraction >= pass_fraction
    return GateResult(passed, fraction,
                      f"{fraction:.4%} of {n} pixel channels consistent at Sidak-corrected "
                      f"alpha {corrected:.3g} (need {pass_fraction:.2%})")


# --------------------------------------------------------------------------------------------
# Two Monte Carlo estimates of one image, judged the same on every CPU and seed
# --------------------------------------------------------------------------------------------

# The variance floor: a pixel's estimate is only known to float32 round-off, whatever its
# sample variance says. With pixel-centre sampling every sample of an emitter's pixel is the
# same Le, so its one-pass variance is exactly 0, while the float32 sum of the samples follows
# the SIMD lane count (16 lanes with AVX-512, 8 with AVX2) and moves the mean by 1-2 ulps
# (measured on the Cornell box's emission). The floor's standard deviation is this many ulps of
# the value ...
VARIANCE_FLOOR_ULPS = 8.0
# ... plus this absolute term (AO and radiance units), so a black pixel has a floor too.
VARIANCE_FLOOR_ABS = 1e-9
# A pixel is an outlier when any channel's Welch t exceeds the Sidak threshold over every pixel
# channel at this family-wise level (Mitsuba's render tests use the same).
OUTLIER_ALPHA = MITSUBA_ALPHA


def variance_floor(value) -> np.ndarray:
    """Per element, the variance float32 round-off alone gives an estimate of ``value``:
    (`VARIANCE_FLOOR_ULPS` float32 ulps of \\|value\\| + `VARIANCE_FLOOR_ABS`)^2 (float64)."""
    sigma = VARIANCE_FLOOR_ULPS * float(np.finfo(np.float32).eps) * \
        np.abs(np.asarray(value, dtype=np.float64)) + VARIANCE_FLOOR_ABS
    return sigma * sigma


@dataclass(frozen=True)
class MonteCarloComparison:
    """`compare_estimates` of two Monte Carlo images.

    outliers: (h, w) bool, the pixels whose Welch test fails at the Sidak level;
    outlier_fraction: their share of the pixels; threshold: the Sidak level as a two-sided
    critical \\|z\\| (Welch's critical \\|t\\| is above it by the degrees of freedom);
    pooled_z: (channels,) sum of the differences over the other pixels divided by the square
    root of the sum of both (floored) variances, per channel."""

    outliers: np.ndarray
    outlier_fraction: float
    threshold: float
    pooled_z: np.ndarray


def compare_estimates(a, b, a_variance, b_variance, a_samples: int | None = None,
                      b_samples: int | None = None,
                      alpha: float = OUTLIER_ALPHA) -> MonteCarloComparison:
    """Are ``a`` and ``b`` ((h, w) or (h, w, c)) estimates of the same image? Their variances
    are those of the pixel estimates (of the mean, not of one sample), each raised to
    `variance_floor` of its pixel so that no difference is divided by zero.

    1. Per pixel channel, Welch's t = (a - b) / sqrt(va + vb) with the Welch-Satterthwaite
       degrees of freedom from the sample counts behind each estimate (``a_samples``,
       ``b_samples``: samples per pixel; None: many, a z-test); a pixel whose largest \\|t\\|
       has a two-sided p below the Sidak level 1 - (1 - alpha)^(1/N) over the N pixel channels
       is an outlier.
    2. Per channel, the pooled z over the remaining pixels: sum(a - b) / sqrt(sum(va + vb)).
       A bias of every pixel by a fraction f of the image's mean is seen at about
       f * mean * sqrt(pixels) / sigma standard errors, where one pixel's bias is lost in its
       noise.

    Isolated pixels that differ for a reason outside the estimator (a primary ray exactly
    through a crease between two walls, which a CPU of another vector width sends into the
    other wall) are outliers and leave the pooled test alone."""
    from scipy.special import ndtri
    from scipy.stats import t as student_t

    x, y, _ = _pair(a, b)
    x, y = x.astype(np.float64), y.astype(np.float64)
    variances = []
    for name, v, image in (("a_variance", a_variance, x), ("b_variance", b_variance, y)):
        if v is None:
            v = np.zeros_like(image)
        v = _as_image(name, v).astype(np.float64)
        if v.shape != x.shape:
            raise MetricError(f"{name} {v.shape} does not match the image {x.shape}")
        if np.any(v < 0):
            raise MetricError(f"{name}: negative variance")
        variances.append(np.maximum(v, variance_floor(image)))
    va, vb = variances
    total = va + vb
    diff = x - y
    t_value = np.abs(diff) / np.sqrt(total)
    per_test = 1.0 - (1.0 - alpha) ** (1.0 / x.size)
    threshold = float(-ndtri(per_test / 2.0))
    if a_samples is None and b_samples is None:
        outlier = t_value > threshold
    else:
        # Welch-Satterthwaite: each variance was estimated from n - 1 degrees of freedom.
        dof_a = max((a_samples or 2**30) - 1, 1)
        dof_b = max((b_samples or 2**30) - 1, 1)
        dof = total ** 2 / (va ** 2 / dof_a + vb ** 2 / dof_b)
        outlier = 2.0 * student_t.sf(t_value, dof) < per_test
    if outlier.ndim == 3:
        outlier = outlier.any(axis=2)
    keep = ~outlier
    if x.ndim == 2:
        diff, total = diff[..., None], total[..., None]
    pooled = diff[keep].sum(axis=0) / np.sqrt(total[keep].sum(axis=0)) if keep.any() \
        else np.zeros(diff.shape[2])
    return MonteCarloComparison(outlier, float(outlier.mean()), threshold,
                                np.atleast_1d(pooled))
