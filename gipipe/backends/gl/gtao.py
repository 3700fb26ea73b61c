"""GTAO: horizon-based ground-truth ambient occlusion on the shared G-buffer.

Jimenez, Wu, Pesce, Jarabo 2016, "Practical Realtime Strategies for Accurate Indirect Occlusion"
(Activision ATVI-TR-16-01), with the structure and preset ladder of Intel's XeGTAO (Strugar &
McCalla 2021): a `GTAOSettings` dataclass the user edits, a `GTAOConstants` struct the shader
sees, and one pure function, `gtao_constants`, that derives the second from the first plus the
camera and viewport. The algorithm is ``shaders/gtao.frag.glsl`` (main pass, after
``gtao_prepare.frag.glsl`` packs depth and normal into one texel) and
``shaders/gtao_denoise.frag.glsl`` (depth- and normal-aware 5x5 filter, 0-3 passes).

Per pixel: ``slices`` screen-space directions (rotated per pixel by an R2/Hilbert sequence); along
each, ``steps`` depth samples per side find the horizon angles; the visible arc between them is
integrated in closed form with the cosine weight (the paper's a_hat), so ``ao`` is what the
contract defines (`gipipe.scene.effects.AO_DEFINITION`): 1 = unoccluded, cosine-weighted, occluders
beyond ``radius`` world units ignored. Like every depth-buffer method it cannot see what the
camera does not (occluders off-screen or hidden behind the first surface), and it treats the
depth buffer as a height field (everything behind a visible surface is solid).

Preset ``xegtao`` is XeGTAO 1.30 as it ships at its default quality (the ``XEGTAO_*``
constants below: radius x 1.457, falloff 0.615 ending at the radius, sample distribution power
2, its depth MIP chain, final value power 2.2, the [0.03, 1.5] working range clamped to 1 after
the last denoise, R1 per-step noise, the plain slice mean). Not reproduced even there: its 3x3
edge-aware denoise (here a 5x5 geometric one), its sample reconstruction at texel centres (see
below), the denoising of bent normals (``bent_normals`` gives XeGTAO's per-pixel bent normal as
the ``bent_normal`` AOV, undenoised, full resolution only) and temporal accumulation. Each of
gipipe's own defaults against its XeGTAO value is measured in docs/realtime.md ("Departures").

Where gipipe's defaults differ from XeGTAO, and why (each measured; details in the shader
comments):
- ``slice_normalisation``: the slices' visibility is divided by what the same slices give
  unoccluded, so a lone plane is exactly 1 with any slice count (the plain slice mean bands
  between cos a and cos a + a sin a on a plane tilted by a: down to 0.72 on lone_plane, low).
- horizons are elevations above the tangent plane, from sample points reconstructed *on* the
  slice (the sampled texel's plane met by the ray through the exact sub-pixel sample point), so
  coplanar samples never occlude (AO >= 1 - 2e-5 on a plane seen at 0-85 degrees).
- no depth MIP chain (``depth_mips`` off) and steps spread evenly over the radius (power 1,
  measured better against the reference than XeGTAO's 2: cornell_box RMSE 0.116 vs 0.135), the
  radius itself (no 1.457 multiplier), a hard cut at it (the contract's definition), no final
  power, the clamp to 1 in the main pass, one step jitter per pixel, no thin-occluder heuristic
  (XeGTAO's is off too): ``ao`` stays the contract's quantity.

Settings: `GTAOSettings`, each field declared once with its unit, range and meaning (the table
is docs/settings.md, generated from the declarations).

Presets: ``low`` 1x2, ``medium`` 2x2, ``high`` 3x3 (= ``default``), ``ultra`` 9x3 slices x steps,
as XeGTAO's quality ladder; ``high-multibounce`` adds the multi-bounce fit; ``high-half`` runs
``high`` at half resolution; ``high-temporal`` rotates its noise every frame (XeGTAO with TAA),
``high-taa`` averages 8 such frames reprojected (docs/realtime.md); ``xegtao`` is XeGTAO's defaults (above).
Passes timed: ``gbuffer``, ``ao`` (prepare + main pass), ``denoise``, [``upsample``] per frame
(the frame skeleton, `gipipe.backends.gl.frames`), [``temporal``] once after the frames.

Half resolution (``downsampling = 1``, as SSAO's): the prepare pass takes each 2x2 block's
nearest texel, moved along its tangent plane to the half-resolution texel's centre (so planes stay
planes), the main pass and the denoise run on that grid (a half-resolution pixel is two G-buffer
pixels wide), and the depth-aware upsample of the SSAO backends (``upsample.frag.glsl``) brings
``ao`` back to full resolution, keeping low-resolution texels within
``UPSAMPLE_DEPTH_THRESHOLD`` AO radii of the pixel's depth.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from gipipe.backends.base import (ContractProfile, RenderResult, Settings, ao_radius_setting,
                                  frames_setting, setting, warmup_setting)
from gipipe.backends.gl import blur as filters
from gipipe.backends.gl.context import (PassTimer, bind_textures, fullscreen_quad, get_context,
                                        load_program, timed)
from gipipe.backends.gl.frames import Frame, GLBackend
from gipipe.backends.gl.gbuffer import gbuffer_pass
from gipipe.backends.passes import Pass, PassGraph
from gipipe.errors import GipipeError, SettingsError
from gipipe.scene import load_stage
from gipipe.scoring.temporal import frame_geometry, reproject
from gipipe.shot import frame_index

# ---- Defaults, each with why -----------------------------------------------------------------
# XeGTAO's "High" preset: 3 slices x 3 steps per side, its recommended quality/cost balance.
DEFAULT_SLICES = 3
DEFAULT_STEPS = 3
# Distance fade: none, a hard cut at the radius, because the contract bounds AO rays by the radius
# exactly. Measured on stages/wall_foot.usda (96 px, 3x3, vs the closed form): a band of 0.1
# centred on the radius adds +0.004 mean bias near the wall, 0.3 adds +0.015 (and against the
# reference, 0.1 is equal or worse on the four stages below). XeGTAO's 0.615 (a
# band ending at the radius) is there to hide popping in motion, a look rather than the definition.
DEFAULT_FALLOFF_RANGE = 0.0
# Steps spread evenly over the radius (power 1). XeGTAO's SampleDistributionPower 2 crowds them
# near the centre, which suits its depth MIP chain (far samples read coarser levels); this
# version reads full-resolution depth only, and against the reference (stages cornell_box,
# wall_foot, hallway, forest at 96 px, 3x3, 256 spp Mitsuba AO) power 1 lowers the AO RMSE on
# all four: 0.135 -> 0.116, 0.037 -> 0.025, 0.066 -> 0.059, 0.059 -> 0.055.
DEFAULT_SAMPLE_DISTRIBUTION_POWER = 1.0
# XeGTAO's "pixel too close" threshold: a first step under ~1 px would re-read the centre texel.
DEFAULT_MIN_STEP_PIXELS = 1.3
# One denoise pass turns the per-pixel slice rotation (5x5 R2/Hilbert neighbourhood) into a
# smooth result; XeGTAO defaults to one pass too.
DEFAULT_DENOISE_PASSES = 1
# 2 % of the view depth off the centre's tangent plane: far above float32 depth noise (1e-7),
# narrow enough that a step of 1 unit seen from 50 (a box on a floor) is an edge.
DEFAULT_DENOISE_DEPTH_TOLERANCE = 0.02
# Normals more than 30 degrees apart get no weight: the two faces of a right-angle crease (where
# AO varies fastest) are never averaged, while a tessellated curve (a few degrees per facet) is.
DEFAULT_DENOISE_NORMAL_TOLERANCE_DEG = 30.0

# Half resolution: low-resolution texels farther in depth than this many AO radii from a pixel
# are not interpolated into it (the SSAO blur's default, 0.2 radii).
UPSAMPLE_DEPTH_THRESHOLD = 0.2

# XeGTAO 1.30's defaults (XeGTAO.h, XE_GTAO_DEFAULT_*), the ``xegtao`` preset; gipipe's own
# defaults above depart from them, each measured (docs/realtime.md, "Departures").
XEGTAO_RADIUS_MULTIPLIER = 1.457          # "counter inherent screen space biases"
XEGTAO_FALLOFF_RANGE = 0.615              # a fade over the outer 61.5 % of the radius
XEGTAO_SAMPLE_DISTRIBUTION_POWER = 2.0    # "small crevices more important than big surfaces"
XEGTAO_THIN_OCCLUDER_COMPENSATION = 0.0   # off in XeGTAO too (gipipe has no such heuristic)
XEGTAO_FINAL_VALUE_POWER = 2.2
# XeGTAO keeps the main pass' term in [0.03, 1.5] ("disallow total occlusion"; the raw term
# overshoots 1 and averages back) and clamps to 1 only after the last denoise pass.
XEGTAO_MIN_VISIBILITY = 0.03
# The depth MIP chain: 5 levels below the full one, sampled at round(log2(step px) - 3.30),
# prefiltered with the depths in front of a block's farthest faded out over XeGTAO's falloff
# of 0.75 x the effect radius (its "found empirically" range scale).
XEGTAO_DEPTH_MIP_LEVELS = 5
XEGTAO_DEPTH_MIP_SAMPLING_OFFSET = 3.30
XEGTAO_DEPTH_MIP_RANGE_SCALE = 0.75
XEGTAO_OCCLUSION_TERM_SCALE = 1.5
# XeGTAO with TAA: NoiseIndex = frameCounter % 64, and its sequence steps by 288 per index
# (XeGTAO.hlsli, SpatioTemporalNoise): 64 frames cycle through distinct slice rotations.
XEGTAO_TEMPORAL_NOISE_PERIOD = 64
XEGTAO_NOISE_INDEX_STEP = 288
MAX_TEMPORAL_FRAMES = 64         # one full cycle of XeGTAO's noise rotations
# history frames kept per process (raw AO and geometry of the previous time codes), so a shot
# rendered in order renders each frame once; older entries are dropped first.
TEMPORAL_HISTORY_ENTRIES = 128

MAX_SLICES = 32
MAX_STEPS = 32
MAX_DENOISE_PASSES = 3


@dataclass(frozen=True)
class GTAOSettings(Settings):
    """What the user edits; docs/settings.md tables every field (generated from these)."""

    slices: int = setting(DEFAULT_SLICES, unit="directions", range=f"[1, {MAX_SLICES}]",
                          tune=(1, 2, 3, 5, 9), cost=True,
                          doc="directions per pixel: the paper's N_d (XeGTAO SliceCount)")
    steps: int = setting(DEFAULT_STEPS, unit="samples", range=f"[1, {MAX_STEPS}]",
                         tune=(1, 2, 3, 5), cost=True,
                         doc="depth samples per side of each slice: the paper's N_s")
    radius: float = ao_radius_setting()
    # A sample's occlusion fades linearly from full at radius (1 - falloff_range / 2) to none
    # at radius (1 + falloff_range / 2) (or, with falloff_ends_at_radius, over the band ending
    # at the radius).
    falloff_range: float = setting(DEFAULT_FALLOFF_RANGE, unit="fraction of radius",
                                   range="[0, 1]", tune=(0.0, 0.3, 0.6),
                                   doc="width of the distance fade; 0 = hard cut")
    sample_distribution_power: float = setting(
        DEFAULT_SAMPLE_DISTRIBUTION_POWER, range="[1, 4]", tune=(1.0, 1.5, 2.0, 3.0),
        doc="step k of N sits at ((k + jitter) / N)^power of the screen radius")
    min_step_pixels: float = setting(DEFAULT_MIN_STEP_PIXELS, unit="pixels", range="[0.5, 8]",
                                     tune=(1.0, 1.3, 2.0),
                                     doc="the nearest step's least distance from the centre")
    denoise_passes: int = setting(DEFAULT_DENOISE_PASSES, unit="passes",
                                  range=f"[0, {MAX_DENOISE_PASSES}]", tune=(0, 1, 2), cost=True,
                                  doc="passes of the depth-aware 5x5 filter")
    downsampling: int = setting(0, range="[0, 1]", tune=(0, 1),
                                doc="1 = AO at half resolution, upsampled depth-aware "
                                    "(module doc)")
    denoise_depth_tolerance: float = setting(
        DEFAULT_DENOISE_DEPTH_TOLERANCE, unit="fraction of view depth", range="(0, 1]",
        tune=(0.01, 0.02, 0.05),
        doc="neighbours farther than this from the centre's tangent plane get no weight")
    denoise_normal_tolerance: float = setting(
        DEFAULT_DENOISE_NORMAL_TOLERANCE_DEG, unit="degrees", range="(0, 180]",
        tune=(15.0, 30.0, 60.0),
        doc="neighbours whose normal is this far from the centre's get no weight")
    slice_normalisation: bool = setting(
        True, tune=True, doc="divide the slices' visibility by their unoccluded weight (exact "
                             "1 on planes with few slices), not the paper's plain mean")
    radius_multiplier: float = setting(1.0, range="(0, 4]", tune=(0.8, 1.0, 1.25, 1.5),
                                       doc="the effect radius is radius times this (XeGTAO "
                                           "RadiusMultiplier 1.457)")
    falloff_ends_at_radius: bool = setting(
        False, doc="the distance fade ends at the radius (XeGTAO), not centred on it")
    final_value_power: float = setting(1.0, range="[0.1, 8]", tune=(0.8, 1.0, 1.25, 1.6),
                                       doc="ao = visibility^power after the slice mean "
                                           "(XeGTAO FinalValuePower 2.2)")
    clamp_after_denoise: bool = setting(
        False, doc="XeGTAO's range: [0.03, 1.5] in the main pass, 1 after the last denoise; "
                   "False = [0, 1] in the main pass")
    per_step_noise: bool = setting(
        False, tune=True,
        doc="XeGTAO's R1 step jitter per (slice, step); False = one jitter per pixel")
    # XeGTAO's chain: 5 prefiltered levels, level round(log2(step pixels) - 3.3), read at the
    # exact sample point; False = full-resolution depth and the texel's plane for every step.
    depth_mips: bool = setting(False, doc="far steps read XeGTAO's prefiltered depth MIP chain")
    # (h, w, 3) unit world-space bent normals (XeGTAO's extension of the paper's Algorithm 2)
    # from the main pass, not denoised; 0 on the sky.
    bent_normals: bool = setting(False, doc="also the bent_normal AOV (world space, raw)")
    multi_bounce: bool = setting(
        False, doc="the paper's multi-bounce albedo fit (ao is then no longer the contract's)")
    noise: bool = setting(True, doc="per-pixel slice rotation and step jitter; False = the "
                          "same slices everywhere (banding)")
    noise_seed: int = setting(0, range="[0, inf)", doc="offsets the noise sequence; a seed "
                              "gives bit-identical output run to run")
    # XeGTAO rotates its noise per frame only with TAA on (NoiseIndex = frameCounter % 64);
    # off by default, so a still shot renders bit-identical frames.
    temporal_noise: bool = setting(False, doc="rotate the noise every frame: the frame index "
                                   "(gipipe.shot.frame_index) modulo 64 is added to the seed, "
                                   "as XeGTAO with TAA")
    # A box filter over a fixed history (not an engine's exponential one), so a frame's result
    # does not depend on which frames this process rendered before it.
    temporal_frames: int = setting(1, unit="frames", range=f"[1, {MAX_TEMPORAL_FRAMES}]",
                                   doc="average this frame and the time codes before it, each "
                                       "reprojected with the G-buffer's depth and both cameras "
                                       "(1 = off)")
    frames: int = frames_setting()
    warmup: int = warmup_setting()

    def check(self) -> None:
        if self.bent_normals and self.downsampling:
            raise SettingsError("GTAOSettings: bent_normals needs downsampling=0 (they are not "
                                "upsampled)")


@dataclass(frozen=True)
class GTAOConstants:
    """What the shaders see (uniforms and defines), derived by `gtao_constants`. Pure data."""

    viewport_size: tuple[float, float]      # (w, h) pixels
    window_origin: tuple[float, float]      # (left, bottom) of the window
    window_pixel: tuple[float, float]       # window extent of one pixel (x, y)
    orthographic: bool
    radius: float                           # world units
    radius_pixels: float                    # px of `radius` at depth 1 (persp.) / any depth (ortho)
    min_step_pixels: float
    sample_distribution_power: float
    falloff_far: float                      # world units: no occlusion at or beyond
    falloff_inv_width: float                # 1 / world units
    noise_index_offset: int
    noise_amount: float
    plane_tolerance: float                  # denoise: relative distance off the tangent plane
    normal_cos_tolerance: float             # denoise: cosine of the normal tolerance
    final_value_power: float
    output_range: tuple[float, float]       # the main pass clamps ao to it
    denoise_output_max: float               # the last denoise pass clamps to it (1e30: none)
    slices: int
    steps: int
    slice_normalisation: bool
    multi_bounce: bool
    per_step_noise: bool
    bent_normals: bool
    depth_mips: bool
    depth_mip_offset: float                 # XeGTAO DepthMIPSamplingOffset
    depth_mip_falloff: tuple[float, float]  # prefilter weight = clamp(dz * mul + add, 0, 1)

    @property
    def defines(self) -> dict[str, int]:
        return {"GTAO_SLICE_COUNT": self.slices, "GTAO_STEPS_PER_SIDE": self.steps,
                "GTAO_ORTHOGRAPHIC": int(self.orthographic),
                "GTAO_SLICE_NORMALISATION": int(self.slice_normalisation),
                "GTAO_MULTI_BOUNCE": int(self.multi_bounce),
                "GTAO_PER_STEP_NOISE": int(self.per_step_noise),
                "GTAO_BENT_NORMALS": int(self.bent_normals),
                "GTAO_DEPTH_MIPS": int(self.depth_mips)}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def window_from_projection(projection: np.ndarray, orthographic: bool) -> tuple[float, ...]:
    """(left, right, bottom, top) of the view-space window a clip-from-view matrix maps to
    NDC [-1, 1]^2: tangent units at depth 1 (perspective) or view units (orthographic).

    The G-buffer's view space is the camera's rigid frame (`gipipe.backends.gl.gbuffer`);
    reading the window back from the projection it was drawn with keeps the reconstruction
    exact. Only frustum / box matrices (no shear) are accepted.
    """
    p = np.asarray(projection, np.float64)
    if orthographic:
        ok = abs(p[0, 1]) + abs(p[0, 2]) + abs(p[1, 0]) + abs(p[1, 2]) + abs(p[3, 2]) < 1e-12
        x0, x1 = (-1 - p[0, 3]) / p[0, 0], (1 - p[0, 3]) / p[0, 0]
        y0, y1 = (-1 - p[1, 3]) / p[1, 1], (1 - p[1, 3]) / p[1, 1]
    else:
        w = -p[3, 2]
        ok = (abs(p[0, 1]) + abs(p[1, 0]) + abs(p[0, 3]) + abs(p[1, 3]) < 1e-12 * abs(p[0, 0])
              and abs(p[3, 0]) + abs(p[3, 1]) < 1e-12 and w > 0)
        a, b = p[0, 0] / w, p[0, 2] / w
        c, d = p[1, 1] / w, p[1, 2] / w
        # x_ndc = a * (x / -z) - b  ->  x / -z = (x_ndc + b) / a
        x0, x1 = (-1 + b) / a, (1 + b) / a
        y0, y1 = (-1 + d) / c, (1 + d) / c
    if not ok:
        raise GipipeError("gtao: the projection is sheared (not a frustum or box matrix); fix: "
                          "pass the G-buffer's projection")
    return (float(x0), float(x1), float(y0), float(y1))


def gtao_constants(settings: GTAOSettings, camera, viewport: tuple[int, int], *,
                   ao_radius: float, projection: np.ndarray | None = None,
                   frame_index: int = 0) -> GTAOConstants:
    """Settings + camera + viewport -> the constants the shaders see (no GL, no side effects).

    camera: `gipipe.scene.camera.Camera`; viewport: (w, h) pixels; ao_radius: the AO radius of the
    render in world units, as `Backend.render` resolved it (`Backend.ao_radius`: ``radius`` 0 =
    the stage's); projection: the G-buffer's clip-from-view matrix (default
    ``camera.projection_matrix()``).
    """
    w, h = int(viewport[0]), int(viewport[1])
    orthographic = camera.projection == "orthographic"
    if projection is None:
        projection = camera.projection_matrix()
    left, right, bottom, top = window_from_projection(projection, orthographic)
    pixel = ((right - left) / w, (top - bottom) / h)
    radius = float(ao_radius) * float(settings.radius_multiplier)
    # Screen radius in pixels: the world radius over one pixel's footprint (x), at depth 1 for a
    # perspective camera (the shader divides by the depth) or everywhere for an orthographic one.
    radius_pixels = radius / pixel[0]
    band = settings.falloff_range * radius
    # XeGTAO fades from radius (1 - range) to the radius; gipipe's band is centred on it.
    falloff_far = radius if settings.falloff_ends_at_radius else radius + 0.5 * band
    # A hard cut (band 0) is the limit of a very narrow band: 1e-6 of the radius.
    falloff_inv_width = 1.0 / max(band, 1e-6 * radius)
    return GTAOConstants(
        viewport_size=(float(w), float(h)), window_origin=(float(left), float(bottom)),
        window_pixel=(float(pixel[0]), float(pixel[1])), orthographic=orthographic,
        radius=radius, radius_pixels=float(radius_pixels),
        min_step_pixels=float(settings.min_step_pixels),
        sample_distribution_power=float(settings.sample_distribution_power),
        falloff_far=float(falloff_far), falloff_inv_width=float(falloff_inv_width),
        # XeGTAO steps its sequence by 288 per frame index; the seed offsets the frame index.
        noise_index_offset=(int(settings.noise_seed) + (
            int(frame_index) % XEGTAO_TEMPORAL_NOISE_PERIOD if settings.temporal_noise else 0))
        * XEGTAO_NOISE_INDEX_STEP % 65536,
        noise_amount=1.0 if settings.noise else 0.0,
        plane_tolerance=float(settings.denoise_depth_tolerance),
        normal_cos_tolerance=float(math.cos(math.radians(settings.denoise_normal_tolerance))),
        final_value_power=float(settings.final_value_power),
        # Without a denoise pass the main pass is the last one: it clamps to 1 itself.
        output_range=((XEGTAO_MIN_VISIBILITY,
                       XEGTAO_OCCLUSION_TERM_SCALE if settings.denoise_passes else 1.0)
                      if settings.clamp_after_denoise else (0.0, 1.0)),
        denoise_output_max=1.0 if settings.clamp_after_denoise else 1e30,
        slices=int(settings.slices), steps=int(settings.steps),
        slice_normalisation=bool(settings.slice_normalisation),
        multi_bounce=bool(settings.multi_bounce),
        per_step_noise=bool(settings.per_step_noise),
        bent_normals=bool(settings.bent_normals),
        depth_mips=bool(settings.depth_mips),
        depth_mip_offset=XEGTAO_DEPTH_MIP_SAMPLING_OFFSET,
        depth_mip_falloff=depth_mip_falloff(settings, radius))


def depth_mip_falloff(settings: GTAOSettings, radius: float) -> tuple[float, float]:
    """(mul, add) of XeGTAO's XeGTAO_DepthMIPFilter weights for an effect radius (world units,
    the multiplier applied): w = clamp((max_depth - depth) mul + add, 0, 1)."""
    effect = XEGTAO_DEPTH_MIP_RANGE_SCALE * radius
    falloff_range = XEGTAO_FALLOFF_RANGE * effect
    falloff_from = effect * (1.0 - settings.falloff_range)
    return (-1.0 / falloff_range, falloff_from / falloff_range + 1.0)


def half_resolution(c: GTAOConstants, full_size: tuple[int, int]) -> GTAOConstants:
    """The constants of the half-resolution grid: one texel = 2x2 G-buffer pixels (the last
    column / row may hang over the window's edge when the size is odd), radius in its pixels."""
    w, h = (-(-int(x) // 2) for x in full_size)
    return dataclasses.replace(
        c, viewport_size=(float(w), float(h)),
        window_pixel=(2.0 * c.window_pixel[0], 2.0 * c.window_pixel[1]),
        radius_pixels=0.5 * c.radius_pixels)


def _set_uniform(program, name: str, value) -> None:
    if name in program:  # the compiler drops unused uniforms
        program[name].value = value


def _depth_mip_chain(ctx, depth_normal, c: GTAOConstants):
    """XeGTAO's depth MIP levels 1..5 of the main pass' (depth, normal) texture
    (``gtao_depth_mip.frag.glsl``): ([R32F textures], [their framebuffers]), level L at
    (w >> L, h >> L), at least 1 x 1."""
    import moderngl


    program = load_program("fullscreen.vert.glsl", "gtao_depth_mip.frag.glsl")
    _set_uniform(program, "u_falloff_mul", c.depth_mip_falloff[0])
    _set_uniform(program, "u_falloff_add", c.depth_mip_falloff[1])
    vao = fullscreen_quad(ctx, program)
    textures, framebuffers = [], []
    source = depth_normal
    w, h = (int(x) for x in c.viewport_size)
    try:
        for level in range(1, XEGTAO_DEPTH_MIP_LEVELS + 1):
            size = (max(1, w >> level), max(1, h >> level))
            texture = ctx.texture(size, 1, dtype="f4")
            texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
            framebuffer = ctx.framebuffer([texture])
            textures.append(texture)
            framebuffers.append(framebuffer)
            bind_textures(program, {"u_depth_level": source})
            framebuffer.use()
            ctx.viewport = (0, 0) + size
            vao.render(moderngl.TRIANGLES)
            source = texture
    finally:
        vao.release()
    return textures, framebuffers


def _set_common(program, c: GTAOConstants) -> None:
    _set_uniform(program, "u_viewport_size", c.viewport_size)
    _set_uniform(program, "u_window_origin", c.window_origin)
    _set_uniform(program, "u_window_pixel", c.window_pixel)


_HISTORY: dict[tuple, tuple] = {}   # (digest, settings, frame index) -> (raw AO, geometry)


def _remember(key: tuple, value: tuple) -> None:
    while len(_HISTORY) >= TEMPORAL_HISTORY_ENTRIES:
        _HISTORY.pop(next(iter(_HISTORY)))
    _HISTORY[key] = value


def _history_geometry(scene, camera):
    """`gipipe.scoring.temporal.FrameGeometry` of ``scene`` through ``camera`` (default its own)."""

    if camera is not None:
        scene = dataclasses.replace(scene, camera=camera)
    return frame_geometry(scene)


class GTAOBackend(GLBackend):
    """``gtao``: horizon-based AO (Jimenez et al. 2016 / XeGTAO). AOV: ``ao``."""

    name: ClassVar[str] = "gtao"
    Settings: ClassVar[type[Settings]] = GTAOSettings
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "low": {"slices": 1, "steps": 2},
        "medium": {"slices": 2, "steps": 2},
        "high": {"slices": 3, "steps": 3},
        "ultra": {"slices": 9, "steps": 3},
        "high-multibounce": {"slices": 3, "steps": 3, "multi_bounce": True},
        "high-half": {"slices": 3, "steps": 3, "downsampling": 1},
        # high with XeGTAO's per-frame noise rotation, the input of an engine's TAA: measures
        # what the rotation alone costs in flicker (docs/scoring.md, Flicker).
        "high-temporal": {"slices": 3, "steps": 3, "temporal_noise": True},
        # high-temporal averaged over 8 reprojected frames: a box-filter TAA (docs/realtime.md).
        "high-taa": {"slices": 3, "steps": 3, "temporal_noise": True, "temporal_frames": 8},
        # XeGTAO 1.30 as it ships, at its default quality (High, 3 x 3, one denoise pass):
        # every XEGTAO_* default, its plain slice mean, its output range and step noise.
        "xegtao": {"slices": 3, "steps": 3, "denoise_passes": 1, "depth_mips": True,
                   "radius_multiplier": XEGTAO_RADIUS_MULTIPLIER,
                   "falloff_range": XEGTAO_FALLOFF_RANGE, "falloff_ends_at_radius": True,
                   "sample_distribution_power": XEGTAO_SAMPLE_DISTRIBUTION_POWER,
                   "final_value_power": XEGTAO_FINAL_VALUE_POWER, "clamp_after_denoise": True,
                   "per_step_noise": True, "slice_normalisation": False},
        "default": {"slices": 3, "steps": 3},
    }
    effects: ClassVar[frozenset[str]] = frozenset({"ao"})
    screen_space = True
    description: ClassVar[str] = "GTAO (Jimenez et al. 2016, XeGTAO presets) on the moderngl G-buffer"
    contract_profile: ClassVar[ContractProfile] = ContractProfile(
        "low", {"frames": 1, "warmup": 0}, ao_drop=0.05)

    def passes(self, scene, settings: GTAOSettings, plan):
        # ao: the prepare and main passes (one timing); each later pass refines the AO.
        chain = [gbuffer_pass(), Pass("ao", reads=("depth", "normal", "albedo"),
                                      writes=("ao_main",))]
        steps = [("denoise", settings.denoise_passes > 0),
                 ("upsample", settings.downsampling > 0),
                 # the history needs the stage's time codes (`_accumulate`)
                 ("temporal", settings.temporal_frames > 1 and scene.time is not None)]
        for name, declared in steps:
            if declared:
                chain.append(Pass(name, reads=(chain[-1].writes[0], "depth"),
                                  writes=(f"ao_{name}",)))
        return PassGraph(self.name, chain, {"ao": chain[-1].writes[:1]})

    def _render(self, scene, settings: GTAOSettings, plan, *, ao_radius: float,
                camera=None) -> RenderResult:
        """AO of ``scene`` through ``camera`` (default ``scene.camera``), on the frame skeleton
        (`GLBackend.frames_result`): ``settings.warmup`` untimed frames then ``settings.frames``
        timed ones (`_frame`: AO, denoise, [upsample] on the G-buffer); the AOV comes from the
        last frame (all frames are bit-identical). With ``temporal_frames`` > 1 it is then
        averaged with the history (`_accumulate`), once, after the frames."""
        constants: dict = {}

        def body(frame: Frame, read: bool):
            return self._frame(frame, scene, settings, ao_radius, constants, read=read), []

        result = self.frames_result(scene, settings, plan, body, camera=camera)
        result.metadata["gtao"] = constants
        if settings.temporal_frames > 1:
            timer = PassTimer(get_context())   # the one "temporal" sample, after the frames
            result.add("ao", self._accumulate(scene, settings, camera, result.aovs["ao"].data,
                                              timer, result.log))
            result.timings_ms.update(timer.ms)
        result.log.append(f"gtao {settings.slices}x{settings.steps}, radius "
                          f"{constants['radius']:g}, {settings.denoise_passes} denoise pass(es)")
        return result

    def _accumulate(self, scene, settings: GTAOSettings, camera, ao: np.ndarray, timer,
                    log: list[str]) -> np.ndarray:
        """The mean of this frame's ``ao`` and the ``temporal_frames - 1`` previous time codes'
        AO, each reprojected into this frame (`GTAOSettings.temporal_frames`)."""

        if scene.time is None:
            log.append("temporal_frames: the stage has no time code; no history averaged")
            return ao
        single = settings.replace(temporal_frames=1, warmup=0, frames=1)
        current = _history_geometry(scene, camera)
        history = []
        for back in range(1, settings.temporal_frames):
            previous = load_stage(scene.path, time=scene.time - back,
                                  camera=scene.camera.path, resolution=scene.camera.resolution)
            key = (previous.digest(), single.to_json(), frame_index(previous))
            if key not in _HISTORY:
                plan = previous.effects.restricted({"ao"})
                frame = self.render(previous, single, plan, camera=camera).aovs["ao"].data
                _remember(key, (frame, _history_geometry(previous, camera)))
            history.append(_HISTORY[key])
        with timed(timer, "temporal"):
            total, count = ao.astype(np.float64), np.ones(ao.shape)
            for frame, geometry in history:
                reprojection = reproject(geometry, current)
                total += reprojection.warp(frame)
                count += reprojection.valid
        surfaces = current.surfaces
        kept = float(count[surfaces].mean() - 1) if surfaces.any() else 0.0
        log.append(f"temporal accumulation: {settings.temporal_frames} frames, "
                   f"{kept:.2f} of {settings.temporal_frames - 1} history frames per surface "
                   "pixel on average (the rest disoccluded)")
        return (total / count).astype(np.float32)

    def _frame(self, frame: Frame, scene, settings: GTAOSettings, ao_radius: float,
               constants: dict, *, read: bool) -> dict:
        """GTAO's passes on ``frame`` (`gipipe.backends.gl.frames.Frame`): prepare + main pass
        (timed as ``ao``), then [denoise] and [upsample] where ``frame.schedule`` has them.
        Returns, when ``read``, {"ao": (h, w) float32, ["bent_normal": (h, w, 3) float32, world
        space]}, else {}; the frame's `GTAOConstants` go into ``constants``
        (``metadata["gtao"]``)."""
        import moderngl

        ctx = get_context()
        gbuffer, timer = frame.gbuffer, frame.timer
        full_size = (gbuffer.width, gbuffer.height)
        full = gtao_constants(settings, gbuffer.camera, full_size, ao_radius=ao_radius,
                              projection=gbuffer.projection, frame_index=frame_index(scene))
        c = half_resolution(full, full_size) if settings.downsampling else full
        w, h = (int(x) for x in c.viewport_size)
        constants.update(c.to_dict())
        # The refining passes run as the schedule says (`passes`: one per setting that asks).
        denoise, upsample = "denoise" in frame.schedule, "upsample" in frame.schedule
        # Target 0: the prepare pass's (depth, normal); 1 and 2: AO (ping-pong for the denoise).
        targets = [frame.keep(ctx.texture((w, h), 4, dtype="f4"))
                   for _ in range(3 if denoise else 2)]
        framebuffers = [frame.keep(ctx.framebuffer([t])) for t in targets]
        bent = None
        if settings.bent_normals:   # the main pass writes both (full resolution only)
            bent = frame.keep(ctx.texture((w, h), 4, dtype="f4"))
            targets.append(bent)
            framebuffers.append(frame.keep(ctx.framebuffer([targets[1], bent])))
        main_framebuffer = framebuffers[-1] if bent is not None else framebuffers[1]
        for t in targets:
            t.filter = (moderngl.NEAREST, moderngl.NEAREST)

        ctx.disable(moderngl.DEPTH_TEST | moderngl.BLEND)
        ctx.viewport = (0, 0, w, h)
        with timer("ao"):  # prepare + main pass
            program = load_program("fullscreen.vert.glsl", "gtao_prepare.frag.glsl",
                                   {"GTAO_DOWNSAMPLE": int(settings.downsampling),
                                    "GTAO_ORTHOGRAPHIC": int(c.orthographic)})
            _set_common(program, c)
            _set_uniform(program, "u_full_window_pixel", full.window_pixel)
            bind_textures(program, {"u_depth": gbuffer.depth, "u_normal": gbuffer.normal})
            framebuffers[0].use()
            vao = fullscreen_quad(ctx, program)
            vao.render(moderngl.TRIANGLES)
            vao.release()

            program = load_program("fullscreen.vert.glsl", "gtao.frag.glsl", c.defines)
            _set_common(program, c)
            for name, value in (
                    ("u_radius_pixels", c.radius_pixels),
                    ("u_min_step_pixels", c.min_step_pixels),
                    ("u_sample_distribution_power", c.sample_distribution_power),
                    ("u_falloff_far", c.falloff_far),
                    ("u_falloff_inv_width", c.falloff_inv_width),
                    ("u_noise_index_offset", c.noise_index_offset),
                    ("u_noise_amount", c.noise_amount),
                    ("u_final_value_power", c.final_value_power),
                    ("u_output_range", c.output_range)):
                _set_uniform(program, name, value)
            samplers = {"u_depth_normal": targets[0], "u_albedo": gbuffer.albedo}
            if settings.depth_mips:
                mips, mip_framebuffers = _depth_mip_chain(ctx, targets[0], c)
                for resource in mips + mip_framebuffers:
                    frame.keep(resource)
                samplers.update({f"u_depth_mip{level}": texture
                                 for level, texture in enumerate(mips, start=1)})
                _set_uniform(program, "u_depth_mip_offset", c.depth_mip_offset)
                ctx.viewport = (0, 0, w, h)
            bind_textures(program, samplers)     # after the chain's passes, which bind units
            main_framebuffer.use()
            vao = fullscreen_quad(ctx, program)
            vao.render(moderngl.TRIANGLES)
            vao.release()
        current = 1
        if denoise:
            with timer("denoise"):
                program = load_program("fullscreen.vert.glsl", "gtao_denoise.frag.glsl",
                                       {"GTAO_ORTHOGRAPHIC": int(c.orthographic)})
                _set_common(program, c)
                _set_uniform(program, "u_plane_tolerance", c.plane_tolerance)
                _set_uniform(program, "u_normal_cos_tolerance", c.normal_cos_tolerance)
                vao = fullscreen_quad(ctx, program)
                for index in range(settings.denoise_passes):
                    last_pass = index == settings.denoise_passes - 1
                    _set_uniform(program, "u_output_max",
                                 c.denoise_output_max if last_pass else 1e30)
                    bind_textures(program, {"u_packed": targets[current]})
                    framebuffers[3 - current].use()
                    vao.render(moderngl.TRIANGLES)
                    current = 3 - current
                vao.release()
        result = targets[current]
        if upsample:
            with timer("upsample"):   # (ao, depth, ...) is the blur's packed layout
                result = filters.depth_aware_upsample(
                    frame.targets, result, None, gbuffer, settings.downsampling, 0.0,
                    UPSAMPLE_DEPTH_THRESHOLD * c.radius, packed=True)
        if not read:
            return {}
        rw, rh = result.size
        data = np.frombuffer(result.read(), np.float32).reshape(rh, rw, result.components)
        aovs = {"ao": np.ascontiguousarray(data[::-1, :, 0])}
        if bent is not None:
            view = np.frombuffer(bent.read(), np.float32).reshape(h, w, 4)[::-1, :, :3]
            # view -> world: the transpose of view_from_world's rotation (a rigid frame).
            rotation = np.asarray(gbuffer.view_from_world, np.float64)[:3, :3]
            aovs["bent_normal"] = np.ascontiguousarray((view @ rotation).astype(np.float32))
        return aovs
