"""``raster``: a G-buffer with exact direct lighting and shadow maps.

The "scene without the effect": what a real-time renderer shows before any AO or GI is added:
the G-buffer (`gipipe.backends.gl.gbuffer`) and the direct-light pass every GL backend shares
(`gipipe.backends.gl.lighting`: per light ``direct = albedo / pi * E * V``, exact irradiance E,
shadow-map visibility V, the dome's unshadowed ambient term), drawn per frame by the frame
skeleton (`gipipe.backends.gl.frames.GLBackend.frames_result`) with raster's shadow settings.

AOVs: ``direct`` (with the dome's ambient term), ``emission`` (the visible face's emitted
radiance, front faces only; the dome's radiance on the background) and ``beauty = direct +
emission`` (emission always included, as in every backend: gipipe/backends/base.py); only what
the plan asks.
Timings: ``gbuffer``, ``static_shadow_maps`` (one-off; ``shadow_maps``, per frame, on a stage
that animates a light or caster: `gipipe.backends.gl.lighting.shadow_map_pass`), ``shadow``
(visibility), ``direct``; median of ``frames`` frames after ``warmup`` frames, wall clock on
llvmpipe (`gipipe.backends.gl.context.PassTimer`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from gipipe.backends.base import (AOV_UNITS, ContractProfile, RenderResult, frames_setting,
                                  warmup_setting)
from gipipe.backends.gl.context import is_software_renderer, renderer_name
from gipipe.backends.gl.frames import Frame, GLBackend
from gipipe.backends.gl.gbuffer import gbuffer_pass, render_gbuffer
from gipipe.backends.gl.lighting import ShadowSettings, direct_radiance, lighting_passes
from gipipe.backends.passes import PassGraph
from gipipe.scene.lights import dome_radiance


@dataclass(frozen=True)
class RasterSettings(ShadowSettings):
    """Settings of the raster backend (presets: `RasterBackend.presets`; table: docs/settings.md):
    the shadow settings of the direct-light pass (`ShadowSettings`), then the frame counts."""

    frames: int = frames_setting()
    warmup: int = warmup_setting()


class RasterBackend(GLBackend):
    """G-buffer + exact direct light + shadow maps (module doc). AOVs direct, emission, beauty."""

    name: ClassVar[str] = "raster"
    Settings: ClassVar[type] = RasterSettings
    effects: ClassVar[frozenset] = frozenset({"direct", "emission"})
    shading: ClassVar[str] = "diffuse"     # Lambertian only (albedo / pi)
    description: ClassVar[str] = "moderngl G-buffer, exact area-light irradiance, PCF shadow maps"
    contract_profile: ClassVar[ContractProfile] = ContractProfile("low", {"frames": 1,
                                                                          "warmup": 0})
    presets: ClassVar[dict] = {
        "default": {},
        "low": {"shadow_map_size": 512, "shadow_samples": 1, "pcf_taps": 4, "pcf_radius": 1.0},
        "medium": {"shadow_map_size": 1024, "shadow_samples": 4, "pcf_taps": 8},
        "high": {"shadow_map_size": 1024, "shadow_samples": 9, "pcf_taps": 8, "pcf_radius": 2.0},
        "ultra": {"shadow_map_size": 1024, "shadow_samples": 16, "pcf_taps": 12,
                  "pcf_radius": 2.0},
    }

    # Geometry AOVs (`gipipe.backends.registry.geometry_backend`): what the camera sees, for
    # the pipeline's pixel regions (`gipipe.scoring.score`'s edge band and surfaces).
    geometry_aovs: ClassVar[frozenset] = frozenset({"depth", "normal", "emission"})

    def render_geometry(self, scene) -> RenderResult:
        """The G-buffer as AOVs: ``depth`` (h, w) linear view depth, world units, +inf on the
        background; ``normal`` (h, w, 3) view-space unit shading normal (turned towards the
        viewer), 0 on the background; ``emission`` (h, w, 3) the visible surface's emitted
        radiance (the dome's on the background)."""
        gbuffer = render_gbuffer(scene)
        try:
            depth = gbuffer.read("depth")[..., 0]
            normal = gbuffer.read("normal")
            emission = gbuffer.read("emission")[..., :3]
        finally:
            gbuffer.release()
        covered = normal[..., 3] > 0
        result = RenderResult(self.name, "geometry", self.Settings())
        result.add("depth", np.where(covered, depth, np.float32(np.inf)), "world units")
        result.add("normal", normal[..., :3] * covered[..., None], "1")
        result.add("emission", emission, AOV_UNITS["emission"])
        return result

    def passes(self, scene, settings: RasterSettings, plan) -> PassGraph:
        # The direct AOV and beauty are read back and summed on the CPU; beauty holds the
        # direct light only when the plan asks for it (emission always, base.py).
        lit = ("direct_light", "ambient", "albedo")
        return PassGraph(self.name, [gbuffer_pass(), *lighting_passes(scene)], {
            "direct": lit, "emission": ("emission",),
            "beauty": ("emission",) + (lit if "direct" in plan else ())})

    def direct_settings(self, settings: RasterSettings) -> RasterSettings:
        return settings     # raster's light is drawn with its own shadow settings

    def _render(self, scene, settings: RasterSettings, plan, *,
                ao_radius: float) -> RenderResult:   # no AO here: ao_radius is unused
        resolution = []

        def body(frame: Frame, read: bool):
            # The passes are the frame skeleton's (`GLBackend.frames_result`); raster reads
            # the last frame's G-buffer and light back and sums them on the CPU.
            if not read:
                return {}, []
            gbuffer = frame.gbuffer
            resolution[:] = [gbuffer.width, gbuffer.height]
            albedo = gbuffer.read("albedo")[..., :3]
            geometry = gbuffer.read("normal")[..., 3:4] > 0
            emission = gbuffer.read("emission")[..., :3]
            direct = direct_radiance(frame.lighting, albedo, geometry)
            aovs = {}
            if "direct" in plan.aovs:
                aovs["direct"] = direct
            if "emission" in plan.aovs:
                aovs["emission"] = emission
            if "beauty" in plan.aovs:
                # Emission (light shapes, emissive faces, the sky) is always part of beauty, as
                # in the reference, whether or not the plan asks for the emission AOV (base.py).
                beauty = (direct if "direct" in plan else 0.0) + emission
                aovs["beauty"] = np.broadcast_to(beauty, albedo.shape)
            return aovs, []

        result = self.frames_result(scene, settings, plan, body)
        result.metadata.update({
            "renderer": renderer_name(), "software_renderer": is_software_renderer(),
            "resolution": resolution,
            "lights": [l.describe() for l in scene.lights],
            "dome_ambient": [float(x) for x in dome_radiance(scene.lights)]})
        result.log.append(f"raster: {len(scene.lights)} light(s), shadows "
                          f"{'on' if settings.shadows else 'off'}, "
                          f"{settings.shadow_samples} sample(s) per area light")
        dark = [l.path for l in scene.lights if not l.emits()]
        if dark:
            result.log.append(f"raster: {', '.join(dark)}: emit no light; left out")
        return result
