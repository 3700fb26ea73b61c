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
(`gipipe.scene.effects.AO_DEFINITION`). The thesis formula is not calibrated to the cosine-weighted
ground truth (a fully enclosed point reaches about 1 - 1/(2 (1 + d)), not 0): measuring that gap
is what gipipe is for.

Settings: `SSAOSettings` (stage attributes ``gipipe:ssao:<camelCaseName>`` override presets),
each field declared once with its unit, range and meaning; docs/settings.md is the table,
generated from the declarations. What the shader sees is `SSAOConstants`, derived from them by
one pure function, `ssao_constants` (XeGTAO's split, docs/contributing.md). The plumbing SSAO
shares with SSDO and HBAO (kernel, noise, blur, composite, the frame skeleton) is
`gipipe.backends.gl.screen_space`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from gipipe.backends.base import RenderResult, ao_radius_setting, setting
from gipipe.backends.gl import blur as filters
from gipipe.backends.gl.context import load_program
from gipipe.backends.gl.frames import Frame
from gipipe.backends.gl.screen_space import (QUALITY_PRESETS, KernelSettings, ScreenSpaceBackend,
                                             blur_and_compose, frame_log, noise_texture,
                                             projection_uniform, read_outputs, sample_kernel,
                                             screen_space_passes, thesis_body, thesis_passes)
from gipipe.shot import frame_index

# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------

SSAO_METHODS = ("sphere", "hemisphere", "thesis")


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
# The backend
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SSAOConstants:
    """What ``ssao.frag.glsl`` sees (uniforms and defines), derived by `ssao_constants`: the
    sphere and hemisphere methods' (the thesis method's are `gipipe.backends.gl.thesis`')."""

    projection: np.ndarray         # (4, 4) clip-from-view, column-major float32 (GLSL mat4)
    size: tuple[int, int]          # (w, h) pixels of the AO target
    radius: float                  # R, world units
    bias: float                    # cosine subtracted from dot(N, V)
    depth_bias: float              # hemisphere: depth tolerance, world units
    power: float
    falloff_world: bool            # d of 1 / (1 + d) in world units, not AO radii
    cut_at_radius: bool
    offscreen_clamp: bool
    time: float                    # the thesis hash's Unity _Time.x
    kernel: np.ndarray             # (samples, 3) float32 offsets, unit radius
    hemisphere: bool
    hash_noise: bool

    @property
    def defines(self) -> dict[str, Any]:
        return {"SAMPLE_COUNT": len(self.kernel), "SSAO_HEMISPHERE": self.hemisphere,
                "SSAO_HASH_NOISE": self.hash_noise}

    @property
    def uniforms(self) -> dict[str, Any]:
        return {"u_projection": self.projection, "u_size": self.size, "u_radius": self.radius,
                "u_bias": self.bias, "u_depth_bias": self.depth_bias, "u_power": self.power,
                "u_falloff_world": int(self.falloff_world),
                "u_cut_at_radius": int(self.cut_at_radius),
                "u_offscreen_clamp": int(self.offscreen_clamp), "u_time": self.time,
                "u_kernel": self.kernel}


def ssao_constants(settings: SSAOSettings, projection: np.ndarray, size, *,
                   radius: float) -> SSAOConstants:
    """Settings + camera + viewport -> the constants the shader sees (no GL, no side effects).

    projection: (4, 4) clip-from-view matrix of the G-buffer; size: (w, h) of the AO target in
    pixels; radius: the AO radius in world units, as `Backend.render` resolved it.
    """
    return SSAOConstants(
        projection=projection_uniform(projection), size=tuple(int(x) for x in size),
        radius=radius, bias=float(settings.bias),
        depth_bias=float(settings.depth_bias) * radius, power=float(settings.power),
        falloff_world=settings.falloff_units == "world",
        cut_at_radius=bool(settings.cut_at_radius),
        offscreen_clamp=settings.offscreen == "clamp", time=float(settings.time) / 20.0,
        kernel=sample_kernel(settings.samples, settings.seed, settings.method == "hemisphere"),
        hemisphere=settings.method == "hemisphere", hash_noise=settings.noise == "hash")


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
        radius = ao_radius
        if settings.method == "thesis":
            return self.frames_result(scene, settings, plan,
                                      thesis_body(settings, plan, radius, None))

        def body(frame: Frame, read: bool):
            targets, gbuffer, timer = frame.targets, frame.gbuffer, frame.timer
            position, normal = frame.geometry(settings.downsampling)
            size = position.size
            c = ssao_constants(settings, gbuffer.projection, size, radius=radius)
            program = load_program(filters.VERTEX_SHADER, "ssao.frag.glsl", c.defines)
            raw = targets.texture(size)
            noise = noise_texture(targets, settings, frame_index(scene)
                                  if settings.temporal_noise else 0)
            with timer("ao"):
                filters.draw(targets, program, [raw],
                             {"u_position": position, "u_normal": normal, "u_noise": noise},
                             c.uniforms)
            outputs, fused = blur_and_compose(targets, raw, None, gbuffer, frame.lighting,
                                              settings, radius, timer, plan, packed=True,
                                              compose="composite" in frame.schedule)
            aovs = read_outputs(outputs, plan) if read else {}
            return aovs, frame_log(settings, radius, size, frame.lighting is not None, False,
                                   fused)

        return self.frames_result(scene, settings, plan, body)
