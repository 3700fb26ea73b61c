"""UsdLux light prims -> `Light` records (the radiometric conversion is `gipipe.scene.lights`)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pxr import UsdGeom, UsdLux

from gipipe.errors import StageError
from gipipe.scene.lights import Light, LightInputs, radiometric
from gipipe.scene.materials import read_texture_file


def _with_radiometry(shape: Light, inputs: LightInputs) -> Light:
    """A sphere, rect or disk light with its radiance, from its emitting area (`Light.area`)."""
    return dataclasses.replace(shape, **radiometric(shape.type, inputs, area=shape.area))


class _LightPrims:
    """`_Loader`'s light methods (state: see `_Loader.__init__`)."""

    def _light_inputs(self, prim) -> LightInputs:

        api = UsdLux.LightAPI(prim)
        t = self.time

        def get(attr, default):
            value = attr.Get(t) if attr else None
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
            raise StageError(self.file, "light inputs contain NaN or Inf", str(prim.GetPath()))
        return inputs

    def _light(self, prim):

        path = str(prim.GetPath())
        inputs = self._light_inputs(prim)
        xf = self._world(prim)
        position = xf[:3, 3].copy()
        axis = xf[:3, :3] @ np.array([0.0, 0.0, -1.0])
        normal = axis / np.linalg.norm(axis)
        t = self.time

        def size(attr, name: str) -> float:
            """A light's shape attribute: finite and >= 0, else a one-line error."""
            value = attr.Get(t)
            value = 0.0 if value is None else float(value)
            if not (math.isfinite(value) and value >= 0):
                raise StageError(self.file, f"light {name} {value} must be finite and >= 0", path)
            return value

        if prim.IsA(UsdLux.DistantLight):
            angle = size(UsdLux.DistantLight(prim).GetAngleAttr(), "angle")
            self.lights.append(Light(path, "distant", position=position, normal=normal,
                                     angle_deg=angle, **radiometric("distant", inputs,
                                                                    angle_deg=angle)))
        elif prim.IsA(UsdLux.SphereLight):
            light = UsdLux.SphereLight(prim)
            scale = float(np.cbrt(abs(np.linalg.det(xf[:3, :3]))))
            radius = size(light.GetRadiusAttr(), "radius") * scale
            if bool(light.GetTreatAsPointAttr().Get(t)) or radius <= 0:
                self.lights.append(Light(path, "point", position=position, radius=radius,
                                         **radiometric("point", inputs, radius=radius)))
            else:
                self.lights.append(_with_radiometry(
                    Light(path, "sphere", position=position, radius=radius), inputs))
        elif prim.IsA(UsdLux.RectLight):
            light = UsdLux.RectLight(prim)
            width = size(light.GetWidthAttr(), "width")
            height = size(light.GetHeightAttr(), "height")
            u, v = xf[:3, 0] * width / 2, xf[:3, 1] * height / 2
            rect = _with_radiometry(
                Light(path, "rect", position=position, normal=normal, axis_u=u, axis_v=v),
                inputs)
            self.lights.append(self._rect_texture(prim, path, rect))
        elif prim.IsA(UsdLux.DiskLight):
            radius = size(UsdLux.DiskLight(prim).GetRadiusAttr(), "radius")
            u, v = xf[:3, 0] * radius, xf[:3, 1] * radius
            disk = Light(path, "disk", position=position, normal=normal, axis_u=u, axis_v=v)
            disk = dataclasses.replace(disk, radius=float(np.sqrt(disk.area / np.pi)))  # world
            self.lights.append(_with_radiometry(disk, inputs))
        elif prim.IsA(UsdLux.DomeLight) or prim.IsA(UsdLux.DomeLight_1):
            self.lights.append(self._dome(prim, path, inputs, xf))
        else:
            self.warnings.append(f"{path}: light type {prim.GetTypeName()} not supported; ignored")

    def _rect_texture(self, prim, path: str, rect: Light) -> Light:
        """A RectLight with its ``inputs:texture:file`` (UsdLux: the texture modulates the
        emitted colour, st (0, 0) at the light's local (-width/2, -height/2), s along +X, t
        along +Y). The record keeps the texture divided by its mean and the radiance times that
        mean (`gipipe.scene.lights.Light`): backends that sample it get the texture exactly, those that
        cannot get the rectangle's mean radiance."""
        resolved = self._light_texture_file(prim, path, "RectLight")
        if resolved is None:
            return rect
        rgb = self._light_texture_rgb(resolved, path)
        mean = rgb.reshape(-1, 3).mean(axis=0)
        relative = np.divide(rgb, mean, out=np.zeros_like(rgb), where=mean > 0)
        return dataclasses.replace(rect, radiance=np.asarray(rect.radiance) * mean,
                                   texture=np.ascontiguousarray(relative, np.float32),
                                   texture_path=resolved)

    def _light_texture_file(self, prim, path: str, what: str) -> str | None:
        """The resolved ``inputs:texture:file`` of a light; None when unauthored or not found
        (then named in a warning: the constant colour is used)."""
        asset = prim.GetAttribute("inputs:texture:file").Get(self.time)
        if asset is None or not asset.path:
            return None
        if not asset.resolvedPath:
            self.warnings.append(f"{path}: {what} texture {asset.path} not found; the constant "
                                 f"colour is used")
            return None
        return asset.resolvedPath

    def _light_texture_rgb(self, resolved: str, path: str) -> np.ndarray:
        """(h, w, 3) float64 linear, >= 0, of a light's texture file (grey ones repeated)."""
        image = read_texture_file(resolved, "auto", self.file, path)
        rgb = image[..., :3] if image.shape[2] >= 3 else np.repeat(image[..., :1], 3, axis=2)
        return np.clip(np.asarray(rgb, np.float64), 0.0, None)

    def _dome(self, prim, path: str, inputs: LightInputs, xf: np.ndarray) -> Light:
        """A DomeLight (or DomeLight_1) and its lat-long texture (gipipe.scene.lights, module doc)."""
        frame = xf[:3, :3] / np.linalg.norm(xf[:3, :3], axis=0)   # rotation only
        pole = prim.GetAttribute("poleAxis").Get(self.time) if prim.IsA(UsdLux.DomeLight_1) \
            else None
        if pole == "Z" or (pole == "scene" and UsdGeom.GetStageUpAxis(prim.GetStage()) == "Z"):
            frame = frame @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])   # +Y onto +Z
        light = Light(path, "dome", frame=frame, **radiometric("dome", inputs))
        resolved = self._light_texture_file(prim, path, "dome")
        if resolved is None:
            return light
        asset = prim.GetAttribute("inputs:texture:file").Get(self.time)
        fmt = str(prim.GetAttribute("inputs:texture:format").Get(self.time) or "automatic")
        if fmt not in ("automatic", "latlong"):
            self.warnings.append(f"{path}: dome texture format {fmt!r} not supported (latlong "
                                 f"only); the constant colour is used")
            return light
        rgb = self._light_texture_rgb(resolved, path)
        h, w = rgb.shape[:2]
        if fmt == "automatic" and w != 2 * h:
            self.warnings.append(f"{path}: dome texture {asset.path} is {w}x{h}, not 2:1; read "
                                 f"as a lat-long map")
        return dataclasses.replace(light, texture=np.ascontiguousarray(rgb, np.float32),
                                   texture_path=resolved)
