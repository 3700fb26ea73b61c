"""UsdLux light prims -> `Light` records (the radiometric conversion is `gipipe.scene.lights`).

`read_light` makes the record of one light prim; `read_light_inputs` reads the UsdLux inputs
(also of a MeshLightAPI mesh, whose radiance the mesh reader computes from its area). Plain
functions: they take the time to read at (a Usd.TimeCode), the stage file (named in errors) and
the loader's warning list, and hold no state.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pxr import UsdGeom, UsdLux

from gipipe.errors import StageError
from gipipe.scene.geometry import MAX_COORDINATE, world_matrix
from gipipe.scene.lights import Light, LightInputs, radiometric
from gipipe.scene.materials import read_texture_file


MAX_DISTANT_ANGLE = 180.0   # degrees: a DistantLight's angle is the full angular diameter

def _with_radiometry(shape: Light, inputs: LightInputs) -> Light:
    """A sphere, rect or disk light with its radiance, from its emitting area (`Light.area`)."""
    return dataclasses.replace(shape, **radiometric(shape.type, inputs, area=shape.area))


def read_light_inputs(prim, time, file) -> LightInputs:
    """The UsdLux inputs of a light (or a LightAPI / MeshLightAPI mesh) at ``time``; NaN or Inf
    in any is a one-line `StageError`."""

    api = UsdLux.LightAPI(prim)

    def get(attr, default):
        value = attr.Get(time) if attr else None
        return default if value is None else value

    inputs = LightInputs(
        intensity=float(get(api.GetIntensityAttr(), 1.0)),
        exposure=float(get(api.GetExposureAttr(), 0.0)),
        color=tuple(float(c) for c in get(api.GetColorAttr(), (1.0, 1.0, 1.0))),
        normalize=bool(get(api.GetNormalizeAttr(), False)),
        enable_color_temperature=bool(get(api.GetEnableColorTemperatureAttr(), False)),
        color_temperature=float(get(api.GetColorTemperatureAttr(), 6500.0)))
    values = (inputs.intensity, inputs.exposure, *inputs.color, inputs.color_temperature)
    if not all(math.isfinite(v) for v in values):
        raise StageError(file, "light inputs contain NaN or Inf", str(prim.GetPath()))
    return inputs


def read_light(prim, xform_cache, time, file, warnings: list[str]) -> Light | None:
    """The `Light` record of a UsdLux light prim (or a gprim or untyped prim with LightAPI),
    placed by ``xform_cache`` (a UsdGeom.XformCache at ``time``); None, with a warning, for a
    light type gipipe does not read."""

    path = str(prim.GetPath())
    inputs = read_light_inputs(prim, time, file)
    xf = world_matrix(xform_cache, prim, file)
    position = xf[:3, 3].copy()
    axis = xf[:3, :3] @ np.array([0.0, 0.0, -1.0])
    normal = axis / np.linalg.norm(axis)

    def size(attr, name: str) -> float:
        """A light's shape attribute: finite and >= 0, else a one-line error."""
        value = attr.Get(time)
        value = 0.0 if value is None else float(value)
        if not (math.isfinite(value) and value >= 0):
            raise StageError(file, f"light {name} {value} must be finite and >= 0", path)
        return value

    if prim.IsA(UsdLux.DistantLight):
        angle = size(UsdLux.DistantLight(prim).GetAngleAttr(), "angle")
        if angle > MAX_DISTANT_ANGLE:
            # A disc wider than the whole hemisphere means nothing, and sin^2(angle / 2) would
            # fall again towards 0 at 360; read as the hemisphere, as Cycles clamps its sun.
            warnings.append(f"{path}: distant light angle {angle:g} degrees is above "
                            f"{MAX_DISTANT_ANGLE:g}; read as {MAX_DISTANT_ANGLE:g}")
            angle = MAX_DISTANT_ANGLE
        return Light(path, "distant", position=position, normal=normal, angle_deg=angle,
                     **radiometric("distant", inputs, angle_deg=angle))
    if prim.IsA(UsdLux.SphereLight):
        light = UsdLux.SphereLight(prim)
        with np.errstate(over="ignore"):    # a scale beyond float64 is refused below
            scale = float(np.cbrt(abs(np.linalg.det(xf[:3, :3]))))
        radius = size(light.GetRadiusAttr(), "radius") * scale
        if radius > MAX_COORDINATE:    # its area (radius^2) would overflow float64 here
            raise StageError(file, f"light radius reaches {radius:.3g} stage units, beyond "
                                   f"float32's {MAX_COORDINATE:.3g}", path)
        if bool(light.GetTreatAsPointAttr().Get(time)) or radius <= 0:
            return Light(path, "point", position=position, radius=radius,
                         **radiometric("point", inputs, radius=radius))
        return _with_radiometry(Light(path, "sphere", position=position, radius=radius),
                                inputs)
    if prim.IsA(UsdLux.RectLight):
        light = UsdLux.RectLight(prim)
        width = size(light.GetWidthAttr(), "width")
        height = size(light.GetHeightAttr(), "height")
        u, v = xf[:3, 0] * width / 2, xf[:3, 1] * height / 2
        rect = _with_radiometry(
            Light(path, "rect", position=position, normal=normal, axis_u=u, axis_v=v),
            inputs)
        return _rect_texture(prim, path, rect, time, file, warnings)
    if prim.IsA(UsdLux.DiskLight):
        radius = size(UsdLux.DiskLight(prim).GetRadiusAttr(), "radius")
        u, v = xf[:3, 0] * radius, xf[:3, 1] * radius
        disk = Light(path, "disk", position=position, normal=normal, axis_u=u, axis_v=v)
        disk = dataclasses.replace(disk, radius=float(np.sqrt(disk.area / np.pi)))  # world
        return _with_radiometry(disk, inputs)
    if prim.IsA(UsdLux.DomeLight) or prim.IsA(UsdLux.DomeLight_1):
        return _dome(prim, path, inputs, xf, time, file, warnings)
    warnings.append(f"{path}: light type {prim.GetTypeName()} not supported; ignored")
    return None


def _rect_texture(prim, path: str, rect: Light, time, file, warnings: list[str]) -> Light:
    """A RectLight with its ``inputs:texture:file`` (UsdLux: the texture modulates the
    emitted colour, st (0, 0) at the light's local (-width/2, -height/2), s along +X, t
    along +Y). The record keeps the texture divided by its mean and the radiance times that
    mean (`gipipe.scene.lights.Light`): backends that sample it get the texture exactly, those that
    cannot get the rectangle's mean radiance."""
    resolved = _light_texture_file(prim, path, "RectLight", time, warnings)
    if resolved is None:
        return rect
    rgb = _light_texture_rgb(resolved, path, file)
    mean = rgb.reshape(-1, 3).mean(axis=0)
    relative = np.divide(rgb, mean, out=np.zeros_like(rgb), where=mean > 0)
    return dataclasses.replace(rect, radiance=np.asarray(rect.radiance) * mean,
                               texture=np.ascontiguousarray(relative, np.float32),
                               texture_path=resolved)


def _light_texture_file(prim, path: str, what: str, time, warnings: list[str]) -> str | None:
    """The resolved ``inputs:texture:file`` of a light; None when unauthored or not found
    (then named in a warning: the constant colour is used)."""
    asset = prim.GetAttribute("inputs:texture:file").Get(time)
    if asset is None or not asset.path:
        return None
    if not asset.resolvedPath:
        warnings.append(f"{path}: {what} texture {asset.path} not found; the constant "
                             f"colour is used")
        return None
    return asset.resolvedPath


def _light_texture_rgb(resolved: str, path: str, file) -> np.ndarray:
    """(h, w, 3) float64 linear, >= 0, of a light's texture file (grey ones repeated)."""
    image = read_texture_file(resolved, "auto", file, path)
    rgb = image[..., :3] if image.shape[2] >= 3 else np.repeat(image[..., :1], 3, axis=2)
    return np.clip(np.asarray(rgb, np.float64), 0.0, None)


def _dome(prim, path: str, inputs: LightInputs, xf: np.ndarray, time, file,
          warnings: list[str]) -> Light:
    """A DomeLight (or DomeLight_1) and its lat-long texture (gipipe.scene.lights, module doc)."""
    frame = xf[:3, :3] / np.linalg.norm(xf[:3, :3], axis=0)   # rotation only
    pole = prim.GetAttribute("poleAxis").Get(time) if prim.IsA(UsdLux.DomeLight_1) \
        else None
    if pole == "Z" or (pole == "scene" and UsdGeom.GetStageUpAxis(prim.GetStage()) == "Z"):
        frame = frame @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])   # +Y onto +Z
    light = Light(path, "dome", frame=frame, **radiometric("dome", inputs))
    resolved = _light_texture_file(prim, path, "dome", time, warnings)
    if resolved is None:
        return light
    asset = prim.GetAttribute("inputs:texture:file").Get(time)
    fmt = str(prim.GetAttribute("inputs:texture:format").Get(time) or "automatic")
    if fmt not in ("automatic", "latlong"):
        warnings.append(f"{path}: dome texture format {fmt!r} not supported (latlong "
                             f"only); the constant colour is used")
        return light
    rgb = _light_texture_rgb(resolved, path, file)
    h, w = rgb.shape[:2]
    if fmt == "automatic" and w != 2 * h:
        warnings.append(f"{path}: dome texture {asset.path} is {w}x{h}, not 2:1; read "
                             f"as a lat-long map")
    return dataclasses.replace(light, texture=np.ascontiguousarray(rgb, np.float32),
                               texture_path=resolved)
