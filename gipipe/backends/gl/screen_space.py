"""The plumbing the screen-space backends share: ``ssao``, ``ssdo`` and ``hbao``.

What lives here, so that no backend imports another:

- the sample kernel and rotation noise of SSAO and SSDO (`sample_kernel`, `rotation_noise`);
- the settings they share (`ScreenSpaceSettings`: blur, upsample, noise tile, frames;
  `KernelSettings`: SSAO's and SSDO's kernel) and their quality ladder (`QUALITY_PRESETS`);
- their pass declarations (`ao_passes`, `screen_space_passes`, `thesis_passes`, with the
  G-buffer pass of `gipipe.backends.gl.gbuffer` and the lighting passes of
  `gipipe.backends.gl.lighting`);
- their base class (`ScreenSpaceBackend`), on the frame skeleton every GL backend shares
  (`gipipe.backends.gl.frames`: the targets, the G-buffer and the raster pass' light per frame;
  a backend's ``body`` draws its own passes on them);
- the passes after the AO pass: `blur_and_upsample`, `composite`, `blur_and_compose`, and the
  read-back (`read_outputs`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from gipipe.backends.base import (ContractProfile, Settings, frames_setting, setting,
                                  warmup_setting)
from gipipe.backends.gl import blur as filters
from gipipe.backends.gl import thesis
from gipipe.backends.gl.blur import ambient_of
from gipipe.backends.gl.context import load_program
from gipipe.backends.gl.frames import Frame, GLBackend
from gipipe.backends.gl.gbuffer import gbuffer_pass, read_texture
from gipipe.backends.gl.lighting import lighting_passes
from gipipe.backends.passes import Pass, PassGraph
from gipipe.errors import SettingsError


# Sphere point picking needs no tuning; the kernel's lengths follow the thesis' distance
# adjustment lerp(0.1, 1, (i/N)^2), taken per mirror pair (i = the pair's first index): most
# samples near P, where occlusion matters most.
KERNEL_MIN_LENGTH = 0.1
DEFAULT_SEED = 20260101


# --------------------------------------------------------------------------------------------
# Kernel and noise of SSAO and SSDO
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


# The sample / blur ladder SSAO and SSDO share (the same kernel and blur, so the same knobs).
QUALITY_PRESETS = {
    "default": {},
    "low": {"samples": 8, "blur": 1, "blur_radius": 3, "downsampling": 1},
    "medium": {"samples": 16, "blur": 1, "blur_radius": 4},
    "high": {"samples": 32, "blur": 2, "blur_radius": 4},
    "ultra": {"samples": 64, "blur": 2, "blur_radius": 6},
}


class ScreenSpaceBackend(GLBackend):
    """``ssao``, ``ssdo`` and ``hbao``: the frame skeleton of every GL backend
    (`gipipe.backends.gl.frames.GLBackend.frames_result`) and the contract tests' profile they
    share; the rest of their common plumbing is this module's functions."""

    contract_profile: ClassVar[ContractProfile] = ContractProfile(
        "low", {"frames": 1, "warmup": 0}, ao_drop=0.02)


# --------------------------------------------------------------------------------------------
# Pass declarations and the passes after the AO pass
# --------------------------------------------------------------------------------------------

def ao_passes(settings, ao_reads=(), downsample_reads=(), fused: bool = False) -> list:
    """The AO chain of SSAO, SSDO and HBAO, declared (`gipipe.backends.passes`): [downsample]
    (``settings.downsampling`` > 0), ao, blur, [upsample]. The ao pass reads the G-buffer's
    position and normal (or the downsampled ones) and ``ao_reads``; the chain ends in
    "ao_effect" at full resolution or, ``fused``, in "ao_blurred", which the composite pass
    upsamples as it composes (no upsample pass)."""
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
    (`gipipe.backends.gl.lighting.shadow_map_pass`)."""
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
            # Packed, only .x (the AO) is read after it; the blurred key channels are not.
            effect = thesis.thesis_blur(targets, raw, gbuffer, settings)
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


def projection_uniform(projection) -> np.ndarray:
    """A (4, 4) clip-from-view matrix (the G-buffer's) as a GLSL mat4 (column-major float32)."""
    return np.ascontiguousarray(np.asarray(projection, np.float64).T, np.float32)


def read_rgba(texture) -> np.ndarray:
    """(h, w, 4) float32, row 0 = top."""
    return read_texture(texture)


def read_outputs(outputs: dict, plan) -> dict:
    """Read back the AOVs the plan asks for: ``outputs`` maps name -> (texture, channels)."""
    return {name: read_rgba(texture)[..., channels]
            for name, (texture, channels) in outputs.items() if name in plan.aovs}


def thesis_body(settings, plan, radius: float, indirect_radius):
    """The ``body`` of `GLBackend.frames_result` for ``method = "thesis"``
    (`gipipe.backends.gl.thesis`); ``indirect_radius`` None = SSAO, else SSDO. The light is
    there when the schedule has the raster pass' (`thesis_passes`: a plan with radiance)."""
    ssdo = indirect_radius is not None

    def body(frame: Frame, read: bool):
        lighting = frame.lighting
        textures = thesis.thesis_passes(frame.targets, frame.gbuffer, lighting, settings, radius,
                                        indirect_radius, timer=frame.timer)
        outputs = thesis.thesis_outputs(textures, frame.gbuffer, ssdo, lit=lighting is not None)
        aovs = read_outputs(outputs, plan) if read else {}
        log = thesis.thesis_log(settings, frame.gbuffer.size, radius, indirect_radius)
        log.append("direct light computed (raster pass)" if lighting is not None
                   else "direct light skipped: the plan asks for no radiance")
        return aovs, log

    return body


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
