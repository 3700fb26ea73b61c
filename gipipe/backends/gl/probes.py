"""``probes``: a grid of irradiance probes baked with Mitsuba 3, drawn in moderngl as DDGI does.

Majercik, Guertin, Nowrouzezahrai, McGuire, "Dynamic Diffuse Global Illumination with
Ray-Traced Irradiance Fields", JCGT 8(2), 2019 (DDGI), with Unity's APV validity and dilation.
What engines light from probes is everything a lightmap cannot: what moves and what has no
lightmap UVs. The bake (`gipipe.backends.mitsuba.probes`: the grid, SH L2 irradiance from the
reference's path tracer, depth moments, validity) runs once per static scene; this module is the
view, per pixel (``probes.frag.glsl``):

    E(x, n) = sum_i w_i E_i(n) / sum_i w_i over the 8 probes of the cell around x' = x +
              normal_bias n + view_bias v (DDGI's surface bias, world units), with
              w_i = trilinear_i x backface_i x chebyshev_i (``visibility = chebyshev``; 1 for
              ``none``) and RTXGI's crush of weights below 0.2;
    indirect = albedo / pi * E_indirect(x, n)   (a Lambertian receiver: albedo / pi of the
              irradiance; E is irradiance [W / unit^2], so a white furnace of radiance L gives
              E = pi L and indirect = albedo L).

``direct`` is raster's real-time direct light (shadow maps, exact area lights:
`gipipe.backends.gl.lighting.shade_direct`) by default (``direct = raster``: real-time lights plus
probes for the bounce, as most engines ship); ``direct = probes`` takes it from the probes'
direct field instead (baked lights), albedo / pi * E_direct(x, n). ``beauty`` = direct +
indirect + emission (the G-buffer's), as every backend's. The split is the reference's: light
that reached the receiver straight from an emitter (or the dome) is direct, the rest indirect.

Prims that move (animated transforms, points or visibility) or carry ``gipipe:dynamic = true``
are not baked; they are drawn in the G-buffer and lit by the probes like any surface, so every
frame of a shot reuses one bake (its cost is the ``bake`` pass, `RenderResult.bake_ms`).

Passes: bake (one-off: the probe field, cached), gbuffer, shadow + direct (raster's, only with
``direct = raster``), probe_lighting. Departures from DDGI: the probes are baked once, not
updated per frame with hysteresis; irradiance is SH L2 per probe (Unity's, Frostbite's) rather
than DDGI's octahedral irradiance map; depth moments are looked up bilinearly inside each
probe's tile (no border texels), and probes are not relocated (invalid ones are filled from
their neighbours, Unity's APV dilation, instead).

Settings: `ProbeSettings` (stage attributes ``gipipe:probes:<camelCase>``); docs/settings.md is
the table, docs/probes.md the manual.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gipipe.backends.base import (ContractProfile, RenderResult, Settings, frames_setting,
                                  require_ray_tracing, setting, warmup_setting)
from gipipe.backends.gl.context import bind_textures, fullscreen_quad, get_context, load_program
from gipipe.backends.gl.frames import Frame, GLBackend
from gipipe.backends.gl.gbuffer import gbuffer_pass, read_texture
from gipipe.backends.gl.lighting import direct_radiance, lighting_passes
from gipipe.backends.mitsuba.probes import PROBES_VERSION, bake_probes
from gipipe.backends.passes import Pass, PassGraph
from gipipe.backends.probeview import ProbeView

VISIBILITY_MODES = ("none", "chebyshev")
DIRECT_MODES = ("raster", "probes")
# DDGI's surface bias (sec. 4.3) in cells, when the setting is 0: a tenth of the smallest cell
# side off the surface along the normal, a fifth towards the viewer. Chosen, not tuned: enough
# that the biased point leaves a surface's own depth-moment shadow, small against a cell (the
# two-rooms stage's wall is 1/20 of a cell thick, and the bias moves away from it).
NORMAL_BIAS_CELLS = 0.1
VIEW_BIAS_CELLS = 0.2
# A probe whose rays hit back faces this often is inside geometry (DDGI's probe classification
# and RTXGI use a quarter; Unity's APV exposes it as "validity", default 0.25 too... in its own
# sense of the word, the share of back faces a probe may see).
DEFAULT_BACKFACE_FRACTION = 0.25


@dataclass(frozen=True)
class ProbeSettings(Settings):
    """Settings of the ``probes`` backend (docs/settings.md: the table; docs/probes.md)."""

    spacing: float = setting(0.0, unit="world units", range="[0, inf)",
                             doc="between probes; 0 = the static bounds' longest axis over "
                                 "probes_per_axis")
    probes_per_axis: int = setting(8, unit="probes", range="[1, 256]",
                                   doc="along the longest axis, used when spacing is 0")
    max_probes: int = setting(4096, unit="probes", range="[1, 65536]",
                              doc="a larger grid is refused (raise this or the spacing)")
    rays: int = setting(256, unit="rays per probe", range="[16, 65536]",
                        doc="path-traced directions per probe (irradiance and depth moments)")
    bounces: int = setting(8, range="[0, 1024]", doc="diffuse bounces of the light a probe "
                           "gathers, counted as the reference counts them")
    rr_depth: int = setting(5, range="[1, inf)", doc="path depth from which Russian roulette "
                            "may end paths (unbiased)")
    light_samples: int = setting(16, unit="samples per probe", range="[1, 4096]",
                                 doc="emitter samples for distant and point lights")
    depth_resolution: int = setting(16, unit="texels", range="[2, 64]",
                                    doc="side of each probe's octahedral depth-moment map")
    backface_fraction: float = setting(DEFAULT_BACKFACE_FRACTION, range="(0, 1]",
                                       doc="a probe seeing more back faces than this is "
                                           "invalid (inside geometry) and filled from its "
                                           "neighbours")
    visibility: str = setting("chebyshev", choices=VISIBILITY_MODES,
                              doc="chebyshev: DDGI's depth-moment test; none: trilinear and "
                                  "backface weights only")
    normal_bias: float = setting(0.0, unit="world units", range="[0, inf)",
                                 doc=f"surface bias along the normal; 0 = {NORMAL_BIAS_CELLS:g} "
                                     "x the smallest cell side")
    view_bias: float = setting(0.0, unit="world units", range="[0, inf)",
                               doc=f"surface bias towards the viewer; 0 = {VIEW_BIAS_CELLS:g} x "
                                   "the smallest cell side")
    direct: str = setting("raster", choices=DIRECT_MODES,
                          doc="raster: real-time direct light (shadow maps); probes: the "
                              "probes' baked direct light")
    seed: int = setting(0, range="[0, inf)", doc="sampler seed of the bake")
    output_dir: str = setting("", stage=False, doc="DIR of the output contract: the bake is "
                              "cached in DIR/<stage>/probes/<preset>; \"\" = in this process "
                              "only")
    preset: str = setting("default", stage=False, role="preset",
                          doc="the preset these settings came from (names the cache folder)")
    frames: int = frames_setting()
    warmup: int = warmup_setting()


PRESETS = {
    "low": {"probes_per_axis": 4, "rays": 128, "depth_resolution": 8},
    "medium": {},
    "high": {"probes_per_axis": 12, "rays": 1024},
    "no-visibility": {"visibility": "none"},
    "baked-direct": {"direct": "probes"},
}
PRESETS["default"] = dict(PRESETS["medium"])


def probe_constants(settings: ProbeSettings, grid, eye, orthographic: bool,
                    columns: int) -> dict:
    """Settings + grid + camera -> the uniforms ``probes.frag.glsl`` sees (pure; no GL).

    eye: (3,) world position of the camera (the G-buffer's view space is camera-relative);
    columns: probes per row of the texture atlas. Biases of 0 resolve here, once, to
    `NORMAL_BIAS_CELLS` / `VIEW_BIAS_CELLS` x the smallest cell side.
    """
    smallest = float(np.min(grid.cell))
    normal_bias = settings.normal_bias if settings.normal_bias > 0 else NORMAL_BIAS_CELLS * smallest
    view_bias = settings.view_bias if settings.view_bias > 0 else VIEW_BIAS_CELLS * smallest
    first = np.asarray(grid.first, np.float64) - np.asarray(eye, np.float64)
    return {"u_first": tuple(float(x) for x in first),
            "u_cell": tuple(float(x) for x in grid.cell),
            "u_counts": tuple(int(c) for c in grid.counts),
            "u_atlas_columns": int(columns),
            "u_depth_resolution": int(settings.depth_resolution),
            "u_visibility": VISIBILITY_MODES.index(settings.visibility),
            "u_normal_bias": float(normal_bias), "u_view_bias": float(view_bias),
            "u_orthographic": int(orthographic),
            "u_with_direct": int(settings.direct == "probes")}


def atlas_columns(count: int) -> int:
    """Probes per row of the textures' atlas: a near-square layout (GL caps each side)."""
    return max(1, math.ceil(math.sqrt(count)))


def probe_textures(ctx, field) -> tuple[object, object, int]:
    """(SH texture, depth-moment texture, atlas columns) of a `ProbeField`, RGBA32F, nearest.

    SH: probe i's 18 texels at (column * 18 + k, row), k < 9 its indirect and 9..17 its direct
    coefficients; moments: its R x R tile at (column * R, row * R), (mean, mean^2, 0, 0)."""
    import moderngl

    count = field.grid.count
    columns = atlas_columns(count)
    rows = math.ceil(count / columns)
    sh = np.zeros((rows * columns, 18, 4), np.float32)
    sh[:count, :9, :3] = field.irradiance_indirect
    sh[:count, 9:, :3] = field.irradiance_direct
    sh = sh.reshape(rows, columns * 18, 4)
    r = field.moments.shape[1]
    moments = np.zeros((rows * columns, r, r, 4), np.float32)
    moments[:count, ..., :2] = field.moments
    moments = moments.reshape(rows, columns, r, r, 4).transpose(0, 2, 1, 3, 4) \
        .reshape(rows * r, columns * r, 4)
    textures = []
    for image in (sh, moments):
        texture = ctx.texture((image.shape[1], image.shape[0]), 4,
                              np.ascontiguousarray(image).tobytes(), dtype="f4")
        texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
        textures.append(texture)
    return textures[0], textures[1], columns


class ProbesBackend(GLBackend):
    """Irradiance probes (Mitsuba bake, DDGI view); module doc. AOVs direct, indirect, emission,
    beauty."""

    name = "probes"
    Settings = ProbeSettings
    presets = PRESETS
    effects = frozenset({"direct", "indirect", "emission"})
    shading = "diffuse"      # probes hold irradiance; drawn times albedo / pi (Lambertian)
    # Not a Monte Carlo image: the bake is seeded (its seed is part of what is scored, as a
    # screen-space kernel's is), the image carries no variance, and its direct light is raster's.
    monte_carlo = False
    code_version = PROBES_VERSION   # part of every job key: a changed bake rescores
    # The contract tests' cheap bake: fewer rays and bounces than "low", one timed frame.
    contract_profile = ContractProfile("low", {"rays": 64, "light_samples": 4, "bounces": 2,
                                               "frames": 1, "warmup": 0})
    description = ("irradiance probes (SH L2, Mitsuba-baked) with DDGI's visibility, drawn in "
                   "moderngl over raster's direct light")

    def check_available(self) -> None:
        require_ray_tracing(self.name)
        super().check_available()

    def probe_view(self, scene, settings: ProbeSettings):
        """The baked grid as `gipipe preview --probes` draws it (`gipipe.backends.probeview`):
        positions, validity and the SH irradiance of direct plus indirect light."""

        field = bake_probes(scene, settings)
        return ProbeView(field.grid.positions, field.valid,
                         field.irradiance_direct + field.irradiance_indirect)

    def passes(self, scene, settings: ProbeSettings, plan) -> PassGraph:

        baked_direct = settings.direct == "probes"
        probe_writes = ("probe_indirect",) + (("probe_direct",) if baked_direct else ())
        direct = ("probe_direct", "albedo") if baked_direct else ("direct_light", "ambient",
                                                                   "albedo")
        passes = [Pass("bake", writes=("probes",)), gbuffer_pass()]
        if not baked_direct:
            passes += lighting_passes(scene)
        passes.append(Pass("probe_lighting", reads=("probes", "position", "mapped_normal",
                                                    "albedo"), writes=probe_writes))
        beauty = ("emission",) + (direct if "direct" in plan else ()) \
            + (("probe_indirect",) if "indirect" in plan else ())
        return PassGraph(self.name, passes, {"direct": direct, "indirect": ("probe_indirect",),
                                             "emission": ("emission",), "beauty": beauty})

    def _render(self, scene, settings: ProbeSettings, plan, *, ao_radius: float) -> RenderResult:
        """The view on the frame skeleton (`GLBackend.frames_result`: the G-buffer and, with
        ``direct = raster``, raster's direct light per frame), after the one-off bake (when the
        schedule has it: a plan whose AOVs read the probes)."""
        import moderngl

        s = settings
        ctx = get_context()
        field = bake_probes(scene, s) if "bake" in self.schedule(scene, s, plan) else None
        textures = probe_textures(ctx, field) if field is not None else None
        program = load_program("fullscreen.vert.glsl", "probes.frag.glsl")
        camera = scene.camera
        rigid = camera.frame
        w, h = camera.resolution
        outputs = [ctx.texture((w, h), 4, dtype="f4") for _ in range(2)]
        fbo = ctx.framebuffer(outputs)
        quad = fullscreen_quad(ctx, program)
        if field is not None:
            constants = probe_constants(s, field.grid, rigid[:3, 3],
                                        camera.projection == "orthographic", textures[2])
            for name, value in constants.items():
                program[name].value = value
            program["u_world_from_view"].write(
                np.ascontiguousarray(rigid[:3, :3].T, np.float32).tobytes())

        def body(frame: Frame, read: bool):
            gbuffer = frame.gbuffer
            if "probe_lighting" in frame.schedule:
                with frame.timer("probe_lighting"):
                    fbo.use()
                    ctx.viewport = (0, 0, w, h)
                    fbo.clear(0.0, 0.0, 0.0, 0.0)
                    ctx.disable(moderngl.DEPTH_TEST)
                    bind_textures(program, {"u_position": gbuffer.position,
                                            "u_normal": gbuffer.mapped_normal,
                                            "u_albedo": gbuffer.albedo, "u_sh": textures[0],
                                            "u_moments": textures[1]})
                    quad.render()
            if not read:
                return {}, []
            albedo = gbuffer.read("albedo")[..., :3]
            geometry = gbuffer.read("normal")[..., 3:4] > 0
            emission = gbuffer.read("emission")[..., :3]
            indirect, baked_direct = (read_texture(t)[..., :3] for t in outputs)
            direct = baked_direct if s.direct == "probes" else \
                direct_radiance(frame.lighting, albedo, geometry)
            zero = np.zeros_like(albedo)
            direct = direct if "direct" in plan else zero
            indirect = indirect if "indirect" in plan else zero
            aovs = {name: image for name, image in (("direct", direct), ("indirect", indirect),
                                                    ("emission", emission))
                    if name in plan.aovs}
            if "beauty" in plan.aovs:
                # Emission (light shapes, emissive faces, the sky) is always part of beauty
                # (base.py).
                aovs["beauty"] = direct + indirect + emission
            return aovs, []

        try:
            result = self.frames_result(scene, s, plan, body)
        finally:
            for resource in [quad, fbo, *outputs, *(textures[:2] if textures else ())]:
                resource.release()
        frame_ms = result.timings_ms
        # The one-off bake first (as first baked, also on a cache hit: gipipe.scoring.score splits
        # passes named "bake*" off the frame), then the per-frame passes in schedule order.
        result.timings_ms = ({"bake": round(field.bake_ms, 3)} if field is not None else {}) \
            | frame_ms
        result.metadata["frame_ms"] = round(sum(frame_ms.values()), 4)
        if field is not None:
            grid = field.grid
            result.metadata.update({
                "bake_ms": round(field.bake_ms, 3), "bake_cached": field.cached,
                "probes": {"counts": list(grid.counts), "count": grid.count,
                           "valid": int(field.valid.sum()),
                           "invalid": int(grid.count - field.valid.sum()),
                           "cell": [float(c) for c in grid.cell], "rays": s.rays,
                           "key": field.key},
                "memory_bytes": field.bytes,
                "dynamic_prims": list(field.dynamic)})
            result.log += field.log
            result.log.append(f"probes: {grid.count} probes x {field.bytes // grid.count} bytes "
                              f"= {field.bytes} bytes resident; visibility {s.visibility}, "
                              f"direct from {s.direct}; view {sum(frame_ms.values()):.2f} ms "
                              f"per frame ({result.clock})")
        return result
