"""Temporal stability over a shot: how much an approximation flickers, beyond the reference.

A still frame hides what a user sees over a shot: noise that crawls, a halo that trails a moving
occluder, AO that pops as the camera moves. This module measures it against the reference, so a
camera that reveals new surfaces or a light that moves is not counted as flicker.

Reprojection (`reproject`). Every surface pixel p of frame t+1 is lifted to the world with its
exact view depth (the geometry AOVs', `gipipe.scoring.regions.geometry_regions`) and frame t+1's
camera, projected into frame t's camera, and frame t's image is read there bilinearly (4 taps with
weights w_k, sum 1). A pixel is dropped (disoccluded) when it falls outside frame t, when a tap is
not a surface pixel of frame t (background, emitter), or when a tap's depth in frame t disagrees
with the point's depth seen from camera t by more than `DISOCCLUSION_DEPTH_REL` of it plus the
tap's one-sided depth step to its neighbours (so a plane seen at a grazing angle is not dropped,
a silhouette is). The world is taken as static between the two frames: a moving object's pixels
reproject onto whatever camera t saw there, and the reference's own change cancels that part.

Flicker (`Flicker`; docs/scoring.md, "Flicker"). With E_t = A_t - R_t the approximation's error
image at frame t (A the approximation, R the mean reference) and W[.] the reprojection of frame t
onto frame t+1, the residual of pixel p, channel c is

    r = E_{t+1}(p) - W[E_t](p) = (A_{t+1} - W[A_t]) - (R_{t+1} - W[R_t])

(the approximation's change minus the reference's own change), and

    flicker^2 = sum r^2 / sum (1 + sum_k w_k^2)       over the valid pixels and channels

summed over every consecutive pair of the shot (a pair's value: its own sums). It is in the AOV's
units (AO: unitless; radiance: W / (sr unit^2)) and reads as the standard deviation sigma of
independent per-frame noise that would explain the change: white noise of standard deviation
sigma per pixel and frame gives E[r^2] = sigma^2 (1 + sum_k w_k^2) exactly, whatever the motion. A
deterministic approximation of a static shot (camera, objects and lights still) has flicker 0:
its frames and the reference's (same seed, same cached render) are identical.

Noise floor: the reference's own noise enters r through R_{t+1} and W[R_t]; with independent
noise per frame (per-pixel variance v from the reference's variance layers) its share of the
flicker is

    floor^2 = sum (v_{t+1} + sum_k w_k^2 v_t) / sum (1 + sum_k w_k^2)

A flicker at or below its floor cannot be told from the reference's noise. The formula holds for
noise independent between frames (measured: reseeded renders flicker at 1.00-1.02 of it). The
reference of `gipipe score` keeps one seed for every frame, so its noise is partly repeated
between frames and the floor is an upper bound: on identical frames the noise cancels exactly;
along the hallway_walk path the reference's own flicker is 0.88-0.90 of its floor at 16 spp.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gipipe.scene.camera import Camera
from gipipe.io.csv import FLICKER_REGION, SHOT_FRAME
from gipipe.scoring.regions import geometry_regions

# A tap agrees with the reprojected point when their depths (seen from camera t) differ by less
# than this fraction of the depth plus the tap's depth step to its neighbours. 1 % is well above
# float32 depth precision (1e-7 relative) and the bilinear tap spacing on a fronto-parallel
# surface, and far below the depth jump at the silhouettes that disocclude.
DISOCCLUSION_DEPTH_REL = 0.01
# A bilinear tap with less weight than this is not read (a pixel centre that reprojects onto a
# pixel centre, up to float64 rounding, reads that pixel alone).
TAP_WEIGHT_EPSILON = 1e-9


@dataclass(frozen=True, eq=False)
class FrameGeometry:
    """What reprojection needs of one frame. depth: (h, w) float64 view depth along -Z in world
    units (+inf on the background); surfaces: (h, w) bool, the ``surfaces`` region."""

    camera: Camera
    depth: np.ndarray
    surfaces: np.ndarray


@dataclass(frozen=True, eq=False)
class Reprojection:
    """Frame t onto frame t+1. taps: (h, w, 4) int flat pixel indices into frame t; weights:
    (h, w, 4) float64 bilinear weights (sum 1 where valid); valid: (h, w) bool."""

    taps: np.ndarray
    weights: np.ndarray
    valid: np.ndarray

    def warp(self, image: np.ndarray) -> np.ndarray:
        """Frame t's ``image`` ((h, w) or (h, w, c)) read at frame t+1's pixels, float64; 0
        where not valid."""
        return _gather(self.taps, self.weights, self.valid, image)

    @property
    def weight_squares(self) -> np.ndarray:
        """(h, w) sum_k w_k^2: the variance a warp keeps of independent per-pixel noise."""
        return (self.weights ** 2).sum(axis=2)


def frame_geometry(scene) -> FrameGeometry | None:
    """The exact depth and surfaces of ``scene``'s camera
    (`gipipe.scoring.regions.geometry_regions`: the geometry AOVs of the registry's geometry
    backend), or None where none can run (then no flicker is measured)."""
    found = geometry_regions(scene)
    if found is None:
        return None
    depth, surfaces = found
    return FrameGeometry(scene.camera, depth, surfaces)


def _view_points(camera: Camera, depth: np.ndarray) -> np.ndarray:
    """(h, w, 3) view-space points of every pixel centre at view depth ``depth``."""
    xy = camera.pixel_centres_view()
    if camera.projection == "perspective":
        return np.concatenate([xy * depth[..., None], -depth[..., None]], axis=-1)
    return np.concatenate([xy, -depth[..., None]], axis=-1)


def _pixel_coordinates(camera: Camera, view: np.ndarray) -> tuple[np.ndarray, ...]:
    """(column, row, depth) of view-space points: continuous pixel coordinates (pixel (i, j)'s
    centre at (i, j), `gipipe.scene.camera`) and view depth."""
    depth = -view[..., 2]
    if camera.projection == "perspective":
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = view[..., 0] / depth, view[..., 1] / depth
    else:
        x, y = view[..., 0], view[..., 1]
    left, right, bottom, top = camera.window
    w, h = camera.resolution
    return (x - left) / (right - left) * w - 0.5, (top - y) / (top - bottom) * h - 0.5, depth


def _depth_steps(depth: np.ndarray) -> np.ndarray:
    """(h, w) per pixel: the smaller of its depth steps to the neighbours on each side, summed
    over x and y (one-sided, so a silhouette next to a pixel does not widen its tolerance)."""
    padded = np.pad(depth, 1, mode="edge")
    with np.errstate(invalid="ignore"):
        centre = padded[1:-1, 1:-1]
        steps = []
        for a, b in ((padded[1:-1, 2:], padded[1:-1, :-2]), (padded[2:, 1:-1], padded[:-2, 1:-1])):
            step = np.fmin(np.abs(a - centre), np.abs(centre - b))
            steps.append(np.where(np.isfinite(step), step, 0.0))
    return steps[0] + steps[1]


def reproject(previous: FrameGeometry, current: FrameGeometry,
              depth_rel: float = DISOCCLUSION_DEPTH_REL) -> Reprojection:
    """Frame ``previous`` (t) onto the pixels of ``current`` (t+1) (module doc, Reprojection)."""
    h, w = current.depth.shape
    if previous.depth.shape != (h, w):
        raise ValueError(f"frames differ in size: {previous.depth.shape} and {(h, w)}")
    seen = current.surfaces & np.isfinite(current.depth)
    depth = np.where(seen, current.depth, 1.0)
    view = _view_points(current.camera, depth)
    world = view @ current.camera.frame[:3, :3].T + current.camera.frame[:3, 3]
    to_previous = previous.camera.world_to_camera
    column, row, expected = _pixel_coordinates(
        previous.camera, world @ to_previous[:3, :3].T + to_previous[:3, 3])
    finite = np.isfinite(column) & np.isfinite(row) & (expected > 0)
    column, row = np.where(finite, column, -10.0), np.where(finite, row, -10.0)
    # A point within 1e-6 pixels of a pixel centre is that centre (float64 rounding of the round
    # trip): a static camera then reads every pixel alone, exactly.
    slack = 1e-6
    column = np.where(np.abs(column - np.round(column)) < slack, np.round(column), column)
    row = np.where(np.abs(row - np.round(row)) < slack, np.round(row), row)
    inside = finite & (column >= -slack) & (row >= -slack) & (column <= w - 1 + slack) & \
        (row <= h - 1 + slack)
    # The last column / row is read as the far tap of its left / upper neighbour (weight 1).
    c0 = np.clip(np.floor(column), 0, w - 2).astype(np.int64)
    r0 = np.clip(np.floor(row), 0, h - 2).astype(np.int64)
    fc, fr = np.clip(column - c0, 0.0, 1.0), np.clip(row - r0, 0.0, 1.0)
    tap_rows = np.stack([r0, r0, r0 + 1, r0 + 1], axis=-1)
    tap_columns = np.stack([c0, c0 + 1, c0, c0 + 1], axis=-1)
    weights = np.stack([(1 - fc) * (1 - fr), fc * (1 - fr), (1 - fc) * fr, fc * fr], axis=-1)
    taps = tap_rows * w + tap_columns
    tap_depth = previous.depth.ravel()[taps]
    tolerance = depth_rel * expected[..., None] + _depth_steps(previous.depth).ravel()[taps]
    with np.errstate(invalid="ignore"):
        agree = np.abs(tap_depth - expected[..., None]) <= tolerance
    # Taps without weight (an exact pixel centre, a static camera) need not agree.
    used = weights > TAP_WEIGHT_EPSILON
    valid = seen & inside & np.all(~used | (agree & previous.surfaces.ravel()[taps]), axis=-1)
    return Reprojection(taps, np.where(valid[..., None], weights, 0.0), valid)


@dataclass
class Flicker:
    """Sums of one pair (or of a whole shot, `Flicker.__add__`) of the module doc's formulas.
    residual: sum r^2; weight: sum (1 + sum w^2); floor_sum: sum (v_{t+1} + sum w^2 v_t)
    (None without variance layers); pixels: valid pixels (channels not counted)."""

    residual: float = 0.0
    weight: float = 0.0
    floor_sum: float | None = 0.0
    pixels: int = 0

    def __add__(self, other: "Flicker") -> "Flicker":
        floor = None if self.floor_sum is None or other.floor_sum is None else \
            self.floor_sum + other.floor_sum
        return Flicker(self.residual + other.residual, self.weight + other.weight, floor,
                       self.pixels + other.pixels)

    @property
    def value(self) -> float | None:
        """The flicker, in the AOV's units (None when no pixel could be reprojected)."""
        return float(np.sqrt(self.residual / self.weight)) if self.weight > 0 else None

    @property
    def floor(self) -> float | None:
        """The reference's noise floor of `value`, same units (None without variances)."""
        if self.floor_sum is None or self.weight <= 0:
            return None
        return float(np.sqrt(self.floor_sum / self.weight))


def pair_flicker(test: tuple[np.ndarray, np.ndarray], reference: tuple[np.ndarray, np.ndarray],
                 reprojection: Reprojection, mask: np.ndarray | None = None,
                 variance: tuple[np.ndarray, np.ndarray] | None = None) -> Flicker:
    """The flicker sums of one consecutive pair.

    test, reference: (frame t, frame t+1) images of one AOV, (h, w) or (h, w, c); mask: (h, w)
    bool pixels of frame t+1 to measure (with the reprojection's valid ones); variance: the
    reference's per-pixel variance at (t, t+1), same shapes, for the noise floor."""
    valid = reprojection.valid if mask is None else reprojection.valid & mask
    error_previous = np.asarray(test[0], np.float64) - reference[0]
    error_current = np.asarray(test[1], np.float64) - reference[1]
    residual = error_current - reprojection.warp(error_previous)
    channels = 1 if residual.ndim == 2 else residual.shape[2]
    squares = residual ** 2 if residual.ndim == 2 else (residual ** 2).sum(axis=2)
    kept = reprojection.weight_squares
    weight = float(((1.0 + kept) * channels)[valid].sum())
    floor = None
    if variance is not None:
        warped = _gather(reprojection.taps, reprojection.weights ** 2, reprojection.valid,
                         variance[0])
        spread = np.asarray(variance[1], np.float64) + warped
        floor = float((spread if spread.ndim == 2 else spread.sum(axis=2))[valid].sum())
    return Flicker(float(squares[valid].sum()), weight, floor, int(valid.sum()))


def _gather(taps: np.ndarray, weights: np.ndarray, valid: np.ndarray,
            image: np.ndarray) -> np.ndarray:
    """sum_k weights_k image(tap k) per pixel, float64, 0 where not ``valid`` (with the squared
    weights: the variance of frame t's warped independent noise, sum_k w_k^2 v_t)."""
    image = np.asarray(image, np.float64)
    flat = image.reshape(-1, *image.shape[2:])
    w = weights if image.ndim == 2 else weights[..., None]
    out = (flat[taps] * w).sum(axis=2)
    return np.where(valid if image.ndim == 2 else valid[..., None], out, 0.0)


def shot_flicker(tests: list[np.ndarray], references: list[np.ndarray],
                 reprojections: list[Reprojection], masks: list[np.ndarray | None] | None = None,
                 variances: list[np.ndarray] | None = None) -> tuple[Flicker, list[Flicker]]:
    """(the shot's pooled flicker, one per consecutive pair) of one AOV.

    tests, references: one image per frame; reprojections: frame i onto frame i+1 (one fewer);
    masks: per frame i+1 (the ``surfaces`` region), or None; variances: the reference's, per
    frame, or None (no floor)."""
    pairs = []
    for i, reprojection in enumerate(reprojections):
        pairs.append(pair_flicker(
            (tests[i], tests[i + 1]), (references[i], references[i + 1]), reprojection,
            None if masks is None else masks[i],
            None if variances is None else (variances[i], variances[i + 1])))
    total = Flicker()
    for pair in pairs:
        total = total + pair
    if variances is None:
        total.floor_sum = None
    return total, pairs


def flicker_rows(labels: list[str], reprojections: list[Reprojection],
                 masks: list[np.ndarray], tests: list[dict[str, np.ndarray]],
                 references: list[dict[str, np.ndarray]],
                 variances: list[dict[str, np.ndarray]]) -> list[dict]:
    """metrics.csv rows (partial: aov, region, frame, metric, value) of one approximation's
    flicker over a shot: per consecutive pair (``frame``: the later frame's label) and for the
    whole shot (``frame`` = `SHOT_FRAME`), metrics ``flicker`` and ``flicker_floor``, for every
    AOV in all frames of both. labels, masks, tests, references, variances: one per frame
    (masks: the `FLICKER_REGION` of each frame); reprojections: frame i onto i+1."""
    rows = []
    aovs = [a for a in references[0] if all(a in t for t in tests)
            and all(a in r for r in references)]
    for aov in aovs:
        have_variance = all(aov in v for v in variances)
        total, pairs = shot_flicker([t[aov] for t in tests], [r[aov] for r in references],
                                    reprojections, masks[1:],
                                    [v[aov] for v in variances] if have_variance else None)
        for frame, flicker in [*zip(labels[1:], pairs), (SHOT_FRAME, total)]:
            if flicker.value is None:    # nothing reprojected (a cut, a frame of background)
                continue
            rows.append({"aov": aov, "region": FLICKER_REGION, "frame": frame,
                         "metric": "flicker", "value": flicker.value})
            if flicker.floor is not None:
                rows.append({"aov": aov, "region": FLICKER_REGION, "frame": frame,
                             "metric": "flicker_floor", "value": flicker.floor})
    return rows
