"""Stage settings: what a stage says about how to render it, apart from its geometry.

Units and axis (``metersPerUnit``, ``upAxis``), the RenderSettings prim gipipe reads and its
``gipipe:*`` attributes, the AO radius (authored, or a fraction of the scene's diagonal), the
effect plan (authored in ``gipipe:effects``, or inferred from the lights), the resolution and the
aspect-ratio conform policy.
"""
from __future__ import annotations

import math
from pathlib import Path

from pxr import UsdGeom, UsdRender

from gipipe.scene.camera import CONFORM_POLICIES
from gipipe.scene.effects import (DEFAULT_AO_RADIUS_FRACTION, EFFECTS, EffectPlan, infer_effects,
                            parse_effects)
from gipipe.errors import StageError
from gipipe.scene.model import StageSettings

DEFAULT_RESOLUTION = (512, 512)
MAX_RESOLUTION = 16384  # per side; larger requests are refused, not allocated


def stage_units(stage, file: Path, warnings: list[str]) -> tuple[float, str]:
    """(metersPerUnit, upAxis) of the stage, with USD's fallbacks (0.01, Y) and a warning for
    each that is not authored; an upAxis other than Y or Z is read as Y."""
    if stage.HasAuthoredMetadata("metersPerUnit"):
        meters_per_unit = float(UsdGeom.GetStageMetersPerUnit(stage))
    else:
        meters_per_unit = 0.01
        warnings.append("metersPerUnit not authored; using the USD fallback 0.01 (centimetres)")
    if stage.HasAuthoredMetadata("upAxis"):
        up_axis = str(UsdGeom.GetStageUpAxis(stage))
    else:
        up_axis = "Y"
        warnings.append("upAxis not authored; using the USD fallback Y")
    if up_axis not in ("Y", "Z"):
        warnings.append(f"upAxis {up_axis!r} is not Y or Z; treated as Y")
        up_axis = "Y"
    if not (math.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise StageError(file, f"metersPerUnit {meters_per_unit} must be positive")
    return meters_per_unit, up_axis


def render_settings_prim(stage):
    """The RenderSettings prim gipipe reads (stage metadata first, else the only one)."""

    settings = UsdRender.Settings.GetStageRenderSettings(stage)
    if settings and settings.GetPrim():
        return settings
    found = [p for p in stage.Traverse() if p.IsA(UsdRender.Settings)]
    if not found:
        return None
    return UsdRender.Settings(sorted(found, key=lambda p: str(p.GetPath()))[0])


def gipipe_attributes(prim) -> dict:
    """{name: value} of every authored ``gipipe:*`` attribute of ``prim`` (the RenderSettings
    prim): what `read_settings` and the backends' stage settings read."""
    out = {}
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if name.startswith("gipipe:") and attr.HasAuthoredValue():
            value = attr.Get()
            if hasattr(value, "__len__") and not isinstance(value, str):
                value = [v if isinstance(v, str) else v for v in value]
            out[name] = value
    return out


def read_settings(attributes: dict, rs_path: str | None, diagonal: float,
                   file: Path) -> StageSettings:
    """`StageSettings` with the AO radius: ``gipipe:ao:radius`` when authored (positive and
    finite, else a one-line error), else DEFAULT_AO_RADIUS_FRACTION of the scene's diagonal."""
    radius_value = attributes.get("gipipe:ao:radius")
    if radius_value is not None:
        try:
            ao_radius = float(radius_value)
        except (TypeError, ValueError):
            raise StageError(file, "gipipe:ao:radius must be a float", rs_path) from None
        if not (math.isfinite(ao_radius) and ao_radius > 0):
            raise StageError(file, f"gipipe:ao:radius {radius_value} must be positive and finite",
                             rs_path)
    else:
        ao_radius = DEFAULT_AO_RADIUS_FRACTION * diagonal if diagonal > 0 else 1.0
    return StageSettings(rs_path, attributes, ao_radius, radius_value is not None)


def effect_plan(settings: StageSettings, lights: list, file: Path) -> EffectPlan:
    """The effects to simulate: ``gipipe:effects`` when authored, else inferred from the lights
    (`gipipe.scene.effects.infer_effects`)."""
    attributes = settings.attributes
    if "gipipe:effects" in attributes:
        requested = parse_effects(attributes["gipipe:effects"], str(file), settings.prim)
        # In the contract's order: a frozenset's own order changes with the hash seed.
        return EffectPlan(requested, "authored",
                          {e: "authored in gipipe:effects" for e in EFFECTS if e in requested})
    finite = [l for l in lights if l.type != "dome"]
    return infer_effects(has_lights=bool(lights), has_non_dome_light=bool(
        [l for l in finite if l.type != "mesh"]), has_emission=any(
        l.type == "mesh" for l in lights), ao_radius_authored=settings.ao_radius_authored)


def render_resolution(rs, resolution, file: Path) -> tuple[int, int]:
    """Flag > RenderSettings ``resolution`` > 512x512 (an explicit request wins)."""
    if resolution is None and rs is not None and rs.GetResolutionAttr().HasAuthoredValue():
        resolution = tuple(rs.GetResolutionAttr().Get())
    if resolution is None:
        resolution = DEFAULT_RESOLUTION
    w, h = (int(x) for x in resolution)
    if not (1 <= w <= MAX_RESOLUTION and 1 <= h <= MAX_RESOLUTION):
        raise StageError(file, f"resolution {w}x{h} outside 1..{MAX_RESOLUTION} per side")
    return w, h


def conform_policy(rs) -> str:
    """The RenderSettings ``aspectRatioConformPolicy`` when it is one gipipe knows, else
    expandAperture (USD's fallback)."""
    policy = "expandAperture"
    if rs is not None:
        authored_policy = rs.GetAspectRatioConformPolicyAttr().Get()
        if authored_policy in CONFORM_POLICIES:
            policy = str(authored_policy)
    return policy
