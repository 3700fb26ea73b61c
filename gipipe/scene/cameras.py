"""The camera a stage is rendered from: which one (flag, RenderSettings, the only one) and its
`Camera` record."""
from __future__ import annotations

import logging
import math
from pathlib import Path

from pxr import UsdGeom

from gipipe.scene.camera import Camera, aperture_window, camera_frame, conform_window
from gipipe.errors import StageError
from gipipe.scene.geometry import check_transform, gf_matrix


def choose_camera(stage, cameras: list, rs, camera: str | None, file: Path):
    """The camera prim to render from: ``camera`` (the --camera flag) when given, else the
    RenderSettings prim ``rs``'s camera, else the stage's only camera (``cameras``: every
    UsdGeom.Camera the traversal met); anything else is a one-line `StageError`."""

    names = sorted(str(p.GetPath()) for p in cameras)
    if camera:
        prim = stage.GetPrimAtPath(camera)
        if not prim or not prim.IsA(UsdGeom.Camera):
            raise StageError(file, f"--camera {camera} is not a camera; cameras: "
                                   f"{', '.join(names) or 'none'}")
        return prim
    if rs is not None:
        targets = rs.GetCameraRel().GetTargets()
        if targets:
            prim = stage.GetPrimAtPath(targets[0])
            if not prim or not prim.IsA(UsdGeom.Camera):
                raise StageError(file, f"RenderSettings camera {targets[0]} is not a camera",
                                 str(rs.GetPath()))
            return prim
    if len(cameras) == 1:
        return cameras[0]
    if not cameras:
        raise StageError(file, "no usable camera: the stage has no UsdGeom.Camera "
                               "(add one, or author a RenderSettings camera)")
    raise StageError(file, f"several cameras and none chosen; pass --camera with one of: "
                           f"{', '.join(names)}")


_log = logging.getLogger("gipipe")


def make_camera(prim, time, resolution, policy: str, file: Path, warnings: list[str]) -> Camera:
    """The `Camera` record of a UsdGeom.Camera prim at ``time`` (a Usd.TimeCode), its window
    conformed to ``resolution`` (w, h) by ``policy``; what of its transform is not rendered is
    appended to ``warnings``. Bad parameters are a one-line `StageError`."""

    path = str(prim.GetPath())
    gf = UsdGeom.Camera(prim).GetCamera(time)
    to_world = gf_matrix(gf.transform)
    check_transform(to_world, file, path)
    projection = "orthographic" if gf.projection == gf.Orthographic else "perspective"
    values = [gf.focalLength, gf.horizontalAperture, gf.verticalAperture,
              gf.horizontalApertureOffset, gf.verticalApertureOffset]
    if not all(math.isfinite(v) for v in values):
        raise StageError(file, "camera parameters contain NaN or Inf", path)
    if gf.horizontalAperture <= 0 or gf.verticalAperture <= 0 or (
            projection == "perspective" and gf.focalLength <= 0):
        raise StageError(file, "camera focal length and apertures must be positive", path)
    near, far = gf.clippingRange.min, gf.clippingRange.max
    if not (math.isfinite(near) and math.isfinite(far)) or near <= 0 or far <= near:
        if projection == "perspective" or not (math.isfinite(near) and far > near):
            raise StageError(file, f"invalid clipping range [{near}, {far}]", path)
    window = aperture_window(projection, gf.focalLength, gf.horizontalAperture,
                             gf.verticalAperture, gf.horizontalApertureOffset,
                             gf.verticalApertureOffset)
    window = conform_window(window, resolution, policy)
    # The clipping range and window are in world units whatever scale the transform carries
    # (usd-core's GfFrustum); `camera_frame` says what else of the matrix is not rendered.
    dropped = camera_frame(to_world)[1]
    if dropped:
        warnings.append(f"{path}: {dropped}")
        _log.warning("%s:%s: %s", file, path, dropped)
    return Camera(path, projection, to_world, window, float(near), float(far),
                  (int(resolution[0]), int(resolution[1])), float(gf.focalLength))
