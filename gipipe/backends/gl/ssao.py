"""``ssao``: screen-space ambient occlusion after the thesis, and the thesis' own as it wrote it.

Alisavakis 2018, *Real Time Graphics Rendering Capabilities of Modern Game Engines*, ch. 3.2.2 and
3.3.3 (after Mittring 2007, "Finding Next Gen - CryEngine 2"), on gipipe's G-buffer
(``gbuffer.py``). Three methods:

    thesis       (preset ``thesis``) the thesis' appendix exactly: its hash kernel, formula,
                 defaults, blur, resolutions and composition (`gipipe.backends.gl.thesis`)
    sphere       (the default) the thesis' formula with gipipe's departures, each named and
                 measured in docs/realtime.md ("Departures"): bias 0.05 (thesis 0.6), the
                 falloff in radii, no occluder beyond the radius, off-screen samples dropped, a
                 seeded mirrored noise tile, a Gaussian blur, and (downsampling > 0) AO at
                 the reduced resolution
    hemisphere   a normal-oriented hemisphere kernel with a depth test ("Crytek-style")

Passes of the sphere and hemisphere methods (the multi-pass structure of the thesis, ch. 3.3.5):

    gbuffer     view-space position and normal (raster G-buffer; mesh normals, linear depth)
    [static_shadow_maps, shadow, direct]  the raster pass' direct light, only when the plan
                asks for radiance
    [downsample]      1/2 or 1/4 resolution G-buffer (``downsampling`` 1, 2)
    ao          ``ssao.frag.glsl``: per pixel N and P; per sample of a spherical kernel of
                uniformly distributed points in mirror pairs (sphere point picking; pair p of
                both points has length lerp(0.1, 1, (2p / N)^2)) flipped into N's hemisphere:
                occlusion = max(0, dot(N, V) - bias) / (1 + d / radius), averaged;
                ao = (1 - mean)^power
    blur        separable geometry-aware blur (``blur.py``), ``blur`` iterations
    [upsample]  depth-aware, back to full resolution; when a composite pass runs, it does the
                upsample itself (gipipe's own: the thesis computes AO at full resolution and
                reduces only its blur targets)
    [composite] the thesis' composition, "the original image times the occlusion":
                direct = D + rho L_dome (the raster pass' direct light D and the dome's reflected
                radiance), beauty = (direct + emission) x ao; with ``composite = "ambient"``
                only the dome term is occluded: direct = D + rho L_dome ao, beauty = direct +
                emission

The ``ao`` AOV is the thesis' debug view ("the effect alone", white = unoccluded) and keeps
gipipe's contract: 1 = unoccluded, occluders only within ``radius`` world units
(`gipipe.effects.AO_DEFINITION`). The thesis formula is not calibrated to the cosine-weighted
ground truth (a fully enclosed point reaches about 1 - 1/(2 (1 + d)), not 0): measuring that gap
is what gipipe is for.

Settings: `SSAOSettings` (stage attributes ``gipipe:ssao:<camelCaseName>`` override presets),
each field declared once with its unit, range and meaning; docs/settings.md is the table,
generated from the declarations.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from gipipe.backends.base import (Backend, ContractProfile, RenderResult, Settings,
                                  ao_radius_setting, frames_setting, setting, warmup_setting)
from gipipe.backends.gl import blur as filters
from gipipe.backends.gl.blur import ambient_of
from gipipe.errors import GipipeError, SettingsError
from gipipe.shot import frame_index

# Sphere point picking needs no tuning; the kernel's lengths follow the thesis' distance
# adjustment lerp(0.1, 1, (i/N)^2), taken per mirror pair (i = the pair's first index): most
# samples near P, where occlusion matters most.
KERNEL_MIN_LENGTH = 0.1
DEFAULT_SEED = 20260101


# --------------------------------------------------------------------------------------------
# Kernel and noise (shared with ssdo.py)
# --------------------------------------------------------------------------------------------

def sample_kernel(count: int, seed: int, hemisphere: bool = False) -> np.ndarray:
    """(count, 3) float32 sample offsets, unit radius: sphere point picking (MathWorld: z uniform
    in [-1, 1], phi uniform) with lengths lerp(0.1, 1, (i / count)^2), i = 2 x the pair index
    (both points of a pair have the first one's length).

    hemisphere: z >= 0 (tangent space, N = +z) for the normal-oriented variant.
    The points come in mirror pairs (x -> -x for the sphere kernel, y -> -y in tangent space, which
    is what a view-space mirror does to a tangent frame) of equal length, so with the mirrored
    noise of ``ssao_common.glsl`` a left-right symmetric scene gives a symmetric image.
    """
    rng = np.random.default_rng(int(seed))
    pairs = (count + 1) // 2
    z = rng.uniform(0.0 if hemisphere else -1.0, 1.0, pairs)
    phi = rng.uniform(0.0, 2.0 * math.pi, pairs)
    s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    directions = np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)
    axis = 1 if hemisphere else 0
    mirrored = directions.copy()
    mirrored[:, axis] *= -1.0
    kernel = np.empty((2 * pairs, 3))
    kernel[0::2], kernel[1::2] = directions, mirrored
    kernel = kernel[:count]
    if count % 2:  # the unpaired last point must be its own mirror image
        last = kernel[-1].copy()
        last[axis] = 0.0
        norm = np.linalg.norm(last)
        kernel[-1] = last / norm if norm > 1e-6 else (0.0, 0.0, 1.0)
    pair_index = 2 * (np.arange(count) // 2)
    lengths = KERNEL_MIN_LENGTH + (1.0 - KERNEL_MIN_LENGTH) * (pair_index / count) ** 2
    return np.ascontiguousarray(kernel * lengths[:, None], np.float32)


def rotation_noise(size: int, seed: int) -> np.ndarray:
    """(size, size, 4) float32 random unit vectors (xyz, w = 0): the per-pixel kernel rotation."""
    rng = np.random.default_rng(int(seed) + 1)
    v = rng.normal(size=(size * size, 3))
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    out = np.zeros((size, size, 4), np.float32)
    out[..., :3] = v.reshape(size, size, 3)
    return out


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------

SSAO_METHODS = ("sphere", "hemisphere", "thesis")


@dataclass(frozen=True)
class ScreenSpaceSettings(Settings):
    """The fields every screen-space AO backend shares (SSAO, SSDO, HBAO): the geometry-aware
    blur and upsample, the tiled per-pixel noise, the resolution and the timed frames."""

    blur: int = setting(1, unit="iterations", range="[0, 4]", tune=(0, 1, 2), cost=True,
                        doc="geometry-aware blur iterations (0 = none); the thesis' blur "
                            "(blur_kind or method thesis): its tap stride in texels")
    blur_kind: str = setting("gaussian", choices=("gaussian", "thesis"),
                             doc="gaussian (blur.py) or the thesis' stride blur (weights "
                                 "5:4:3:2:1) on this method's AO, full resolution only")
    blur_radius: int = setting(4, unit="pixels", range="[1, 8]", tune=(2, 4, 6),
                               doc="blur taps on each side, at the AO resolution")
    # The thesis' 0.1 is on its encoded normals, whose differences are 0.14-0.28x as large
    # (3.5-7x looser than this one on view-space normals).
    blur_normal_threshold: float = setting(0.1, range="[0, inf)", tune=(0.05, 0.1, 0.2),
                                           doc="the blur rejects |dnx| + |dny| of view-space "
                                               "normals above this")
    # The thesis: 0.2 world units at its radius 0.3; in AO radii the blur does not depend on
    # the stage's scale (tests/test_invariance.py).
    blur_depth_threshold: float = setting(0.2, unit="AO radii", range="[0, inf)",
                                          tune=(0.1, 0.2, 0.4),
                                          doc="the blur and the upsample reject depth "
                                              "differences above this")
    downsampling: int = setting(0, range="[0, 2]", tune=(0, 1), cost=True,
                                doc="AO at 1/2^downsampling resolution, then the depth-aware "
                                    "upsample; thesis method: its blur targets at "
                                    "w >> downsampling")
    # HBAO+ tiles a 4x4 random texture; the default blur's 9 taps (4 per side) span it twice.
    noise_size: int = setting(4, unit="pixels", range="[1, 16]",
                              doc="side of the tiled per-pixel noise (kernel rotations; HBAO: "
                                  "rotation and jitter); 1 = the same everywhere")
    seed: int = setting(DEFAULT_SEED, range="[0, 4294967295]",
                        doc="seeds the kernel and the noise: a fixed seed gives bit-identical "
                            "output")
    frames: int = frames_setting()
    warmup: int = warmup_setting()

    # The downsampling each method offers (the thesis scripts' own ranges for their blur).
    max_downsampling: ClassVar[dict[str, int]] = {}

    def check(self) -> None:
        owner = type(self).__qualname__
        method = getattr(self, "method", "")
        limit = self.max_downsampling.get(method, 2)
        if self.downsampling > limit:
            raise SettingsError(f"{owner}: downsampling={self.downsampling} is outside "
                                f"[0, {limit}] with method {method}")
        # The thesis' blur at full resolution only: its targets would be reduced by
        # downsampling, which the other methods use for the AO pass itself.
        if self.blur_kind == "thesis" and self.downsampling and method != "thesis":
            raise SettingsError(f"{owner}: blur_kind=thesis needs downsampling=0"
                                + (f" (method {method})" if method else ""))


@dataclass(frozen=True)
class KernelSettings(ScreenSpaceSettings):
    """The fields SSAO and SSDO add: the same sample kernel, and the thesis method's hash
    noise and debug view."""

    samples: int = setting(16, unit="samples", range="[4, 64]", tune=(8, 16, 32, 64),
                           cost=True, doc="kernel samples per pixel")
    time: float = setting(0.0, unit="seconds", range="[0, inf)",
                          doc="thesis method, hash noise: the hash's Unity _Time.x = time / 20")
    debug: bool = setting(False, doc="thesis method: beauty = the thesis' debug view")


@dataclass(frozen=True)
class SSAOSettings(KernelSettings):
    """The SSAO settings (the module doc says what each method does)."""

    # "thesis" is not tuned: it is its own preset, with its own kernel, blur and composition.
    method: str = setting("sphere", choices=SSAO_METHODS, tune=("sphere", "hemisphere"),
                          doc="sphere (gipipe's), hemisphere (Crytek-style) or thesis")
    radius: float = ao_radius_setting()
    # The thesis' 0.6 against 0.05: docs/realtime.md ("Departures") measures both.
    bias: float = setting(0.05, unit="cosine", range="[0, 0.999]", tune=(0.0, 0.05, 0.1, 0.2),
                          doc="sphere, thesis: subtracted from dot(N, V) (the thesis: 0.6)")
    depth_bias: float = setting(0.02, unit="fraction of radius", range="[0, 0.999]",
                                doc="hemisphere method: depth tolerance")
    power: float = setting(1.0, range="[0.001, 100]", tune=(0.8, 1.0, 1.25, 1.5, 2.0),
                           doc="ao = (1 - occlusion)^power")
    composite: str = setting("thesis", choices=("thesis", "ambient"),
                             doc="thesis: beauty = original x ao; ambient: only the dome term "
                                 "is occluded")
    falloff_units: str = setting("radius", choices=("radius", "world"),
                                 doc="sphere: d of 1/(1 + d) in AO radii or world units "
                                     "(the thesis)")
    cut_at_radius: bool = setting(True, doc="sphere: an occluder beyond the radius is ignored "
                                  "(the thesis has no cut)")
    offscreen: str = setting("drop", choices=("drop", "clamp"),
                             doc="sphere: samples off the image are dropped, or clamped to "
                                 "the edge texel (the thesis)")
    noise: str = setting("tile", choices=("tile", "hash"),
                         doc="sphere: a seeded noise_size^2 tile of mirrored vectors, or the "
                             "thesis' per-pixel hash kernel (with time)")
    # Off by default, so a still shot renders bit-identical frames.
    temporal_noise: bool = setting(False, doc="sphere, hemisphere: a new noise tile every frame "
                                   "of a shot (seed + gipipe.shot.frame_index), as an engine "
                                   "with TAA rotates it")

    max_downsampling: ClassVar[dict[str, int]] = {"thesis": 1}   # the thesis' SSAO script


# --------------------------------------------------------------------------------------------
# The part of a screen-space backend SSAO, SSDO and HBAO share
# --------------------------------------------------------------------------------------------

class ScreenSpaceBackend(Backend):
    """The frame loop and G-buffer plumbing common to ``ssao``, ``ssdo`` and ``hbao``."""

    shading: ClassVar[str] = "diffuse"     # the raster pass' Lambertian shading
    contract_profile: ClassVar[ContractProfile] = ContractProfile(
        "low", {"frames": 1, "warmup": 0}, ao_drop=0.02)

    def check_available(self) -> None:
        from gipipe.backends.gl.context import get_context

        get_context()

    def frames_result(self, settings, render_frame) -> RenderResult:
        """Run ``render_frame(timer, read) -> (aovs, log)`` over the warm-up and timed frames
        (`Backend.run_frames`); the result holds the last frame's AOVs and the timed frames'
        per-pass medians."""
        from gipipe.backends.gl.context import PassTimer, get_context

        timer = PassTimer(get_context())
        aovs, log = self.run_frames(settings, timer, render_frame)
        result = RenderResult(self.name, "", settings, timings_ms=timer.ms, clock=timer.clock)
        result.metadata.update(timer.notes)
        for name, data in aovs.items():
            result.add(name, data)
        result.log.extend(log)
        result.metadata["frames"] = {"timed": settings.frames, "warmup": settings.warmup}
        return result


def ao_passes(settings, ao_reads=(), downsample_reads=(), fused: bool = False) -> list:
    """The AO chain of SSAO, SSDO and HBAO, declared (`gipipe.backends.passes`): [downsample]
    (``settings.downsampling`` > 0), ao, blur, [upsample]. The ao pass reads the G-buffer's
    position and normal (or the downsampled ones) and ``ao_reads``; the chain ends in
    "ao_effect" at full resolution or, ``fused``, in "ao_blurred", which the composite pass
    upsamples as it composes (no upsample pass)."""
    from gipipe.backends.passes import Pass

    chain, geometry = [], ("position", "normal")
    if settings.downsampling:
        chain.append(Pass("downsample", reads=geometry + tuple(downsample_reads),
                          writes=("low_gbuffer",)))
        geometry = ("low_gbuffer",)
    chain.append(Pass("ao", reads=geometry + tuple(ao_reads), writes=("raw_ao",)))
    chain.append(Pass("blur", reads=("raw_ao", "depth"),
                      writes=("ao_blurred",) if settings.downsampling else ("ao_effect",)))
    if settings.downsampling and not fused:
        chain.append(Pass("upsample", reads=("ao_blurred", "depth"), writes=("ao_effect",)))
    return chain


def screen_space_passes(name: str, settings, plan, ao_reads=(), downsample_reads=(),
                        extra=(), bounce: bool = False, scene=None):
    """The `PassGraph` of SSAO's and SSDO's sphere and hemisphere methods (module doc): the
    G-buffer, the raster pass' light, `ao_passes`, and the composite, which reads the light and
    writes beauty and the composed direct (and SSDO's indirect, ``bounce``). With downsampling
    and a composite, the composite upsamples (so the upsample pass is not declared). ``extra``:
    passes before the AO chain (SSDO's peel); ``scene`` names the shadow-map pass
    (`gipipe.backends.gl.raster.shadow_map_pass`)."""
    from gipipe.backends.gl.raster import gbuffer_pass, lighting_passes
    from gipipe.backends.passes import Pass, PassGraph

    fused = bool(settings.downsampling) and "beauty" in plan.aovs
    chain = ao_passes(settings, ao_reads, downsample_reads, fused)
    composed = ("beauty", "lit_direct") + (("lit_indirect",) if bounce else ())
    composite = Pass("composite", reads=("direct_light", "ambient", "emission", "albedo", "depth",
                                         "ao_blurred" if fused else "ao_effect"),
                     writes=composed + (("ao_effect",) if fused else ()))
    outputs = {"ao": ("ao_effect",), "emission": ("emission",), "beauty": ("beauty",),
               "direct": ("lit_direct",)}
    if bounce:
        outputs["indirect"] = ("lit_indirect",)
    return PassGraph(name, [gbuffer_pass(), *lighting_passes(scene), *extra, *chain, composite],
                     outputs)


def thesis_passes(name: str, plan, ssdo: bool, scene=None):
    """The `PassGraph` of ``method = "thesis"`` (`gipipe.backends.gl.thesis`): the G-buffer,
    the raster pass' light, ao, blur, and the composition, which always runs (it brings the
    blurred AO back to full resolution). The light is read only for a plan with radiance: by
    the composition, and by SSDO's AO (its light buffer lowers the occlusion and sends the
    bounce); an AO-only plan has no light to simulate, so SSDO's AO reads a black light buffer
    and is the thesis' occlusion alone."""
    from gipipe.backends.gl.raster import gbuffer_pass, lighting_passes
    from gipipe.backends.passes import Pass, PassGraph

    light = ("direct_light", "ambient")
    lit = "beauty" in plan.aovs
    ao_reads = ("depth", "normal") + (("position", "albedo") if ssdo else ()) \
        + (("emission",) + light if ssdo and lit else ())
    return PassGraph(name, [
        gbuffer_pass(), *lighting_passes(scene),
        Pass("ao", reads=ao_reads, writes=("raw_ao",)),
        Pass("blur", reads=("raw_ao", "depth"), writes=("ao_blurred",)),
        Pass("composite", reads=("ao_blurred", "emission", "albedo", "depth")
             + (light if lit else ()),
             writes=("ao_effect", "beauty", "lit_direct", "lit_indirect"))],
        {"ao": ("ao_effect",), "emission": ("emission",), "beauty": ("beauty",),
         "direct": ("lit_direct",), "indirect": ("lit_indirect",)})


def blur_thresholds(settings, radius: float) -> tuple[float, float]:
    """(normal threshold, depth threshold in world units) of the geometry-aware blur and upsample.

    The thesis rejects neighbours more than 0.2 world units apart in depth (at its radius of 0.3
    units); a threshold in world units makes the result depend on the stage's scale (at 1e-4
    every neighbour passes, at 1e4 none: tests/test_invariance.py), so gipipe's is in AO radii
    (0.2 radii by default; the thesis method keeps its world units).
    """
    return float(settings.blur_normal_threshold), float(settings.blur_depth_threshold) * radius


def upsample_background(packed: bool) -> tuple[float, float, float, float]:
    """The effect's value on the sky: AO 1 (packed), or no bounce and AO 1 in alpha (unpacked)."""
    return (1.0, 0.0, 0.0, 0.0) if packed else (0.0, 0.0, 0.0, 1.0)


def blur_and_upsample(targets, raw, key, gbuffer, settings, radius: float, timer, packed: bool,
                      upsample: bool = True):
    """The geometry-aware blur of ``raw`` then, with downsampling, the depth-aware upsample.

    ``key`` is the texture holding the blur key when the AO is not ``packed`` with it (SSDO's
    bounce). ``upsample=False`` leaves the blurred effect at the AO resolution, for the
    composition pass to upsample as it composes (`composite`).
    """
    thresholds = blur_thresholds(settings, radius)
    with timer("blur"):
        if settings.blur_kind == "thesis":   # full resolution (ScreenSpaceSettings.check)
            from gipipe.backends.gl.thesis import thesis_blur

            # Packed, only .x (the AO) is read after it; the blurred key channels are not.
            effect = thesis_blur(targets, raw, gbuffer, settings)
        else:
            effect = filters.geometry_aware_blur(
                targets, raw, key, settings.blur, settings.blur_radius, *thresholds,
                packed=packed)
    if settings.downsampling and upsample:
        with timer("upsample"):
            effect = filters.depth_aware_upsample(
                targets, effect, key, gbuffer, settings.downsampling, *thresholds,
                packed=packed, background=upsample_background(packed))
    return effect


def noise_texture(targets, settings, frame_index: int = 0):
    """The rotation-noise tile of ``settings.seed`` (+ ``frame_index``: a tile per frame)."""
    noise = rotation_noise(settings.noise_size, settings.seed + frame_index)
    texture = targets.texture((settings.noise_size, settings.noise_size))
    texture.write(noise.tobytes())
    return texture


def projection_uniform(gbuffer) -> np.ndarray:
    """The G-buffer's clip-from-view matrix as a GLSL mat4 (column-major float32)."""
    return np.ascontiguousarray(np.asarray(gbuffer.projection, np.float64).T, np.float32)


def read_rgba(texture) -> np.ndarray:
    """(h, w, 4) float32, row 0 = top."""
    from gipipe.backends.gl.gbuffer import read_texture

    return read_texture(texture)


def read_outputs(outputs: dict, plan) -> dict:
    """Read back the AOVs the plan asks for: ``outputs`` maps name -> (texture, channels)."""
    return {name: read_rgba(texture)[..., channels]
            for name, (texture, channels) in outputs.items() if name in plan.aovs}


# --------------------------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------------------------

def ssao_uniforms(settings: SSAOSettings, gbuffer, radius: float, size) -> dict[str, Any]:
    """Settings + camera + viewport -> the uniforms ``ssao.frag.glsl`` sees."""
    return {"u_projection": projection_uniform(gbuffer), "u_size": tuple(int(x) for x in size),
            "u_radius": radius, "u_bias": float(settings.bias),
            "u_depth_bias": float(settings.depth_bias) * radius, "u_power": float(settings.power),
            "u_falloff_world": int(settings.falloff_units == "world"),
            "u_cut_at_radius": int(settings.cut_at_radius),
            "u_offscreen_clamp": int(settings.offscreen == "clamp"),
            "u_time": float(settings.time) / 20.0,
            "u_kernel": sample_kernel(settings.samples, settings.seed,
                                      settings.method == "hemisphere")}


# The sample / blur ladder SSAO and SSDO share (the same kernel and blur, so the same knobs).
QUALITY_PRESETS = {
    "default": {},
    "low": {"samples": 8, "blur": 1, "blur_radius": 3, "downsampling": 1},
    "medium": {"samples": 16, "blur": 1, "blur_radius": 4},
    "high": {"samples": 32, "blur": 2, "blur_radius": 4},
    "ultra": {"samples": 64, "blur": 2, "blur_radius": 6},
}


class SSAOBackend(ScreenSpaceBackend):
    """Screen-space ambient occlusion (thesis ch. 3.2.2); see the module docstring."""

    name = "ssao"
    Settings = SSAOSettings
    effects = frozenset({"ao", "direct", "emission"})
    screen_space = True
    description = "thesis SSAO: sphere kernel, geometry-aware blur, beauty x AO (moderngl)"
    presets = {
        **QUALITY_PRESETS,
        "hemisphere": {"method": "hemisphere", "samples": 16, "blur": 1, "blur_radius": 4},
        "hemisphere-high": {"method": "hemisphere", "samples": 32, "blur": 2, "blur_radius": 4},
        # default with a new noise tile every frame (the input of an engine's TAA): what the
        # per-frame rotation alone costs in flicker (docs/scoring.md, Flicker).
        "temporal": {"temporal_noise": True},
        # The thesis' SSAO script's defaults (its appendix): N 16, R 0.3 world units, bias 0.6,
        # power 1, blur stride 2, no downsampling.
        "thesis": {"method": "thesis", "samples": 16, "radius": 0.3, "bias": 0.6, "power": 1.0,
                   "blur": 2, "downsampling": 0, "time": 0.0},
    }

    def passes(self, scene, settings: SSAOSettings, plan):
        if settings.method == "thesis":
            return thesis_passes(self.name, plan, ssdo=False, scene=scene)
        return screen_space_passes(self.name, settings, plan, scene=scene)

    def _render(self, scene, settings: SSAOSettings, plan, *, ao_radius: float) -> RenderResult:
        from gipipe.backends.gl.context import load_program
        from gipipe.backends.gl.gbuffer import render_gbuffer

        radius = ao_radius
        run = self.schedule(scene, settings, plan)
        want_direct = "direct" in run
        if settings.method == "thesis":
            return self.frames_result(settings, thesis_frame(
                scene, settings, plan, radius, None, want_direct))
        defines = {"SAMPLE_COUNT": settings.samples,
                   "SSAO_HEMISPHERE": settings.method == "hemisphere",
                   "SSAO_HASH_NOISE": settings.noise == "hash"}
        program = load_program(filters.VERTEX_SHADER, "ssao.frag.glsl", defines)

        def render_frame(timer, read: bool):
            targets = filters.Targets()
            gbuffer = render_gbuffer(scene, timer=timer)
            lighting = None
            try:
                if want_direct:
                    from gipipe.backends.gl.raster import shade_direct

                    lighting = shade_direct(scene, gbuffer, timer=timer)
                position, normal = gbuffer.position, gbuffer.normal
                if settings.downsampling:
                    with timer("downsample"):
                        low = filters.downsample_gbuffer(targets, gbuffer, settings.downsampling)
                    position, normal = low.position, low.normal
                size = position.size
                raw = targets.texture(size)
                noise = noise_texture(targets, settings, frame_index(scene)
                                      if settings.temporal_noise else 0)
                with timer("ao"):
                    filters.draw(targets, program, [raw],
                                 {"u_position": position, "u_normal": normal, "u_noise": noise},
                                 ssao_uniforms(settings, gbuffer, radius, size))
                outputs, fused = blur_and_compose(targets, raw, None, gbuffer, lighting,
                                                  settings, radius, timer, plan, packed=True,
                                                  compose="composite" in run)
                aovs = read_outputs(outputs, plan) if read else {}
                return aovs, frame_log(settings, radius, size, lighting is not None, False,
                                       fused)
            finally:
                targets.release()
                if lighting is not None:
                    lighting.release()
                gbuffer.release()

        return self.frames_result(settings, render_frame)


def thesis_frame(scene, settings, plan, radius: float, indirect_radius, want_direct: bool):
    """``render_frame`` of `ScreenSpaceBackend.frames_result` for ``method = "thesis"``
    (`gipipe.backends.gl.thesis`); ``indirect_radius`` None = SSAO, else SSDO. ``want_direct``:
    the schedule has the raster pass' light (`thesis_passes`: a plan with radiance)."""
    from gipipe.backends.gl import thesis
    from gipipe.backends.gl.gbuffer import render_gbuffer

    ssdo = indirect_radius is not None

    def render_frame(timer, read: bool):
        targets = filters.Targets()
        gbuffer = render_gbuffer(scene, timer=timer)
        lighting = None
        try:
            if want_direct:
                from gipipe.backends.gl.raster import shade_direct

                lighting = shade_direct(scene, gbuffer, timer=timer)
            textures = thesis.thesis_passes(targets, gbuffer, lighting, settings, radius,
                                            indirect_radius, timer=timer)
            outputs = thesis.thesis_outputs(textures, gbuffer, ssdo, lit=lighting is not None)
            aovs = read_outputs(outputs, plan) if read else {}
            log = thesis.thesis_log(settings, gbuffer.size, radius, indirect_radius)
            log.append("direct light computed (raster pass)" if lighting is not None
                       else "direct light skipped: the plan asks for no radiance")
            return aovs, log
        finally:
            targets.release()
            if lighting is not None:
                lighting.release()
            gbuffer.release()

    return render_frame


def blur_and_compose(targets, raw, key, gbuffer, lighting, settings, radius: float, timer, plan,
                     packed: bool, compose: bool) -> tuple[dict, bool]:
    """The passes after the AO pass, shared by SSAO and SSDO: `blur_and_upsample`, then, when
    ``compose`` (the plan asks for radiance), `composite`. Downsampled with a composition pass,
    the composite upsamples as it composes. Returns ({AOV: (texture, channels, unit)} for
    `read_outputs`, whether the upsample was fused into the composite)."""
    fused = compose and settings.downsampling > 0
    effect = blur_and_upsample(targets, raw, key, gbuffer, settings, radius, timer,
                               packed=packed, upsample=not fused)
    outputs = {"ao": (effect, 0 if packed else 3)}
    if compose:
        with timer("composite"):
            composed = composite(targets, gbuffer, lighting, effect, packed=packed,
                                 mode=settings.composite, aovs=plan.aovs,
                                 upsample=(key, settings, radius) if fused else None)
        outputs.update({name: (texture, 0 if name == "ao" else slice(0, 3))
                        for name, texture in composed.items()})
    outputs["emission"] = (gbuffer.emission, slice(0, 3))
    return outputs, fused


def composite(targets, gbuffer, lighting, effect, packed: bool, mode: str, aovs,
              upsample=None) -> dict:
    """The composition pass (``composite.frag.glsl``): {AOV name: texture} for "beauty" and those
    of "direct", "indirect" (SSDO's bounce: unpacked effects only) that ``aovs`` names.

    upsample: None when ``effect`` is at full resolution; else (key, settings, radius): the
    effect is the blurred one at the AO resolution, upsampled here with the depth-aware weights
    of the separate pass (``upsample_common.glsl``), and the result also has "ao" (R32F), the
    upsampled AO: one full-resolution pass instead of two.
    """
    from gipipe.backends.gl.context import load_program

    # Only the outputs somebody reads are written (each RGBA32F target costs 1-2 ms at 1280x720).
    names = ["beauty"] + [n for n in ("direct", "indirect") if n in aovs
                          and not (n == "indirect" and packed)]
    if upsample is not None:
        names.append("ao")
    location = {name: i for i, name in enumerate(names)}
    defines = {"PACKED_KEY": packed, "COMPOSITE_UPSAMPLE": upsample is not None}
    defines.update({f"{n.upper()}_LOCATION": location.get(n, -1)
                    for n in ("direct", "indirect", "ao")})
    program = load_program(filters.VERTEX_SHADER, "composite.frag.glsl", defines)
    outputs = {name: targets.texture(gbuffer.size, 1 if name == "ao" else 4) for name in names}
    textures = {"u_direct": lighting.direct, "u_emission": gbuffer.emission,
                "u_albedo": gbuffer.albedo, "u_depth": gbuffer.depth,
                "u_ambient": ambient_of(targets, lighting)}
    uniforms = {"u_mode": 1 if mode == "thesis" else 0}
    if upsample is None:
        textures["u_effect"] = effect
    else:
        key, settings, radius = upsample
        up_textures, up_uniforms = filters.upsample_bindings(
            effect, key, gbuffer, settings.downsampling, blur_thresholds(settings, radius)[1],
            upsample_background(packed))
        textures.update(up_textures)
        uniforms.update(up_uniforms)
    filters.draw(targets, program, list(outputs.values()), textures, uniforms)
    return outputs


def frame_log(settings, radius: float, size, direct: bool, bounce: bool,
              fused: bool = False) -> list[str]:
    """What ran, for ``timings.json``'s log (``fused``: the composition pass upsampled)."""
    lines = [f"AO radius {radius:g} world units, {settings.samples} samples at {size[0]}x{size[1]}"
             f" (downsampling {settings.downsampling}), blur {settings.blur} x "
             f"{2 * settings.blur_radius + 1} taps"]
    if fused:
        lines.append("depth-aware upsample done in the composite pass (no upsample pass)")
    lines.append("direct light computed (raster pass)" if direct
                 else "direct light skipped: the plan asks for no radiance")
    if hasattr(settings, "indirect_radius"):
        lines.append("indirect bounce computed" if bounce
                     else "indirect bounce skipped: the plan asks for no indirect light")
    return lines
