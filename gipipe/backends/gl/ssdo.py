"""``ssdo``: screen-space directional occlusion with one indirect bounce.

Ritschel, Grosch & Seidel 2009, *Approximating Dynamic Global Illumination in Image Space*
(I3D), sec. 3, on the SSAO's kernel and blur (``method = "ritschel"``, the default: gipipe's own
reading of the paper, not the thesis'). ``method = "thesis"`` (preset ``thesis``) is the thesis'
SSDO exactly as its appendix computes it (Alisavakis 2018, ch. 3.2.3, 3.3.4;
`gipipe.backends.gl.thesis`): the SSAO formula at bias 0.6 with the occlusion weighted by the
occluder's light, ``ao += 1 - occ (1 - L_a)``, a bounce from every sample,
``(c_s + L_s) L_s s_i cos1 cos2 / (|s_d (P_s - P)|^2 + o_d)`` scaled by ``c s_e / N``, composed as
``(e + colour) ao``; on an AO-only plan the light buffer is black (no light is simulated, so
no raster pass runs) and its AO is the occlusion alone. The rest of this docstring describes
the ritschel method.
Passes: gbuffer, shadow + direct (raster, ``shade_direct``), [peel], [downsample], ao
(``ssdo.frag.glsl``: directional occlusion and, when the plan asks for indirect light, the
bounce), blur (the SSAO's geometry-aware blur), [upsample: AO-only plans], composite (which
upsamples a downsampled effect itself).

Per pixel P (normal N, albedo rho), per sample of the SSAO kernel flipped into N's hemisphere:
    directional occlusion (eq. 1): only unoccluded directions let the distant light in. The one
        distant light a screen-space pass can occlude here is gipipe's constant dome (the raster
        pass shadows the others itself), for which eq. 1 reduces to the cosine-weighted
        visibility: ao = sum V_i cos_i / sum cos_i, and the dome term is rho L_dome ao.
    indirect bounce (eq. 2), over the samples an occluder hides, within ``indirect_radius``:
        L_ind = rho / pi * sum L_s A_s cos(theta_s) cos(theta_r) / max(d, d_min)^2,
        A_s = pi r_ind^2 / N, d_min = ``min_distance`` r_ind (gipipe's own guard against the
        1/d^2 blow-up; the paper has none); senders facing away from P are rejected; the
        senders' summed form factor is capped at 1 - ao (energy: the bounce replaces at most
        the dome light the occluders take; without it the white furnace reached 2.4 where 1 is
        exact).

Sender radiance L_s (setting ``sender``; ``ss_sender_radiance`` in ``ssao_common.glsl``):
    "reflected" (default)  L_s = D_s + rho_s L_dome: the light the sender *reflects*, from the
        raster pass (D = shadowed direct light of every non-dome light). Emission is left out on
        purpose: every emissive surface is a light in gipipe (`gipipe.scene.lights`, "mesh"), whose
        light on P the raster pass already puts in ``direct``; counting its emission again as a
        bounce would double it (the reference's ``indirect`` starts at the first reflection).
    "direct+emission"  L_s = D_s + E_s, what a framebuffer holds.
    "thesis"           (C_diffuse + C_direct) * C_direct with C_direct = D + E (thesis 3.3.4):
        squares the light and adds an albedo to a radiance; the thesis' sender factor alone (the
        thesis method has the rest).
Checked against a one-bounce answer in tests/test_ssdo.py (a sunlit wall over a floor).

AOVs: ``ao`` (1 = unoccluded, occluders within ``radius``), ``indirect`` (L_ind: one bounce,
screen space, within ``indirect_radius``), ``emission``, and with ``composite`` =
    "ambient" (default)  direct = D + rho L_dome ao,   beauty = direct + emission + L_ind;
    "thesis"             direct = D + rho L_dome,      beauty = (direct + emission + L_ind) ao
                         ("adding the indirect illumination to the original image and
                         multiplying the result by the occlusion factor", thesis 3.3.5).
Only what the plan asks for runs: an AO-only plan runs no raster pass and compiles the SSDO pass
without the bounce loop (``SSDO_BOUNCE 0``).

Second depth layer (``layers = 2``, preset ``two-layer``; paper sec. 3.3): `render_second_layer`
peels the nearest surface behind the G-buffer's; a sample is occluded only inside the volume
between the two layers (when the second is a back face, i.e. closes an object), and where the
first layer faces away from P the second one is the sender. Full resolution only.

Settings: `SSDOSettings` (stage attributes ``gipipe:ssdo:<camelCaseName>``), each field declared
once with its unit, range and meaning; docs/settings.md is the table, generated from them. What
the ritschel method's shader sees is `SSDOConstants`, derived by one pure function,
`ssdo_constants` (XeGTAO's split, docs/contributing.md).
With the thesis method ``blur`` is its tap stride and ``downsampling`` (0..4) the reduction of
its blur targets, as in ssao.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from gipipe.backends.base import RenderResult, ao_radius_setting, setting
from gipipe.backends.gl import blur as filters
from gipipe.backends.gl.blur import ambient_of
from gipipe.backends.gl.context import bind_textures, get_context, load_program
from gipipe.backends.gl.frames import Frame
from gipipe.backends.gl.gbuffer import (GBUFFER_TARGETS, GBuffer, cutout_samplers,
                                        gbuffer_textures, geometry_program, scene_geometry,
                                        set_draw_material)
from gipipe.backends.gl.lighting import shade_direct
from gipipe.backends.gl.screen_space import (QUALITY_PRESETS, KernelSettings, ScreenSpaceBackend,
                                             blur_and_compose, frame_log, noise_texture,
                                             projection_uniform, read_outputs, sample_kernel,
                                             screen_space_passes, thesis_body, thesis_passes)
from gipipe.backends.passes import Pass
from gipipe.errors import SettingsError

SENDER_MODES = ("reflected", "direct+emission", "thesis")   # ss_sender_radiance's modes


@dataclass(frozen=True)
class SSDOSettings(KernelSettings):
    """The SSDO settings (the module doc says what each does)."""

    method: str = setting("ritschel", choices=("ritschel", "thesis"),
                          doc="ritschel (gipipe's reading of the paper) or thesis (its appendix)")
    radius: float = ao_radius_setting()
    indirect_radius: float = setting(0.0, unit="world units", range="[0, inf)",
                                     doc="bounce radius r_ind; 0 = the AO radius")
    depth_bias: float = setting(0.02, unit="fraction of radius", range="[0, 0.999]",
                                tune=(0.0, 0.02, 0.05, 0.1), doc="occlusion test tolerance")
    min_distance: float = setting(0.1, unit="fraction of r_ind", range="[0.0001, 1]",
                                  doc="d_min of eq. 2, the guard against the 1/d^2 blow-up")
    # Thesis method: blur is its tap stride and downsampling (0..4) the reduction of its blur
    # targets, as in ssao.
    downsampling: int = setting(0, range="[0, 4]", tune=(0, 1), cost=True,
                                doc="AO at 1/2^downsampling resolution "
                                "(0..2); thesis method: its blur targets at w >> downsampling")
    sender: str = setting("reflected", choices=SENDER_MODES,
                          doc="sender radiance L_s (module doc)")
    layers: int = setting(1, range="[1, 2]", doc="depth layers; 2 = depth peeling (full "
                          "resolution only)")
    composite: str = setting("ambient", choices=("ambient", "thesis"),
                             doc="ambient: only the dome term is occluded; thesis: "
                                 "(direct + emission + L_ind) x ao")
    # The thesis method's own fields (its SSDO script's names and defaults):
    bias: float = setting(0.6, unit="cosine", range="[0, 0.999]",
                          doc="thesis method: subtracted from dot(n, v)")
    power: float = setting(1.0, range="[0.001, 100]", doc="thesis method: alpha = ao^power")
    indirect_scale: float = setting(0.1, range="[0, inf)", doc="thesis s_i: the bounce "
                                    "sum's scale")
    environment_scale: float = setting(0.1, range="[0, inf)", doc="thesis s_e: the bounce's "
                                       "final scale")
    distance_scale: float = setting(0.1, range="[0, inf)", doc="thesis s_d: |s_d (P_s - P)|^2 "
                                    "in the bounce's falloff")
    distance_offset: float = setting(0.1, unit="world units^2", range="[1e-6, inf)",
                                     doc="thesis o_d: added to that squared distance")

    max_downsampling: ClassVar[dict[str, int]] = {"thesis": 4}   # the thesis' SSDO script

    def check(self) -> None:
        owner = type(self).__qualname__
        if self.layers == 2 and self.downsampling:
            raise SettingsError(f"{owner}: layers=2 (depth peeling) needs downsampling=0")
        if self.layers == 2 and self.method == "thesis":
            raise SettingsError(f"{owner}: layers=2 (depth peeling) is not part of the thesis")
        super().check()


@dataclass(frozen=True, eq=False)
class SSDOConstants:
    """What ``ssdo.frag.glsl`` sees (uniforms and defines), derived by `ssdo_constants`: the
    ritschel method's (the thesis method's are `gipipe.backends.gl.thesis`')."""

    projection: np.ndarray         # (4, 4) clip-from-view, column-major float32 (GLSL mat4)
    size: tuple[int, int]          # (w, h) pixels of the AO target
    radius: float                  # R, world units
    indirect_radius: float         # r_ind, world units
    depth_bias: float              # world units
    min_distance: float            # d_min of eq. 2, world units
    kernel: np.ndarray             # (samples, 3) float32 offsets, unit radius
    sender_mode: int               # index into SENDER_MODES (ss_sender_radiance)
    bounce: bool                   # the plan asks for indirect light
    sender_fetch: bool             # full resolution: the ao pass fetches L_s itself
    layers: int

    @property
    def defines(self) -> dict[str, Any]:
        return {"SAMPLE_COUNT": len(self.kernel), "SSDO_BOUNCE": self.bounce,
                "SSDO_SENDER_FETCH": self.sender_fetch, "SSDO_LAYERS": self.layers}

    @property
    def uniforms(self) -> dict[str, Any]:
        return {"u_projection": self.projection, "u_size": self.size, "u_radius": self.radius,
                "u_indirect_radius": self.indirect_radius, "u_depth_bias": self.depth_bias,
                "u_min_distance": self.min_distance, "u_kernel": self.kernel,
                "u_sender_mode": self.sender_mode}


def indirect_radius_of(settings: SSDOSettings, radius: float) -> float:
    """r_ind in world units: ``indirect_radius``, or the AO radius where it is 0."""
    return settings.indirect_radius if settings.indirect_radius > 0 else radius


def ssdo_constants(settings: SSDOSettings, projection: np.ndarray, size, *, radius: float,
                   bounce: bool) -> SSDOConstants:
    """Settings + camera + viewport -> the constants the shader sees (no GL, no side effects).

    projection: (4, 4) clip-from-view matrix of the G-buffer; size: (w, h) of the AO target in
    pixels; radius: the AO radius in world units, as `Backend.render` resolved it; bounce: the
    plan asks for indirect light.
    """
    indirect_radius = indirect_radius_of(settings, radius)
    return SSDOConstants(
        projection=projection_uniform(projection), size=tuple(int(x) for x in size),
        radius=radius, indirect_radius=indirect_radius,
        depth_bias=float(settings.depth_bias) * radius,
        min_distance=float(settings.min_distance) * indirect_radius,
        kernel=sample_kernel(settings.samples, settings.seed),
        sender_mode=SENDER_MODES.index(settings.sender), bounce=bool(bounce),
        # downsampled: the downsample pass precomputes L_s per texel
        sender_fetch=settings.downsampling == 0, layers=int(settings.layers))


class SSDOBackend(ScreenSpaceBackend):
    """Screen-space directional occlusion + one bounce (Ritschel et al. 2009); see module doc."""

    name = "ssdo"
    Settings = SSDOSettings
    effects = frozenset({"ao", "direct", "indirect", "emission"})
    screen_space = True
    description = "SSDO (Ritschel et al. 2009): directional occlusion + one screen-space bounce"
    presets = {
        **QUALITY_PRESETS,
        # gipipe's SSDO with the thesis' composition only, (D + A + E + L_ind) x ao.
        "thesis-composite": {"samples": 16, "blur": 1, "blur_radius": 4, "composite": "thesis"},
        # The thesis' SSDO script's defaults (its appendix): N 16, R_i = R_a = 0.3 world units,
        # bias 0.6, power 1, s_i = s_e = s_d = o_d = 0.1, blur stride 2, no downsampling.
        "thesis": {"method": "thesis", "samples": 16, "radius": 0.3, "indirect_radius": 0.3,
                   "bias": 0.6, "power": 1.0, "indirect_scale": 0.1, "environment_scale": 0.1,
                   "distance_scale": 0.1, "distance_offset": 0.1, "blur": 2, "downsampling": 0,
                   "time": 0.0},
        "two-layer": {"samples": 16, "blur": 1, "blur_radius": 4, "layers": 2},
    }

    def passes(self, scene, settings: SSDOSettings, plan):
        if settings.method == "thesis":
            return thesis_passes(self.name, plan, ssdo=True, scene=scene)
        # The bounce (the plan's indirect) reads the light at the senders: through the
        # downsample pass, which precomputes it per texel, or in the ao pass itself.
        bounce = "indirect" in plan
        light = ("direct_light", "ambient") if bounce else ()
        peel = [Pass("peel", reads=("depth",), writes=("second_layer",))] \
            if settings.layers == 2 else []
        return screen_space_passes(
            self.name, settings, plan, bounce=bounce, extra=peel, downsample_reads=light,
            ao_reads=light + (("emission", "albedo") if bounce else ())
            + (("second_layer",) if peel else ()), scene=scene)

    def _render(self, scene, settings: SSDOSettings, plan, *, ao_radius: float) -> RenderResult:
        radius = ao_radius
        indirect_radius = indirect_radius_of(settings, radius)
        bounce = "indirect" in plan
        if settings.method == "thesis":
            return self.frames_result(scene, settings, plan,
                                      thesis_body(settings, plan, radius, indirect_radius))

        def body(frame: Frame, read: bool):
            targets, gbuffer, lighting, timer = (frame.targets, frame.gbuffer, frame.lighting,
                                                 frame.timer)
            sender_mode = SENDER_MODES.index(settings.sender)
            layer_inputs = {}
            if settings.layers == 2:
                with timer("peel"):
                    second = frame.keep(render_second_layer(scene, gbuffer))
                    # its own direct light: the senders it adds need L_s
                    second_lighting = frame.keep(shade_direct(scene, second)) if bounce else None
                layer_inputs = {"u_position2": second.position, "u_normal2": second.normal,
                                "u_direct2": second_lighting.direct if bounce
                                else targets.constant(),
                                "u_emission2": second.emission, "u_albedo2": second.albedo,
                                "u_ambient2": ambient_of(targets, second_lighting)}
            position, normal = gbuffer.position, gbuffer.normal
            sender = lighting.direct if bounce else targets.constant()
            if settings.downsampling:
                with timer("downsample"):
                    low = filters.downsample_gbuffer(
                        targets, gbuffer, settings.downsampling,
                        lighting=lighting if bounce else None, sender_mode=sender_mode)
                position, normal = low.position, low.normal
                sender = low.radiance if bounce else sender
            size = position.size
            c = ssdo_constants(settings, gbuffer.projection, size, radius=radius, bounce=bounce)
            program = load_program(filters.VERTEX_SHADER, "ssdo.frag.glsl", c.defines)
            # Without the bounce the pass packs (ao, key) in one texture, as SSAO's does.
            packed = not bounce
            raw, key = targets.texture(size), None if packed else targets.texture(size)
            noise = noise_texture(targets, settings)
            with timer("ao"):
                filters.draw(targets, program, [raw] if packed else [raw, key],
                             {"u_position": position, "u_normal": normal, "u_noise": noise,
                              "u_direct": sender, "u_emission": gbuffer.emission,
                              "u_albedo": gbuffer.albedo,
                              "u_ambient": ambient_of(targets, lighting), **layer_inputs},
                             c.uniforms)
            outputs, fused = blur_and_compose(targets, raw, key, gbuffer, lighting,
                                              settings, radius, timer, plan, packed=packed,
                                              compose="composite" in frame.schedule)
            aovs = read_outputs(outputs, plan) if read else {}
            log = frame_log(settings, radius, size, lighting is not None, bounce, fused)
            if settings.layers == 2:
                log.append("second depth layer (depth peeling) used for occlusion"
                           + (" and senders" if bounce else ""))
            if bounce:
                log.append(f"indirect radius {indirect_radius:g} world units, d clamped "
                           f"below {settings.min_distance * indirect_radius:g}")
            return aovs, log

        return self.frames_result(scene, settings, plan, body)


# Depth peeling must reject the first layer's own fragments, rasterised again bit for bit the
# same, without losing a surface right behind it: 1e-5 of the depth is 10x the float32 view-depth
# resolution and far below any gap between two surfaces a stage means.
PEEL_EPSILON = 1e-5


def render_second_layer(scene, gbuffer):
    """The second depth layer behind ``gbuffer`` (``ssdo_peel.frag.glsl``), as a `GBuffer`.

    The same geometry, matrices and depth mapping as `gbuffer.render_gbuffer`; every fragment not
    behind the first layer is discarded, so the depth test keeps the nearest surface behind it.
    """
    import moderngl   # the GL binding: imported where a frame is drawn (an optional dependency)

    ctx = get_context()
    geometry = scene_geometry(scene)
    w, h = gbuffer.size
    targets = gbuffer_textures(ctx, (w, h))
    depth_attachment = ctx.depth_renderbuffer((w, h))
    fbo = ctx.framebuffer([targets[name] for name in GBUFFER_TARGETS], depth_attachment)
    camera = gbuffer.camera
    program, vao = geometry_program("ssdo_peel.frag.glsl", geometry, camera,
                                    gbuffer.view_from_world, gbuffer.projection,
                                    u_peel_epsilon=PEEL_EPSILON)
    fbo.use()
    ctx.viewport = (0, 0, w, h)
    fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
    ctx.enable_only(moderngl.DEPTH_TEST)
    ctx.depth_func = "<"
    for draw in geometry.draws:
        set_draw_material(program, draw)
        # Every sampler of the draw at once (`bind_textures` owns the units): the first
        # layer's depth and the material's cutout mask.
        bind_textures(program, {"u_first_depth": gbuffer.depth, **cutout_samplers(program, draw)})
        vao.render(moderngl.TRIANGLES, vertices=draw.count, first=draw.first)
    ctx.disable(moderngl.DEPTH_TEST)
    return GBuffer(width=w, height=h, camera=camera, view_from_world=gbuffer.view_from_world,
                   projection=gbuffer.projection, framebuffer=fbo,
                   depth_attachment=depth_attachment, **targets)
