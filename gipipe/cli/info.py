"""What ``gipipe info`` reports about a loaded stage (JSON-ready)."""
from __future__ import annotations

from gipipe.scene import Scene, open_stage
from gipipe.scene.effects import EFFECTS


def camera_info(cam) -> dict | None:
    """``path``, ``projection``, ``fov`` (degrees, or the window size in world units when
    orthographic) and ``clipping_range``; None for a stage without a camera."""
    if cam is None:
        return None
    fov = {"x_deg": cam.fov_x_deg, "y_deg": cam.fov_y_deg} if cam.projection == "perspective" \
        else {"width": cam.window[1] - cam.window[0], "height": cam.window[3] - cam.window[2]}
    return {"path": cam.path, "projection": cam.projection, "fov": fov,
            "clipping_range": [cam.near, cam.far], "window": list(cam.window)}


def resolution_source(scene: Scene, flag: bool = False) -> str | None:
    """Where the render resolution comes from, the first that applies: ``"flag"``
    (``--resolution``), ``"stage"`` (the RenderSettings prim authors it), ``"default"``
    (`gipipe.scene.DEFAULT_RESOLUTION`); None without a camera (nothing renders)."""
    if scene.camera is None:
        return None
    if flag:
        return "flag"
    if scene.settings.prim is None:
        return "default"

    stage = open_stage(scene.path)      # held: a prim of a collected stage is expired
    prim = stage.GetPrimAtPath(scene.settings.prim)
    authored = bool(prim) and prim.GetAttribute("resolution").HasAuthoredValue()
    return "stage" if authored else "default"


def resolution_text(data: dict) -> str:
    """The human view of ``resolution`` and ``resolution_source``."""
    if data["resolution"] is None:
        return "none (no camera to render with)"
    w, h = data["resolution"]
    return f"{w}x{h} " + {"flag": "(--resolution)", "stage": "(RenderSettings)",
                          "default": "(gipipe's default: the stage authors none)"}[
                              data["resolution_source"]]


def stage_info(scene: Scene, resolution_flag: bool = False) -> dict:
    """The JSON ``gipipe info --json`` prints. ``camera``, ``resolution`` and
    ``resolution_source`` (`resolution_source`) are None for a stage without a camera (such a
    stage can be inspected, not rendered). ``effects.reasons`` lists the effects in the
    contract's order (`gipipe.scene.effects.EFFECTS`), so the output is the same on every run."""
    cam = scene.camera
    effects = scene.effects.to_dict()
    effects["reasons"] = {e: effects["reasons"][e] for e in EFFECTS if e in effects["reasons"]}
    return {
        "stage": str(scene.path),
        "name": scene.name,
        "meshes": len(scene.meshes),
        "triangles": scene.triangle_count,
        "instances": scene.instance_count,
        "materials": len(scene.materials),
        "lights": [light.describe() for light in scene.lights],
        "camera": camera_info(cam),
        "resolution": list(cam.resolution) if cam is not None else None,
        "resolution_source": resolution_source(scene, resolution_flag),
        "meters_per_unit": scene.meters_per_unit,
        "up_axis": scene.up_axis,
        "time": scene.time,
        "ao_radius": scene.ao_radius,
        "ao_radius_authored": scene.settings.ao_radius_authored,
        "effects": effects,
        "bounds": scene.bounds.tolist(),
        "warnings": list(scene.warnings),
    }
