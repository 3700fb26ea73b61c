"""``gipipe configure``: write gipipe's settings onto a stage's RenderSettings prim.

The settings gipipe reads (docs/scene-model.md) live on the RenderSettings prim, namespaced and
camelCase: ``uniform token[] gipipe:effects``, ``uniform float gipipe:ao:radius`` (stage units),
the standard ``rel camera`` and ``uniform int2 resolution``. This module authors them:

- with ``into``: in a *new* layer that sublayers the stage, the way USD pipelines layer opinions.
  The original file is not touched; the new layer copies the root layer's stage metadata
  (upAxis, metersPerUnit, defaultPrim, time codes), because stage metadata is read from the root
  layer only and would otherwise fall back to USD's defaults; or
- with ``in_place`` (and only then): the stage's root layer is edited and saved. An asset is
  never rewritten by default: one of the two must be asked for.

With ``frame``, a perspective camera that fits the visible geometry to the frame (a 3/4 view;
`frame_camera`) is defined at ``/GipipeFrame/Camera`` and becomes the render camera: what an
asset without a camera needs before it can be rendered.

Where it writes settings, the RenderSettings prim gets gipipe's applied API schema
(`gipipe.backends.schema.API_NAME`), so USD tools know the attributes' types, defaults and docs.

Every layer is written atomically (an in-memory layer exported to a temporary file, renamed onto
the target): a configure that fails leaves no file, or the previous one, behind.

When the stage has no RenderSettings prim, one is defined at ``/Render/Settings`` (UsdRender's
conventional scope) and recorded as the stage's ``renderSettingsPrimPath``.
"""
from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

from gipipe.backends.schema import apply as apply_schema
from gipipe.errors import GipipeError, StageError
from gipipe.io.atomic import atomic_path
from gipipe.scene import MAX_RESOLUTION, load_stage, open_stage, render_settings_prim
from gipipe.scene.effects import EFFECTS, parse_effects
from gipipe.scene.layers import preflight_layers

DEFAULT_SETTINGS_PATH = "/Render/Settings"
# Root-layer metadata a sublayering layer must carry over for the composed stage to mean the same.
_STAGE_METADATA = ("upAxis", "metersPerUnit", "defaultPrim", "startTimeCode", "endTimeCode",
                   "timeCodesPerSecond", "framesPerSecond", "renderSettingsPrimPath")


def _new_layer_over(stage_path: Path, into: Path):
    """An anonymous layer whose only sublayer is ``stage_path`` (absolute, so it composes
    before it has a file; `_save` makes it relative to ``into``), with its stage metadata."""
    from pxr import Sdf

    if into.resolve() == stage_path.resolve():
        raise GipipeError(f"--into {into}: must differ from the stage it sublayers")
    if into.suffix not in (".usda", ".usd", ".usdc"):
        raise GipipeError(f"--into {into}: expected a .usda, .usd or .usdc file name")
    source = Sdf.Layer.FindOrOpen(str(stage_path))
    layer = Sdf.Layer.CreateAnonymous(into.suffix)
    layer.subLayerPaths.append(str(stage_path.resolve()))
    for key in _STAGE_METADATA:
        if source.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, source.pseudoRoot.GetInfo(key))
    return layer


def _save(layer, target: Path, into: Path | None) -> None:
    """Write ``layer`` to ``target`` atomically (`gipipe.io.atomic`): a configure that fails
    anywhere leaves no file, or the previous one, behind. A layer already open in this process
    at ``target`` is reloaded so the next composition reads the new file."""
    from pxr import Sdf


    if into is not None:
        stage_path = Path(layer.subLayerPaths[0])
        rel = os.path.relpath(stage_path, target.resolve().parent)
        layer.subLayerPaths[0] = rel if os.sep == "/" else rel.replace(os.sep, "/")
    try:
        with atomic_path(target) as tmp:
            if not layer.Export(str(tmp)):
                raise GipipeError(f"{target}: cannot be written")
    except OSError as exc:
        raise GipipeError(f"{target}: cannot be written ({exc.strerror or exc})") from None
    opened = Sdf.Layer.Find(str(target))
    if opened is not None and opened is not layer:
        opened.Reload(force=True)


def _settings_prim(stage):
    """The RenderSettings prim gipipe reads (see `gipipe.scene`), defined when absent."""
    from pxr import Sdf, UsdRender


    rs = render_settings_prim(stage)
    if rs is not None:
        return rs
    scope = Sdf.Path(DEFAULT_SETTINGS_PATH).GetParentPath()
    if not stage.GetPrimAtPath(scope):
        stage.DefinePrim(scope, "Scope")
    rs = UsdRender.Settings.Define(stage, DEFAULT_SETTINGS_PATH)
    stage.SetMetadata("renderSettingsPrimPath", DEFAULT_SETTINGS_PATH)
    return rs


@dataclass(frozen=True)
class FramedCamera:
    """The camera `frame_camera` defined. eye, target: world units; up: the stage's up axis;
    fov_x_deg, fov_y_deg: full fields of view at ``resolution``; near, far: clipping range
    (world units); fill: (x, y) fractions of the image width and height the geometry spans."""

    path: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_x_deg: float
    fov_y_deg: float
    near: float
    far: float
    resolution: tuple[int, int]
    fill: tuple[float, float]

    def describe(self) -> str:
        """One line: what a user needs to judge (or re-author) the camera."""
        def vec(v):
            return "(" + ", ".join(f"{c:.4g}" for c in v) + ")"

        w, h = self.resolution
        return (f"camera {self.path}: eye {vec(self.eye)}, looking at {vec(self.target)}, "
                f"fov {self.fov_x_deg:.3g} x {self.fov_y_deg:.3g} deg at {w}x{h}, clipping "
                f"{self.near:.4g}..{self.far:.4g}; the geometry spans {self.fill[0]:.0%} of the "
                f"width and {self.fill[1]:.0%} of the height")


@dataclass(frozen=True)
class Configured:
    """What `configure` wrote: the layer (the stage, or ``into``) and the camera ``frame``
    defined (None without ``frame``)."""

    path: Path
    camera: FramedCamera | None = None


def configure_stage(stage_path: str | os.PathLike, **options) -> Path:
    """`configure`, returning only the layer that was written."""
    return configure(stage_path, **options).path


def configure(stage_path: str | os.PathLike, *, effects: list[str] | None = None,
              ao_radius: float | None = None, camera: str | None = None,
              resolution: tuple[int, int] | None = None,
              into: str | os.PathLike | None = None, in_place: bool = False,
              frame: bool = False) -> Configured:
    """Author gipipe's settings into ``into`` (a new layer over the stage) or, with
    ``in_place``, into the stage itself; exactly one of the two.

    effects: tokens from `gipipe.scene.effects.EFFECTS` (an empty list authors ``[]``: nothing);
    ao_radius: stage units, > 0; camera: path of a UsdGeom.Camera on the stage;
    resolution: (width, height) pixels; frame: define a camera framing the visible geometry
    (`frame_camera`) and make it the render camera. Nothing given: the RenderSettings prim is
    still ensured. The layer is written atomically: on any error no file is left behind.
    """
    from pxr import Sdf


    file = Path(stage_path)
    check_target(file, into, in_place)
    open_stage(file)  # one-line errors for a missing, unreadable or badly composed stage
    if effects is not None:
        requested = parse_effects(effects, str(file))
        effects = [e for e in EFFECTS if e in requested]
    if ao_radius is not None and not (math.isfinite(ao_radius) and ao_radius > 0):
        raise GipipeError(f"--ao-radius {ao_radius}: must be positive and finite (stage units)")
    if resolution is not None:
        w, h = resolution
        if not (1 <= w <= MAX_RESOLUTION and 1 <= h <= MAX_RESOLUTION):
            raise GipipeError(f"--resolution {w}x{h}: outside 1..{MAX_RESOLUTION} per side")

    if camera is not None and frame:
        raise GipipeError("--camera and --frame: give one (--frame writes its own camera)")
    held = []
    if into is not None:
        target = Path(into)
        layer = _new_layer_over(file, target)
        # The asset's layers as `load_stage` composes them (its .mtlx arcs translated), held
        # so that composing the new layer over them reuses them: usd-core alone cannot read a
        # .mtlx and printed its composition error. Only this new layer is ever saved.
        held = preflight_layers(file)
    else:
        # In place: the edits go to the stage's own layer in memory (its relative sublayers and
        # asset paths keep resolving), `_save` exports it over the file; a failure drops them.
        target = file
        layer = Sdf.Layer.FindOrOpen(str(file))
    try:
        framed = _author(layer, file, effects, ao_radius, camera, resolution, frame)
        _save(layer, target, None if into is None else Path(into))
        del held
    except BaseException:
        if into is None:
            layer.Reload(force=True)
        raise
    return Configured(target, framed)


def check_target(stage: Path, into, in_place: bool) -> None:
    """Exactly one of ``into`` and ``in_place``: an asset is rewritten only when asked to."""
    if into is not None and in_place:
        raise GipipeError(f"{stage}: give --into LAYER or --in-place, not both")
    if into is None and not in_place:
        raise GipipeError(f"{stage}: configure needs --into LAYER.usda (a new layer over the "
                          "stage, which stays untouched) or --in-place (rewrite the stage itself)")


def _author(layer, file: Path, effects, ao_radius, camera, resolution,
            frame: bool) -> FramedCamera | None:
    """Author the settings of `configure` (already validated) into ``layer``; the camera
    ``frame`` defined, or None."""
    from pxr import Gf, Sdf, Usd, UsdGeom

    stage = Usd.Stage.Open(layer)
    stage.SetEditTarget(Usd.EditTarget(layer))
    if camera is not None:
        prim = stage.GetPrimAtPath(camera) if Sdf.Path.IsValidPathString(camera) else None
        if not prim or not prim.IsA(UsdGeom.Camera):
            cams = sorted(str(p.GetPath()) for p in stage.Traverse() if p.IsA(UsdGeom.Camera))
            raise StageError(file, f"--camera {camera} is not a camera; cameras: "
                                   f"{', '.join(cams) or 'none'}")
    rs = _settings_prim(stage)
    prim = rs.GetPrim()
    apply_schema(prim)      # typed, documented attributes for USD tools (`gipipe.backends.schema`)
    if effects is not None:
        prim.CreateAttribute("gipipe:effects", Sdf.ValueTypeNames.TokenArray, custom=True,
                             variability=Sdf.VariabilityUniform).Set(effects)
    if ao_radius is not None:
        prim.CreateAttribute("gipipe:ao:radius", Sdf.ValueTypeNames.Float, custom=True,
                             variability=Sdf.VariabilityUniform).Set(float(ao_radius))
    if camera is not None:
        rs.CreateCameraRel().SetTargets([Sdf.Path(camera)])
    if resolution is not None:
        rs.CreateResolutionAttr().Set(Gf.Vec2i(int(resolution[0]), int(resolution[1])))
    if frame:
        framed = frame_camera(stage, file, resolution or tuple(rs.GetResolutionAttr().Get()
                                                               or (512, 512)))
        rs.CreateCameraRel().SetTargets([Sdf.Path(framed.path)])
        return framed
    return None


FRAME_CAMERA_PATH = "/GipipeFrame/Camera"
FRAME_DIRECTION = (1.0, 0.6, 1.0)   # a 3/4 view: from the front right, above (in up-axis terms)
FRAME_FOV_DEG = 40.0                # the narrower side's full field of view
# The geometry fits this fraction of the frame's tangent along its binding axis: a border of
# about 5 % on each side, so antialiasing and a later --resolution of another aspect keep it in.
FRAME_FILL = 0.9
FRAME_DEPTH_MARGIN = 1.1            # clipping range: [min depth / this, max depth x this]


def fit_to_frustum(points, forward, right, up, tan_x: float, tan_y: float):
    """The eye position from which a camera looking along ``forward`` (unit; ``right`` and
    ``up`` complete its frame) with half-angle tangents ``tan_x``, ``tan_y`` sees every point
    of ``points`` ((n, 3) world units), as close as it can: the tightest perspective fit.

    In the camera's frame a point (x, y, z) (z along ``forward``) is inside the frustum of an
    eye at (a, b, t) when |x - a| <= tan_x (z - t) and |y - b| <= tan_y (z - t). Along x that
    is a - tan_x t >= max(x - tan_x z) and a + tan_x t <= min(x + tan_x z): the farthest
    forward eye that holds both is t_x = (min(x + tan_x z) - max(x - tan_x z)) / (2 tan_x),
    a = their midpoint; likewise t_y, b along y. The eye takes t = min(t_x, t_y): the binding
    axis touches the geometry on both sides, the other is centred. Returns (eye (3,), depths
    (n,) of the points from it)."""
    import numpy as np

    basis = np.stack([right, up, forward])          # world -> camera-frame coordinates
    local = points @ basis.T
    x, y, z = local[:, 0], local[:, 1], local[:, 2]
    low_x, high_x = np.max(x - tan_x * z), np.min(x + tan_x * z)
    low_y, high_y = np.max(y - tan_y * z), np.min(y + tan_y * z)
    t = min((high_x - low_x) / (2 * tan_x), (high_y - low_y) / (2 * tan_y))
    eye_local = np.array([(low_x + high_x) / 2, (low_y + high_y) / 2, t])
    return eye_local @ basis, z - t


def frame_camera(stage, file: Path, resolution) -> FramedCamera:
    """Define a perspective camera at `FRAME_CAMERA_PATH` that fits the visible geometry
    (every triangle corner `gipipe.scene.load_stage` draws, instances included) to the frame:
    a 3/4 view from `FRAME_DIRECTION`, `FRAME_FOV_DEG` across the narrower side, the eye
    where the geometry spans `FRAME_FILL` of the binding side (`fit_to_frustum`), the
    clipping range from the geometry's depths (far / near <= 1e6). Returns the camera."""
    import numpy as np
    from pxr import Gf, Sdf, UsdGeom

    # The composed stage as it is now (with this layer's edits), through the loader: its
    # geometry is every instance's as the renderers draw it (invisible prims left out), and
    # bad geometry is refused with the usual one line.
    with _exported(stage) as composed:
        try:
            scene = load_stage(composed, require_camera=False)
        except StageError as exc:        # name the user's file, not the temporary one
            raise StageError(file, f"--frame: {exc.message}", exc.prim) from None
    points = scene.triangles().positions if scene.meshes else np.zeros((0, 3))
    if len(points) == 0 or not np.all(np.isfinite(points)):
        raise StageError(file, "--frame: the stage has no finite geometry to frame")
    bounds = np.stack([points.min(axis=0), points.max(axis=0)])
    centre = 0.5 * (bounds[0] + bounds[1])
    extent = max(float(np.linalg.norm(bounds[1] - bounds[0])), 1e-9)
    z_up = UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    x, up_amount, z = FRAME_DIRECTION
    direction = np.array([x, -z, up_amount] if z_up else [x, up_amount, z], np.float64)
    forward = -direction / np.linalg.norm(direction)
    world_up = np.array([0.0, 0.0, 1.0] if z_up else [0.0, 1.0, 0.0])
    right = np.cross(forward, world_up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    w, h = resolution
    tan_narrow = math.tan(math.radians(FRAME_FOV_DEG) / 2)
    tan_x, tan_y = (tan_narrow * w / h, tan_narrow) if w >= h else (tan_narrow,
                                                                    tan_narrow * h / w)
    eye, depths = fit_to_frustum(points, forward, right, up, FRAME_FILL * tan_x,
                                 FRAME_FILL * tan_y)
    if float(np.min(depths)) <= 1e-9 * extent:    # flat geometry seen edge-on, a single point
        eye = centre - forward * extent
        depths = (points - eye) @ forward
    local = (points - eye) @ np.stack([right, up]).T / depths[:, None]
    fill = tuple(float(v) for v in (np.ptp(local[:, 0]) / (2 * tan_x),
                                    np.ptp(local[:, 1]) / (2 * tan_y)))
    far = float(np.max(depths)) * FRAME_DEPTH_MARGIN
    near = max(float(np.min(depths)) / FRAME_DEPTH_MARGIN, far * 1e-6)
    target = eye + forward * float(np.mean(depths))
    focal = 50.0
    h_ap, v_ap = 2 * focal * tan_x, 2 * focal * tan_y
    path = Sdf.Path(FRAME_CAMERA_PATH)
    stage.DefinePrim(path.GetParentPath(), "Xform")
    cam = UsdGeom.Camera.Define(stage, path)
    cam.CreateFocalLengthAttr(focal)
    cam.CreateHorizontalApertureAttr(h_ap)
    cam.CreateVerticalApertureAttr(v_ap)
    cam.CreateClippingRangeAttr(Gf.Vec2f(near, far))
    look = Gf.Matrix4d().SetLookAt(Gf.Vec3d(*eye), Gf.Vec3d(*target),
                                   Gf.Vec3d(*world_up)).GetInverse()
    cam.MakeMatrixXform().Set(look)
    return FramedCamera(str(path), tuple(map(float, eye)), tuple(map(float, target)),
                        tuple(map(float, world_up)), math.degrees(2 * math.atan(tan_x)),
                        math.degrees(2 * math.atan(tan_y)), near, far, (int(w), int(h)), fill)


@contextlib.contextmanager
def _exported(stage):
    """The stage flattened into a temporary .usdc file (for the loader, which reads files)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="gipipe-frame-") as folder:
        path = Path(folder) / "stage.usdc"
        stage.Export(str(path))
        yield path
