"""Build gipipe's built-in USD stages (committed as .usda): ``python stages/build.py [OUTDIR]``.

Every stage authors upAxis, metersPerUnit and defaultPrim, a camera, and a RenderSettings prim
carrying gipipe's settings (``gipipe:effects``, ``gipipe:ao:radius``). Geometry is authored as
explicit meshes (not gprims) so every backend sees exactly the same triangles.

Stages:
    cornell_box      the Cornell box with the classic measured albedos and an emissive ceiling quad
    hallway          a long coloured corridor lit by sphere lights and a rect light
    window_interior  a room lit through a window by a sun (DistantLight) and sky (DomeLight)
    forest           many thin trunks and leaves over a ground plane (PointInstancer), sun + sky
    lone_plane       analytic: an unoccluded plane, AO = 1 everywhere
    wall_foot        analytic: floor at the foot of a tall wall, AO -> 0.5 at the foot
    parallel_planes  analytic: two parallel planes gap h, AO radius R = 2h, AO = (h/R)^2 = 0.25
    hallway_walk     a shot (16 frames): the camera walks down the hallway past a pillar
    moving_occluder  a shot (16 frames): a box slides along the foot of a wall, camera static
    two_rooms        leak: two closed rooms sharing a wall 1/20 of a probe spacing thick, one lit
    corridor_door    leak: a lit room and a dark corridor joined by a doorway (real light)
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, Vt

HERE = Path(__file__).resolve().parent

# Cornell box albedos as measured (linear RGB), and its light (Mitsuba's cornell_box radiance).
CORNELL_WHITE = (0.725, 0.71, 0.68)
CORNELL_RED = (0.63, 0.065, 0.05)
CORNELL_GREEN = (0.14, 0.45, 0.091)
CORNELL_LIGHT_RADIANCE = (18.387, 13.9873, 6.75357)
CORNELL_FOV_DEG = 39.3077  # full field of view, square image
PARALLEL_GAP = 1.0         # h
PARALLEL_RADIUS = 2.0      # R = 2h -> AO = 0.25
SHOT_FRAMES = 16           # the shots' length: enough consecutive pairs for flicker, fast tests
# The leak stages (two_rooms, corridor_door): a 4 x 3 unit floor plan, rooms 2.5 high, seen from
# straight above with the near plane cutting the ceiling away, so the rooms stay closed for
# every ray but the camera's. Their inner walls are LEAK_WALL thick: 1/20 of the spacing of the
# probes backend's default grid, which divides the static bounds' longest axis (the 4-unit plan
# plus the outer walls' overlap of one wall thickness each side) into PROBES_PER_AXIS cells:
# 4 / (20 * 8 - 2) = 0.0253 units in a 0.506-unit spacing, with the wall at x = 0 on a cell
# boundary, midway between two probe columns (the grid puts probes at cell centres). A probe
# grid's interpolation then carries the lit room's light into the dark one.
PROBES_PER_AXIS = 8        # the probes backend's default probes_per_axis
LEAK_WALL = 4.0 / (20 * PROBES_PER_AXIS - 2)
ROOM_HEIGHT = 2.5
LEAK_CUT = 0.05            # the near plane cuts the walls this far below the ceiling


# --------------------------------------------------------------------------------------------
# Authoring helpers
# --------------------------------------------------------------------------------------------

def new_stage(path: Path, *, up_axis: str = "Y", meters_per_unit: float = 1.0,
              root: str = "World") -> Usd.Stage:
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up_axis == "Y" else UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    world = UsdGeom.Xform.Define(stage, f"/{root}")
    stage.SetDefaultPrim(world.GetPrim())
    return stage


def material(stage: Usd.Stage, name: str, diffuse, emission=(0.0, 0.0, 0.0)) -> UsdShade.Material:
    """A diffuse UsdPreviewSurface (roughness 1, metallic 0), optionally emissive."""
    path = f"/{stage.GetDefaultPrim().GetName()}/Looks/{name}"
    mat = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/PreviewSurface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*diffuse))
    shader.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*emission))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return mat


def bind(prim: Usd.Prim, mat: UsdShade.Material) -> None:
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)


def mesh(stage: Usd.Stage, path: str, points, counts, indices, mat=None, *,
         uniform_normals=None, double_sided: bool = False) -> UsdGeom.Mesh:
    """A polygon mesh; flat shading via per-face (uniform) normals when given."""
    m = UsdGeom.Mesh.Define(stage, path)
    pts = np.asarray(points, dtype=np.float64)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in indices]))
    m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    m.CreateDoubleSidedAttr(double_sided)
    m.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*pts.min(axis=0)), Gf.Vec3f(*pts.max(axis=0))]))
    if uniform_normals is not None:
        pv = UsdGeom.PrimvarsAPI(m).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray,
                                                  UsdGeom.Tokens.uniform)
        pv.Set(Vt.Vec3fArray.FromNumpy(np.asarray(uniform_normals, np.float32)))
    if mat is not None:
        bind(m.GetPrim(), mat)
    return m


def quad(stage, path, corners, mat=None, **kw) -> UsdGeom.Mesh:
    """One quad from 4 corners in counter-clockwise order seen from its front."""
    c = np.asarray(corners, dtype=np.float64)
    n = np.cross(c[1] - c[0], c[2] - c[0])
    n /= np.linalg.norm(n)
    return mesh(stage, path, c, [4], [0, 1, 2, 3], mat, uniform_normals=[n], **kw)


def grid(stage, path, size: float, divisions: int, height: float = 0.0, mat=None,
         axis_up: str = "Y") -> UsdGeom.Mesh:
    """A square (size x size) facing +Y (or +Z), split into divisions^2 quads."""
    s = np.linspace(-size / 2, size / 2, divisions + 1)
    a, b = np.meshgrid(s, s, indexing="ij")
    if axis_up == "Y":
        pts = np.stack([a.ravel(), np.full(a.size, height), -b.ravel()], axis=1)
    else:
        pts = np.stack([a.ravel(), b.ravel(), np.full(a.size, height)], axis=1)
    n = divisions + 1
    i, j = np.meshgrid(np.arange(divisions), np.arange(divisions), indexing="ij")
    v0 = (i * n + j).ravel()
    idx = np.stack([v0, v0 + n, v0 + n + 1, v0 + 1], axis=1).ravel()
    normal = [0, 1, 0] if axis_up == "Y" else [0, 0, 1]
    return mesh(stage, path, pts, [4] * (divisions * divisions), idx, mat,
                uniform_normals=[normal] * (divisions * divisions))


def box(stage, path, centre, size, rot_y_deg: float = 0.0, mat=None) -> UsdGeom.Mesh:
    """An axis-aligned box (rotated about Y) with flat faces, outward normals."""
    hx, hy, hz = (0.5 * s for s in size)
    corners = np.array([[-hx, -hy, -hz], [hx, -hy, -hz], [hx, hy, -hz], [-hx, hy, -hz],
                        [-hx, -hy, hz], [hx, -hy, hz], [hx, hy, hz], [-hx, hy, hz]])
    t = math.radians(rot_y_deg)
    rot = np.array([[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]])
    corners = corners @ rot.T + np.asarray(centre)
    faces = [[4, 5, 6, 7], [1, 0, 3, 2], [5, 1, 2, 6], [0, 4, 7, 3], [7, 6, 2, 3], [0, 1, 5, 4]]
    normals = []
    for f in faces:
        p = corners[f]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        normals.append(n / np.linalg.norm(n))
    return mesh(stage, path, corners, [4] * 6, np.ravel(faces), mat, uniform_normals=normals)


def camera(stage, path, eye, target, up=(0, 1, 0), *, fov_deg: float = 45.0,
           aspect: float = 1.0, clip=(0.01, 1000.0), fov_axis: str = "vertical",
           keys=None) -> UsdGeom.Camera:
    """A perspective camera at ``eye`` looking at ``target``; fov is the full angle.
    keys: [(time code, eye, target), ...] authors a time-sampled transform (a camera path)."""
    cam = UsdGeom.Camera.Define(stage, path)
    focal = 50.0
    ap = 2 * focal * math.tan(math.radians(fov_deg) / 2)
    v_ap, h_ap = (ap, ap * aspect) if fov_axis == "vertical" else (ap / aspect, ap)
    cam.CreateFocalLengthAttr(focal)
    cam.CreateHorizontalApertureAttr(h_ap)
    cam.CreateVerticalApertureAttr(v_ap)
    cam.CreateClippingRangeAttr(Gf.Vec2f(*clip))
    op = cam.AddTransformOp()
    if keys is None:
        op.Set(look_at(eye, target, up))
    else:
        for time, key_eye, key_target in keys:
            op.Set(look_at(key_eye, key_target, up), Usd.TimeCode(time))
    return cam


def look_at(eye, target, up=(0, 1, 0)) -> Gf.Matrix4d:
    """The camera-to-world matrix of a camera at ``eye`` looking at ``target``."""
    return Gf.Matrix4d().SetLookAt(Gf.Vec3d(*eye), Gf.Vec3d(*target), Gf.Vec3d(*up)).GetInverse()


def shot_range(stage: Usd.Stage, frames: int) -> None:
    """Author the stage's time range: time codes 0 .. frames - 1 (one frame per time code)."""
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(frames - 1)


def render_settings(stage, cam: UsdGeom.Camera, resolution, *, effects=None,
                    ao_radius: float | None = None) -> UsdRender.Settings:
    root = stage.GetDefaultPrim().GetName()
    rs = UsdRender.Settings.Define(stage, f"/{root}/Render/Settings")
    rs.CreateCameraRel().SetTargets([cam.GetPath()])
    rs.CreateResolutionAttr(Gf.Vec2i(*resolution))
    prim = rs.GetPrim()
    if effects is not None:
        prim.CreateAttribute("gipipe:effects", Sdf.ValueTypeNames.TokenArray,
                             variability=Sdf.VariabilityUniform).Set(list(effects))
    if ao_radius is not None:
        prim.CreateAttribute("gipipe:ao:radius", Sdf.ValueTypeNames.Float,
                             variability=Sdf.VariabilityUniform).Set(float(ao_radius))
    stage.SetMetadata("renderSettingsPrimPath", str(rs.GetPath()))
    return rs


def place(xformable, translate=(0, 0, 0), rotate_xyz=(0, 0, 0)):
    x = UsdGeom.Xformable(xformable)
    x.AddTranslateOp().Set(Gf.Vec3d(*translate))
    if any(rotate_xyz):
        x.AddRotateXYZOp().Set(Gf.Vec3f(*rotate_xyz))
    return x


# --------------------------------------------------------------------------------------------
# The stages
# --------------------------------------------------------------------------------------------

def cornell_geometry(stage, g: str, white, red, green, light) -> None:
    """The Cornell box's walls, boxes and ceiling light (2 units wide) under the prim ``g``."""
    quad(stage, f"{g}/Floor", [(-1, -1, 1), (1, -1, 1), (1, -1, -1), (-1, -1, -1)], white)
    quad(stage, f"{g}/Ceiling", [(-1, 1, -1), (1, 1, -1), (1, 1, 1), (-1, 1, 1)], white)
    quad(stage, f"{g}/Back", [(-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1)], white)
    quad(stage, f"{g}/RedWall", [(-1, -1, 1), (-1, -1, -1), (-1, 1, -1), (-1, 1, 1)], red)
    quad(stage, f"{g}/GreenWall", [(1, -1, -1), (1, -1, 1), (1, 1, 1), (1, 1, -1)], green)
    box(stage, f"{g}/TallBox", (-0.33, -0.39, -0.28), (0.6, 1.22, 0.6), 18.0, white)
    box(stage, f"{g}/ShortBox", (0.335, -0.7, 0.38), (0.6, 0.6, 0.6), -17.0, white)
    quad(stage, f"{g}/Light", [(-0.23, 0.99, -0.19), (0.23, 0.99, -0.19), (0.23, 0.99, 0.19),
                               (-0.23, 0.99, 0.19)], light)


def build_cornell_box(path: Path, resolution=(256, 256)) -> None:
    stage = new_stage(path)
    white = material(stage, "White", CORNELL_WHITE)
    red = material(stage, "Red", CORNELL_RED)
    green = material(stage, "Green", CORNELL_GREEN)
    light = material(stage, "Light", (0.0, 0.0, 0.0), CORNELL_LIGHT_RADIANCE)
    g = "/World/Geometry"
    cornell_geometry(stage, g, white, red, green, light)
    cam = camera(stage, "/World/Camera", (0, 0, 3.9), (0, 0, 0), fov_deg=CORNELL_FOV_DEG,
                 clip=(0.1, 100.0))
    render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect", "emission"],
                    ao_radius=0.5)
    stage.GetRootLayer().Save()


def build_hallway(path: Path, resolution=(320, 240)) -> None:
    stage = new_stage(path)
    hallway_geometry_and_lights(stage)
    cam = camera(stage, "/World/Camera", (0.3, 1.4, 1.2), (0, 1.0, -6), fov_deg=55,
                 aspect=resolution[0] / resolution[1], clip=(0.05, 100.0))
    render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect"], ao_radius=0.5)
    stage.GetRootLayer().Save()


def hallway_geometry_and_lights(stage) -> None:
    """The hallway's corridor, pillars and lights (x in [-1, 1], y in [0, 3], z in [-12, 0])."""
    floor = material(stage, "Floor", (0.55, 0.5, 0.45))
    left = material(stage, "LeftWall", (0.7, 0.25, 0.2))
    right = material(stage, "RightWall", (0.2, 0.35, 0.7))
    ceil = material(stage, "Ceiling", (0.8, 0.8, 0.8))
    end = material(stage, "EndWall", (0.3, 0.65, 0.3))
    g = "/World/Geometry"
    w, h, length = 1.0, 1.5, 12.0  # half width, height, length along -Z
    quad(stage, f"{g}/Floor", [(-w, 0, 0), (w, 0, 0), (w, 0, -length), (-w, 0, -length)], floor)
    quad(stage, f"{g}/Ceiling", [(-w, 2 * h, -length), (w, 2 * h, -length), (w, 2 * h, 0),
                                 (-w, 2 * h, 0)], ceil)
    quad(stage, f"{g}/LeftWall", [(-w, 0, 0), (-w, 0, -length), (-w, 2 * h, -length),
                                  (-w, 2 * h, 0)], left)
    quad(stage, f"{g}/RightWall", [(w, 0, -length), (w, 0, 0), (w, 2 * h, 0),
                                   (w, 2 * h, -length)], right)
    quad(stage, f"{g}/EndWall", [(-w, 0, -length), (w, 0, -length), (w, 2 * h, -length),
                                 (-w, 2 * h, -length)], end)
    for i, z in enumerate((-2.0, -5.5, -9.0)):
        box(stage, f"{g}/Pillar{i}", ((-1) ** i * 0.6, 0.4, z), (0.3, 0.8, 0.3), 0.0, floor)
    for i, z in enumerate((-1.5, -6.0, -10.5)):
        s = UsdLux.SphereLight.Define(stage, f"/World/Lights/Bulb{i}")
        s.CreateRadiusAttr(0.08)
        s.CreateIntensityAttr(60.0)
        s.CreateColorAttr(Gf.Vec3f(1.0, 0.85, 0.7))
        place(s, (0, 2 * h - 0.2, z))
    r = UsdLux.RectLight.Define(stage, "/World/Lights/Panel")
    r.CreateWidthAttr(0.8)
    r.CreateHeightAttr(0.5)
    r.CreateIntensityAttr(8.0)
    place(r, (0, 2 * h - 0.01, -3.8), (-90, 0, 0))


def build_hallway_walk(path: Path, resolution=(48, 36), frames: int = SHOT_FRAMES) -> None:
    """A shot: the camera walks 1.6 units down the hallway past its first pillar, turning
    slightly, one time sample per frame (time codes 0 .. frames - 1). Sized for tests."""
    stage = new_stage(path)
    hallway_geometry_and_lights(stage)
    keys = []
    for frame in range(frames):
        s = frame / (frames - 1)
        keys.append((frame, (0.3 - 0.4 * s, 1.4, 1.2 - 1.6 * s),
                     (0.4 * s - 0.2, 1.0, -6.0)))
    cam = camera(stage, "/World/Camera", keys[0][1], keys[0][2], fov_deg=55,
                 aspect=resolution[0] / resolution[1], clip=(0.05, 100.0), keys=keys)
    render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect"], ao_radius=0.5)
    shot_range(stage, frames)
    stage.GetRootLayer().Save()


def build_moving_occluder(path: Path, resolution=(48, 36), frames: int = SHOT_FRAMES) -> None:
    """A shot: a box slides along the foot of a wall in front of a static camera, under a sun
    and a sky, so its contact occlusion and shadow move across the floor and the wall."""
    stage = new_stage(path)
    grey = material(stage, "Grey", (0.6, 0.6, 0.6))
    red = material(stage, "Red", (0.6, 0.2, 0.15))
    g = "/World/Geometry"
    grid(stage, f"{g}/Floor", 8.0, 4, 0.0, grey)
    quad(stage, f"{g}/Wall", [(-4, 0, -1), (4, 0, -1), (4, 3, -1), (-4, 3, -1)], grey)
    occluder = UsdGeom.Xform.Define(stage, f"{g}/Occluder")
    slide = occluder.AddTranslateOp()
    for frame in range(frames):
        slide.Set(Gf.Vec3d(-1.2 + 2.4 * frame / (frames - 1), 0, 0), Usd.TimeCode(frame))
    box(stage, f"{g}/Occluder/Box", (0, 0.3, -0.6), (0.6, 0.6, 0.6), 0.0, red)
    sun = UsdLux.DistantLight.Define(stage, "/World/Lights/Sun")
    sun.CreateIntensityAttr(3.0)
    sun.CreateNormalizeAttr(True)
    place(sun, (0, 0, 0), (-50, 30, 0))
    sky = UsdLux.DomeLight.Define(stage, "/World/Lights/Sky")
    sky.CreateIntensityAttr(0.5)
    cam = camera(stage, "/World/Camera", (0, 1.6, 2.6), (0, 0.4, -0.8), fov_deg=50,
                 aspect=resolution[0] / resolution[1], clip=(0.05, 100.0))
    render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect"], ao_radius=0.5)
    shot_range(stage, frames)
    stage.GetRootLayer().Save()


def build_window_interior(path: Path, resolution=(320, 240)) -> None:
    stage = new_stage(path)
    wall = material(stage, "Plaster", (0.75, 0.72, 0.68))
    floor = material(stage, "Wood", (0.45, 0.3, 0.18))
    sofa = material(stage, "Fabric", (0.25, 0.3, 0.55))
    g = "/World/Geometry"
    W, H, D = 4.0, 2.6, 5.0  # x in [-W/2, W/2], y in [0, H], z in [-D, 0]
    quad(stage, f"{g}/Floor", [(-W / 2, 0, 0), (W / 2, 0, 0), (W / 2, 0, -D), (-W / 2, 0, -D)],
         floor)
    quad(stage, f"{g}/Ceiling", [(-W / 2, H, -D), (W / 2, H, -D), (W / 2, H, 0), (-W / 2, H, 0)],
         wall)
    quad(stage, f"{g}/Back", [(-W / 2, 0, -D), (W / 2, 0, -D), (W / 2, H, -D), (-W / 2, H, -D)],
         wall)
    quad(stage, f"{g}/Front", [(W / 2, 0, 0), (-W / 2, 0, 0), (-W / 2, H, 0), (W / 2, H, 0)], wall)
    quad(stage, f"{g}/Right", [(W / 2, 0, -D), (W / 2, 0, 0), (W / 2, H, 0), (W / 2, H, -D)], wall)
    # Left wall (x = -W/2, facing +x) with a window z in [-3.5, -1.5], y in [0.9, 2.1].
    x = -W / 2
    z0, z1, y0, y1 = -3.5, -1.5, 0.9, 2.1
    pts = [(x, 0, 0), (x, 0, -D), (x, H, -D), (x, H, 0),            # outer corners 0-3
           (x, y0, z1), (x, y0, z0), (x, y1, z0), (x, y1, z1)]      # window corners 4-7
    faces = [[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    mesh(stage, f"{g}/LeftWall", pts, [4] * 4, np.ravel(faces), wall,
         uniform_normals=[(1, 0, 0)] * 4)
    box(stage, f"{g}/Sofa", (0.9, 0.35, -3.2), (0.9, 0.7, 2.0), 0.0, sofa)
    box(stage, f"{g}/Table", (-0.3, 0.25, -2.6), (0.8, 0.5, 0.8), 20.0, floor)
    sun = UsdLux.DistantLight.Define(stage, "/World/Lights/Sun")
    sun.CreateIntensityAttr(8.0)
    sun.CreateNormalizeAttr(True)          # intensity is the irradiance (docs/lights.md)
    sun.CreateAngleAttr(0.53)
    sun.CreateColorAttr(Gf.Vec3f(1.0, 0.95, 0.85))
    place(sun, (0, 0, 0), (-35, -70, 0))   # light travels down and towards +x through the window
    sky = UsdLux.DomeLight.Define(stage, "/World/Lights/Sky")
    sky.CreateIntensityAttr(0.6)
    sky.CreateColorAttr(Gf.Vec3f(0.6, 0.75, 1.0))
    cam = camera(stage, "/World/Camera", (1.6, 1.5, -0.3), (-1.0, 1.0, -3.0), fov_deg=60,
                 aspect=resolution[0] / resolution[1], clip=(0.05, 100.0))
    render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect"], ao_radius=0.5)
    stage.GetRootLayer().Save()


def build_forest(path: Path, resolution=(320, 240), trunks: int = 120, leaves: int = 600,
                 seed: int = 7) -> None:
    stage = new_stage(path)
    ground = material(stage, "Ground", (0.3, 0.25, 0.15))
    bark = material(stage, "Bark", (0.35, 0.25, 0.18))
    leaf = material(stage, "Leaf", (0.15, 0.4, 0.1))
    g = "/World/Geometry"
    grid(stage, f"{g}/Ground", 40.0, 8, 0.0, ground)
    rng = np.random.default_rng(seed)
    # Trunk prototype: an 8-sided open prism of radius 0.05, height 4 (thin occluders).
    sides, r, h = 8, 0.05, 4.0
    ang = np.arange(sides) * 2 * np.pi / sides
    ring = np.stack([r * np.cos(ang), np.zeros(sides), -r * np.sin(ang)], axis=1)
    pts = np.concatenate([ring, ring + [0, h, 0]])
    faces = [[i, (i + 1) % sides, sides + (i + 1) % sides, sides + i] for i in range(sides)]
    inst = UsdGeom.PointInstancer.Define(stage, f"{g}/Trunks")
    proto_root = f"{g}/Trunks/Prototypes"
    UsdGeom.Scope.Define(stage, proto_root)
    trunk = UsdGeom.Mesh.Define(stage, f"{proto_root}/Trunk")
    trunk.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    trunk.CreateFaceVertexCountsAttr(Vt.IntArray([4] * sides))
    trunk.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in np.ravel(faces)]))
    # A polygonal prism shaded smoothly: radial vertex normals (no subdivision surface).
    trunk.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    radial = np.concatenate([ring, ring]) / r
    trunk.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(radial.astype(np.float32)))
    trunk.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    trunk.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*pts.min(0)), Gf.Vec3f(*pts.max(0))]))
    bind(trunk.GetPrim(), bark)
    inst.CreatePrototypesRel().SetTargets([trunk.GetPath()])
    xz = rng.uniform(-12, 12, size=(trunks, 2))
    inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(
        np.stack([xz[:, 0], np.zeros(trunks), xz[:, 1] - 8], 1).astype(np.float32)))
    inst.CreateProtoIndicesAttr(Vt.IntArray([0] * trunks))
    inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(
        np.stack([np.ones(trunks), rng.uniform(0.7, 1.3, trunks), np.ones(trunks)],
                 1).astype(np.float32)))
    # Leaves: small double-sided quads scattered in the crowns.
    li = UsdGeom.PointInstancer.Define(stage, f"{g}/Leaves")
    UsdGeom.Scope.Define(stage, f"{g}/Leaves/Prototypes")
    s = 0.15
    leaf_mesh = mesh(stage, f"{g}/Leaves/Prototypes/Leaf",
                     [(-s, 0, -s), (s, 0, -s), (s, 0, s), (-s, 0, s)], [4], [0, 3, 2, 1], leaf,
                     uniform_normals=[(0, 1, 0)], double_sided=True)
    li.CreatePrototypesRel().SetTargets([leaf_mesh.GetPath()])
    owner = rng.integers(0, trunks, size=leaves)
    base = np.stack([xz[owner, 0], np.zeros(leaves), xz[owner, 1] - 8], 1)
    offset = rng.normal(0, 0.5, size=(leaves, 3)) + [0, 3.6, 0]
    li.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy((base + offset).astype(np.float32)))
    li.CreateProtoIndicesAttr(Vt.IntArray([0] * leaves))
    q = rng.normal(size=(leaves, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    li.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(float(a), float(b), float(c), float(d))
                                             for a, b, c, d in q]))
    sun = UsdLux.DistantLight.Define(stage, "/World/Lights/Sun")
    sun.CreateIntensityAttr(6.0)
    sun.CreateNormalizeAttr(True)
    sun.CreateColorAttr(Gf.Vec3f(1.0, 0.93, 0.8))
    place(sun, (0, 0, 0), (-50, 30, 0))
    sky = UsdLux.DomeLight.Define(stage, "/World/Lights/Sky")
    sky.CreateIntensityAttr(0.8)
    sky.CreateColorAttr(Gf.Vec3f(0.55, 0.7, 1.0))
    cam = camera(stage, "/World/Camera", (0, 1.7, 6), (0, 1.5, -8), fov_deg=55,
                 aspect=resolution[0] / resolution[1], clip=(0.05, 200.0))
    render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect"], ao_radius=1.0)
    stage.GetRootLayer().Save()


def build_lone_plane(path: Path, resolution=(128, 128)) -> None:
    """A plane and nothing else: AO is exactly 1 everywhere."""
    stage = new_stage(path)
    grey = material(stage, "Grey", (0.5, 0.5, 0.5))
    grid(stage, "/World/Geometry/Plane", 20.0, 4, 0.0, grey)
    cam = camera(stage, "/World/Camera", (0, 3, 3), (0, 0, 0), fov_deg=50, clip=(0.01, 100.0))
    render_settings(stage, cam, resolution, effects=["ao"], ao_radius=1.0)
    stage.GetRootLayer().Save()


def build_wall_foot(path: Path, resolution=(128, 128)) -> None:
    """A floor meeting a tall wall: AO falls to 0.5 at the foot (radius << wall size)."""
    stage = new_stage(path)
    grey = material(stage, "Grey", (0.5, 0.5, 0.5))
    grid(stage, "/World/Geometry/Floor", 40.0, 4, 0.0, grey)
    quad(stage, "/World/Geometry/Wall", [(-20, 0, 0), (20, 0, 0), (20, 40, 0), (-20, 40, 0)], grey)
    cam = camera(stage, "/World/Camera", (0, 2.0, 3.0), (0, 0, 0.5), fov_deg=50,
                 clip=(0.01, 100.0))
    render_settings(stage, cam, resolution, effects=["ao"], ao_radius=0.5)
    stage.GetRootLayer().Save()


def build_parallel_planes(path: Path, resolution=(128, 128)) -> None:
    """Two parallel planes a gap h apart; AO radius R = 2h gives AO = (h/R)^2 = 0.25 on both."""
    stage = new_stage(path)
    grey = material(stage, "Grey", (0.5, 0.5, 0.5))
    h = PARALLEL_GAP
    grid(stage, "/World/Geometry/Bottom", 200.0, 4, 0.0, grey)
    top = grid(stage, "/World/Geometry/Top", 200.0, 4, 0.0, grey)
    place(top, (0, h, 0), (180, 0, 0))     # faces down
    cam = camera(stage, "/World/Camera", (0, 0.8 * h, 0), (0, 0, -1.2 * h), fov_deg=60,
                 clip=(0.01, 1000.0))
    render_settings(stage, cam, resolution, effects=["ao"], ao_radius=PARALLEL_RADIUS)
    stage.GetRootLayer().Save()


def leak_shell(stage, g: str, walls, floor, x=(-2.0, 2.0), z=(-1.5, 1.5)) -> None:
    """A closed box of rooms under ``g``: floor, ceiling and four outer walls facing inward over
    the floor plan ``x`` by ``z`` (y in [0, ROOM_HEIGHT]). The outer walls overlap the floor and
    ceiling by one wall thickness, so no ray slips out through a seam."""
    (x0, x1), (z0, z1), h, e = x, z, ROOM_HEIGHT, LEAK_WALL
    quad(stage, f"{g}/Floor", [(x0, 0, z1), (x1, 0, z1), (x1, 0, z0), (x0, 0, z0)], floor)
    quad(stage, f"{g}/Ceiling", [(x0, h, z0), (x1, h, z0), (x1, h, z1), (x0, h, z1)], walls)
    quad(stage, f"{g}/Back", [(x0 - e, -e, z0), (x1 + e, -e, z0), (x1 + e, h + e, z0),
                              (x0 - e, h + e, z0)], walls)
    quad(stage, f"{g}/Front", [(x1 + e, -e, z1), (x0 - e, -e, z1), (x0 - e, h + e, z1),
                               (x1 + e, h + e, z1)], walls)
    quad(stage, f"{g}/Left", [(x0, -e, z1 + e), (x0, -e, z0 - e), (x0, h + e, z0 - e),
                              (x0, h + e, z1 + e)], walls)
    quad(stage, f"{g}/Right", [(x1, -e, z0 - e), (x1, -e, z1 + e), (x1, h + e, z1 + e),
                               (x1, h + e, z0 - e)], walls)


def ceiling_light(stage, path: str, x: float, z: float) -> None:
    """A 0.8 x 0.8 rect light just under the ceiling, facing down (above the cut: unseen)."""
    light = UsdLux.RectLight.Define(stage, path)
    light.CreateWidthAttr(0.8)
    light.CreateHeightAttr(0.8)
    light.CreateIntensityAttr(12.0)
    light.CreateColorAttr(Gf.Vec3f(1.0, 0.9, 0.75))
    place(light, (x, ROOM_HEIGHT - 0.01, z), (-90, 0, 0))


def leak_camera(stage, resolution) -> UsdGeom.Camera:
    """Straight down onto the 4 x 3 floor plan from 12 units up: the frame spans 3.9 x 2.9
    units of floor (nothing outside the rooms is seen), and the near plane (LEAK_CUT under the
    ceiling) cuts the ceiling away. From this high a wall hides little of the floor behind it
    (a 2.5-unit wall 0.5 units off the axis hides 0.13 units)."""
    height = 12.0
    fov = 2 * math.degrees(math.atan(1.45 / height))
    return camera(stage, "/World/Camera", (0, height, 0), (0, 0, 0), up=(0, 0, -1), fov_deg=fov,
                  aspect=resolution[0] / resolution[1],
                  clip=(height - ROOM_HEIGHT + LEAK_CUT, 100.0))


def build_two_rooms(path: Path, resolution=(64, 48)) -> None:
    """Two closed rooms (x in [-2, 0] and [0, 2]) sharing a wall LEAK_WALL thick at x = 0; a
    ceiling light in the left room only. No path reaches the right room: its indirect (and
    direct) light is exactly 0, so whatever a backend puts there is leak."""
    stage = new_stage(path)
    walls = material(stage, "Plaster", (0.7, 0.7, 0.7))
    floor = material(stage, "Floor", (0.5, 0.45, 0.4))
    g = "/World/Geometry"
    leak_shell(stage, g, walls, floor)
    e = LEAK_WALL
    box(stage, f"{g}/SharedWall", (0, ROOM_HEIGHT / 2, 0), (e, ROOM_HEIGHT + 2 * e, 3.0 + 2 * e),
        0.0, walls)
    ceiling_light(stage, "/World/Lights/Panel", -1.0, 0.0)
    cam = leak_camera(stage, resolution)
    render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect"], ao_radius=0.5)
    stage.GetRootLayer().Save()


def build_corridor_door(path: Path, resolution=(64, 48)) -> None:
    """A lit room (x in [-0.75, 2], z in [-1.5, 0.5]) wrapped by an L-shaped corridor: one arm along
    its front (z in [0.5, 1.5]), entered by a doorway (x in [1.3, 1.7], 1.6 units high) at its
    right end, the other up its left side (x in [-2, -0.75]). Both walls are LEAK_WALL thick; a
    ceiling light in the room only. The light through the doorway is real and fades down the
    front arm; the side arm, around the corner, only receives what has bounced past it, so it is
    dark behind a thin wall from the lit room. That wall (x = -0.75) lies 0.009 units from a
    column of the probes backend's default grid (x = -0.759): its probes sit in the wall."""
    stage = new_stage(path)
    walls = material(stage, "Plaster", (0.7, 0.7, 0.7))
    floor = material(stage, "Floor", (0.5, 0.45, 0.4))
    g = "/World/Geometry"
    leak_shell(stage, g, walls, floor)
    e, h = LEAK_WALL, ROOM_HEIGHT
    front_z, side_x = 0.5, -0.75
    door_x, door_h = (1.3, 1.7), 1.6
    # The front wall (z = front_z) from the side wall to the right outer wall, with the doorway.
    left = door_x[0] - (side_x - e / 2)
    box(stage, f"{g}/FrontWallLeft", (side_x - e / 2 + left / 2, h / 2, front_z),
        (left, h + 2 * e, e), 0.0, walls)
    right = 2.0 + e - door_x[1]
    box(stage, f"{g}/FrontWallRight", (door_x[1] + right / 2, h / 2, front_z),
        (right, h + 2 * e, e), 0.0, walls)
    lintel = h + e - door_h
    box(stage, f"{g}/Lintel", (sum(door_x) / 2, door_h + lintel / 2, front_z),
        (door_x[1] - door_x[0], lintel, e), 0.0, walls)
    # The side wall (x = side_x) from the back outer wall to the front wall.
    length = front_z + e / 2 - (-1.5 - e)
    box(stage, f"{g}/SideWall", (side_x, h / 2, -1.5 - e + length / 2), (e, h + 2 * e, length),
        0.0, walls)
    ceiling_light(stage, "/World/Lights/Panel", 0.5, -0.5)
    cam = leak_camera(stage, resolution)
    render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect"], ao_radius=0.5)
    stage.GetRootLayer().Save()


BUILDERS = {
    "cornell_box": build_cornell_box,
    "hallway": build_hallway,
    "window_interior": build_window_interior,
    "forest": build_forest,
    "lone_plane": build_lone_plane,
    "wall_foot": build_wall_foot,
    "parallel_planes": build_parallel_planes,
    "hallway_walk": build_hallway_walk,
    "moving_occluder": build_moving_occluder,
    "two_rooms": build_two_rooms,
    "corridor_door": build_corridor_door,
}


def build_all(outdir: Path = HERE, builders: dict | None = None) -> list[Path]:
    """Write ``builders`` (default: the built-in stages) as ``outdir/<name>.usda``, afresh."""
    outdir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, builder in (BUILDERS if builders is None else builders).items():
        path = outdir / f"{name}.usda"
        if path.exists():
            path.unlink()
        builder(path)
        written.append(path)
    return written


if __name__ == "__main__":
    outdir = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE
    for p in build_all(outdir):
        print(p)
    from hard_cases import build_hard_cases  # stages/hard/: the hard-case suite
    for p in build_hard_cases(outdir / "hard"):
        print(p)
