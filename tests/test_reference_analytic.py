"""The reference against answers known in closed form (real Mitsuba renders, small images).

AO (1 = unoccluded, cosine-weighted, rays of length R):
    lone plane                      1 everywhere (exactly: every sample escapes)
    floor at distance x from a wall 1 - (acos c - c sqrt(1 - c^2)) / pi,  c = min(x / R, 1)
                                    (a cosine-weighted direction projects to a uniform point on
                                    the unit disk; it hits the wall within R iff its component
                                    towards the wall is >= x / R): 0.5 at the foot
    parallel planes, gap h          (h / R)^2 away from the edges (0.25 for R = 2h)
Each is judged on the mean over the pixels that see the case, within 3 standard errors taken
from the reference's own variance layer (sqrt(sum var) / n). Expected values per pixel are
averaged over 8x8 sub-pixel rays (the reference's box filter) from `gipipe.scene.camera.Camera`.

Radiance: a closed box of albedo rho emitting Le everywhere gives Le / (1 - rho) (within 1%;
8 bounces truncate rho^10 = 0.1% at rho = 0.5); a DistantLight on a Lambertian plane gives
rho / pi * E * cos(theta) with E from docs/lights.md (within 0.5%; no noise: a delta light).
"""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401
from gipipe.render import render_scene
from gipipe.scene import load_stage

ROOT = Path(__file__).resolve().parents[1]
STAGES = ROOT / "stages"

pytest.importorskip("mitsuba")


def _build_module():
    spec = importlib.util.spec_from_file_location("gipipe_stage_build", STAGES / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


build = _build_module()


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("GIPIPE_CACHE", str(tmp_path / "cache"))


def _render(scene, **settings):
    return render_scene(scene, "reference", **settings)


def _subpixel_rays(camera, k: int = 8):
    """World rays (o, d) through k x k sub-pixel points of every pixel: (h, w, k*k, 3) each."""
    left, right, bottom, top = camera.window
    w, h = camera.resolution
    sub = (np.arange(k) + 0.5) / k
    xs = left + (np.arange(w)[:, None] + sub[None, :]).ravel() / w * (right - left)
    ys = top - (np.arange(h)[:, None] + sub[None, :]).ravel() / h * (top - bottom)
    gx, gy = np.meshgrid(xs, ys)                      # (h k, w k)
    d_view = np.stack([gx, gy, -np.ones_like(gx)], axis=-1)
    m = camera.camera_to_world
    d = d_view @ m[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d = d.reshape(h, k, w, k, 3).transpose(0, 2, 1, 3, 4).reshape(h, w, k * k, 3)
    return np.broadcast_to(m[:3, 3], d.shape), d


def _wall_ao(x, radius):
    c = np.clip(x / radius, 0.0, 1.0)
    return 1.0 - (np.arccos(c) - c * np.sqrt(1.0 - c * c)) / np.pi


def _judge(ao, var, expected, mask, what):
    """Mean of ``ao`` over ``mask`` equals the mean of ``expected`` within 3 standard errors."""
    n = int(mask.sum())
    assert n >= 50, f"{what}: only {n} pixels see the case"
    measured = float(ao[mask].mean())
    target = float(expected[mask].mean())
    stderr = math.sqrt(float(var[mask].sum())) / n
    assert stderr > 0 or measured == target
    assert abs(measured - target) <= 3 * stderr + 1e-7, (
        f"{what}: AO {measured:.5f} vs {target:.5f} (3 SE = {3 * stderr:.5f}, {n} pixels)")
    return measured, target, stderr


# --------------------------------------------------------------------------------------------
# AO on the built-in analytic stages
# --------------------------------------------------------------------------------------------

def test_lone_plane_ao_is_exactly_one():
    scene = load_stage(STAGES / "lone_plane.usda", resolution=(32, 32))
    result = _render(scene, spp=32)
    ao = result.aovs["ao"]
    assert np.all(ao.data == 1.0) and np.all(ao.variance == 0.0)
    assert result.metadata["relative_standard_error"]["ao"] == 0.0


def test_wall_foot_ao_falls_to_one_half():
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(48, 48))
    radius = scene.ao_radius
    result = _render(scene, spp=192)
    o, d = _subpixel_rays(scene.camera)
    # Floor y = 0 in front of the wall (z >= 0); wall z = 0 above the floor (y >= 0).
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[..., 1] < 0, -o[..., 1] / d[..., 1], np.inf)
        t_wall = np.where(d[..., 2] < 0, -o[..., 2] / d[..., 2], np.inf)
    z_floor = o[..., 2] + t_floor * d[..., 2]
    y_wall = o[..., 1] + t_wall * d[..., 1]
    t_floor = np.where(z_floor >= 0, t_floor, np.inf)
    t_wall = np.where(y_wall >= 0, t_wall, np.inf)
    distance = np.where(t_floor < t_wall, z_floor, y_wall)  # to the foot line, along the surface
    assert np.all(np.isfinite(np.minimum(t_floor, t_wall)))
    expected = _wall_ao(distance, radius).mean(axis=-1)
    near_foot = expected < 0.8
    assert expected[near_foot].min() < 0.55     # the image really reaches the foot
    ao, var = result.aovs["ao"].data, result.aovs["ao"].variance
    _judge(ao, var, expected, near_foot, "wall foot, near the foot")
    _judge(ao, var, expected, expected >= 0.8, "wall foot, away from the foot")


def test_parallel_planes_ao_is_h_over_r_squared():
    scene = load_stage(STAGES / "parallel_planes.usda", resolution=(48, 48))
    h, radius = build.PARALLEL_GAP, scene.ao_radius
    result = _render(scene, spp=192)
    o, d = _subpixel_rays(scene.camera)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[..., 1] < 0, -o[..., 1] / d[..., 1], (h - o[..., 1]) / d[..., 1])
    p = o + t[..., None] * d
    margin = 100.0 - np.sqrt(radius ** 2 - h ** 2) - 0.5   # the planes span [-100, 100]^2
    inside = np.all((np.abs(p[..., 0]) < margin) & (np.abs(p[..., 2]) < margin), axis=-1)
    expected = np.full(inside.shape, (h / radius) ** 2)
    ao, var = result.aovs["ao"].data, result.aovs["ao"].variance
    _judge(ao, var, expected, inside, "parallel planes")


# --------------------------------------------------------------------------------------------
# Near-field AO in a scene 4.4e6 across (stages/hard/depth_range.usda), against a numpy ray cast
# --------------------------------------------------------------------------------------------

def _ray_cast(o, d, triangles, tmax):
    """Nearest hit of rays (o, d) (n, 3) float64 against triangles (T, 3, 3) within ``tmax``
    (Moller-Trumbore, both faces): (t (n,) inf where none, triangle index (n,) -1 where none)."""
    v0 = triangles[:, 0]
    e1, e2 = triangles[:, 1] - v0, triangles[:, 2] - v0
    t_best = np.full(len(o), np.inf)
    index = np.full(len(o), -1)
    for k in range(len(triangles)):
        p = np.cross(d, e2[k])
        det = p @ e1[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = o - v0[k]
            u = np.einsum("ij,ij->i", s, p) * inv
            q = np.cross(s, e1[k])
            v = np.einsum("ij,ij->i", d, q) * inv
            t = (q @ e2[k]) * inv
        hit = (np.abs(det) > 1e-300) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9) \
            & (t < np.minimum(t_best, tmax))
        t_best = np.where(hit, t, t_best)
        index = np.where(hit, k, index)
    return t_best, index


def _cosine_directions(normal, count, rng):
    """(count, 3) cosine-weighted unit directions about the unit ``normal`` (3,)."""
    r, phi = np.sqrt(rng.random(count)), 2 * np.pi * rng.random(count)
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - r * r)], axis=-1)
    a = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    t = np.cross(normal, a)
    t /= np.linalg.norm(t)
    return local @ np.stack([t, np.cross(normal, t), normal])


def test_depth_range_near_field_ao_matches_a_numpy_ray_cast():
    """stages/hard/depth_range.usda: a 0.5-unit box 2 units from the camera, a 1e6-unit box 3e6
    away, AO radius 0.5. The near box's front face and the floor around it against an
    independent float64 ray cast (numpy): camera rays through 4 x 4 sub-pixel points of every
    pixel find the surface, 48 cosine rays of length R from each point the occlusion.

    Measured (64 x 64 x 256): with the Mitsuba frame on the bounds centre and diagonal (4.4e6)
    the robust offset's absolute term was ~4 world units and the reference read 1.0000 on the
    front face (ray cast 0.7939, 3 SE 0.0025: the test fails); the camera-relative frame of
    gipipe/backends/mitsuba/translate.py reads front face 0.7931 +- 0.0013 (ray cast 0.7939 +-
    0.0008, 315 pixels), its foot 0.5847 +- 0.0049 (0.5742 +- 0.0029, 39 pixels), the floor
    around the box 0.8867 +- 0.0014 (0.8854 +- 0.0009, 173 pixels).
    Tolerance: 3 standard errors of the difference (the reference's variance layer and the
    ray cast's binomial error) plus 1e-3 for bias. Bias sources, all far below it: the offset
    lifts ray origins by 2^-20 R (AO changes by < 1 per world unit of height: < 1e-6), float32
    vertices 2 units from the eye (~2e-7 units), and the 4 x 4 quadrature of each pixel against
    the reference's random pixel samples (masks are eroded by a pixel, so every pixel lies
    wholly on its surface; AO is smooth across a pixel, ~0.004 per pixel at the foot, so the
    midpoint rule's error is second order, < 1e-4)."""
    scene = load_stage(STAGES / "hard" / "depth_range.usda")
    radius = scene.ao_radius
    assert radius == 0.5
    result = _render(scene, spp=256)
    ao, var = result.aovs["ao"].data, result.aovs["ao"].variance
    tri = scene.triangles()
    triangles = np.asarray(tri.positions, np.float64).reshape(-1, 3, 3)
    names = [scene.meshes[m].path.rsplit("/", 1)[-1] for m in tri.mesh]
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    o, d = _subpixel_rays(scene.camera, k=4)
    h, w, k2, _ = d.shape
    t, index = _ray_cast(o.reshape(-1, 3), d.reshape(-1, 3), triangles, np.inf)
    seen = index >= 0                    # the rest see the sky
    hit = o.reshape(-1, 3) + np.where(seen, t, 0.0)[:, None] * d.reshape(-1, 3)
    front_tri = np.array([n == "Near" for n in names]) & (normals @ [0.5, 0, 0.8660254] > 0.999)
    floor_tri = np.array([n == "NearFloor" for n in names])
    box_xz = np.array([0.0, -2.2])       # the near box's centre; its half-diagonal is 0.354
    around = np.linalg.norm(hit[:, [0, 2]] - box_xz, axis=-1) < 0.354 + radius
    height = hit[:, 1] + 0.65

    def pixels(sample_mask):
        return _erode(sample_mask.reshape(h, w, k2).all(axis=-1))

    on_front, on_floor = seen & front_tri[index], seen & floor_tri[index]
    regions = {"front face": pixels(on_front),
               "front face foot (height < 0.12)": pixels(on_front & (height < 0.12)),
               "floor around the box": pixels(on_floor & around)}
    rng = np.random.default_rng(7)
    rays = 48
    for what, mask in regions.items():
        n = int(mask.sum())
        assert n >= 30, (what, n)
        samples = np.flatnonzero(np.repeat(mask.reshape(-1), k2))
        normal = normals[index[samples]]
        facing = np.einsum("ij,ij->i", normal, -d.reshape(-1, 3)[samples])
        normal = normal * np.sign(facing)[:, None]           # the side the camera sees
        dirs = np.concatenate([_cosine_directions(nn, rays, rng) for nn in normal])
        origin = np.repeat(hit[samples] + 1e-9 * normal, rays, axis=0)
        _, blocker = _ray_cast(origin, dirs, triangles, radius)
        expected = float((blocker < 0).mean())
        cast_se = math.sqrt(expected * (1 - expected) / len(blocker))
        measured = float(ao[mask].mean())
        ref_se = math.sqrt(float(var[mask].sum())) / n
        tolerance = 3 * math.hypot(ref_se, cast_se) + 1e-3
        assert abs(measured - expected) <= tolerance, (
            f"{what}: reference AO {measured:.4f} vs ray cast {expected:.4f} "
            f"(3 SE = {3 * math.hypot(ref_se, cast_se):.4f}, {n} pixels)")
        assert expected < 0.97, (what, expected)        # the region really is occluded


def _erode(mask):
    """``mask`` eroded by one pixel (4-neighbourhood; the border counts as outside)."""
    padded = np.pad(mask, 1, constant_values=False)
    return (padded[1:-1, 1:-1] & padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2]
            & padded[1:-1, 2:])


# --------------------------------------------------------------------------------------------
# The scale / offset grid, rotated geometry
# --------------------------------------------------------------------------------------------

PLANE_SIZE = 20.0    # h = 1: the cameras below only see points > 8h from the edges


def _planes_stage(path: Path, scale: float, offset: np.ndarray, rotation: np.ndarray,
                  look_up: bool):
    """Parallel planes gap 1, R = 2, under one similarity transform p' = s R p + o (float64)."""
    from pxr import Gf, UsdGeom

    stage = build.new_stage(path)
    grey = build.material(stage, "Grey", (0.5, 0.5, 0.5))
    frame = UsdGeom.Xform.Define(stage, "/World/Frame")
    m = np.eye(4)
    m[:3, :3] = scale * rotation
    m[:3, 3] = offset
    frame.AddTransformOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Matrix4d(m.T.tolist()))
    build.grid(stage, "/World/Frame/Bottom", PLANE_SIZE, 2, 0.0, grey)
    top = build.grid(stage, "/World/Frame/Top", PLANE_SIZE, 2, 0.0, grey)
    build.place(top, (0, 1, 0), (180, 0, 0))
    target = (0.3, 1.0, -0.45) if look_up else (0.3, 0.0, -0.45)
    # The clipping range is in world units (GfCamera: the parent's scale does not scale it).
    cam = build.camera(stage, "/World/Frame/Camera", (0.0, 0.5, 0.0), target, fov_deg=40,
                       clip=(0.01 * scale, 100.0 * scale))
    build.render_settings(stage, cam, (24, 24), effects=["ao"], ao_radius=2.0 * scale)
    stage.GetRootLayer().Save()
    return path


def _random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


GRID = [(s, far) for s in (1e-4, 1e-2, 1.0, 1e2, 1e4) for far in (False, True)]


@pytest.mark.parametrize("scale, far", GRID, ids=[f"s{s:g}-{'far' if f else 'origin'}"
                                                  for s, f in GRID])
def test_parallel_planes_on_the_scale_and_offset_grid(tmp_path, scale, far):
    index = GRID.index((scale, far))
    rotation = _random_rotation(index)
    direction = np.random.default_rng(100 + index).normal(size=3)
    offset = (1e5 * PLANE_SIZE * scale * direction / np.linalg.norm(direction)) if far \
        else np.zeros(3)
    path = _planes_stage(tmp_path / "planes.usda", scale, offset, rotation, look_up=index % 2 == 1)
    scene = load_stage(path)
    assert scene.ao_radius == pytest.approx(2.0 * scale, rel=1e-6)
    result = _render(scene, spp=128)
    ao, var = result.aovs["ao"].data, result.aovs["ao"].variance
    everywhere = np.ones(ao.shape, bool)
    _judge(ao, var, np.full(ao.shape, 0.25), everywhere,
           f"planes at scale {scale:g}, offset {np.linalg.norm(offset):.3g}")


# --------------------------------------------------------------------------------------------
# Radiance
# --------------------------------------------------------------------------------------------

def test_white_furnace_gives_le_over_one_minus_rho(tmp_path):
    """Camera inside a closed box (faces wound inwards) that emits Le and reflects rho."""
    le, rho = np.array([0.5, 1.0, 2.0]), 0.5
    stage = build.new_stage(tmp_path / "furnace.usda")
    mat = build.material(stage, "Furnace", (rho, rho, rho), tuple(le))
    c = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                  [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], float)
    outward = [[4, 5, 6, 7], [1, 0, 3, 2], [5, 1, 2, 6], [0, 4, 7, 3], [7, 6, 2, 3], [0, 1, 5, 4]]
    inward = [f[::-1] for f in outward]
    build.mesh(stage, "/World/Box", c, [4] * 6, np.ravel(inward), mat)
    cam = build.camera(stage, "/World/Camera", (0.1, -0.2, 0.3), (0.7, 0.4, -1.0), fov_deg=90,
                       clip=(0.01, 10.0))
    build.render_settings(stage, cam, (16, 16))
    stage.GetRootLayer().Save()
    scene = load_stage(tmp_path / "furnace.usda")
    assert scene.effects.requested == {"direct", "indirect", "emission"}
    result = _render(scene, spp=96)
    beauty = result.aovs["beauty"].data.reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(beauty, le / (1 - rho), rtol=0.01)
    np.testing.assert_allclose(result.aovs["emission"].data, np.broadcast_to(le, (16, 16, 3)),
                               rtol=1e-6)
    # One bounce of the emission: the direct AOV is rho * Le (the walls are the light).
    direct = result.aovs["direct"].data.reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(direct, rho * le, rtol=0.01)


def test_distant_light_on_a_lambertian_plane_matches_docs_lights(tmp_path):
    """docs/lights.md: distant irradiance E = s * pi * sin^2(angle / 2) on a perpendicular
    surface (normalize off, angle > 0); a Lambertian plane at incidence theta reflects
    L = rho / pi * E * cos(theta)."""
    from pxr import Gf, UsdLux

    intensity, angle_deg, rho = 5.0e4, 1.0, (0.8, 0.5, 0.3)
    stage = build.new_stage(tmp_path / "sun.usda")
    mat = build.material(stage, "Plane", rho)
    build.grid(stage, "/World/Plane", 10.0, 2, 0.0, mat)
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(intensity)
    sun.CreateAngleAttr(angle_deg)
    sun.CreateColorAttr(Gf.Vec3f(1.0, 0.9, 0.7))
    build.place(sun, (0, 0, 0), (-60, 0, 0))     # travels along (0, -sin 60, -cos 60)
    cam = build.camera(stage, "/World/Camera", (0, 2, 0), (0, 0, 0), up=(0, 0, -1), fov_deg=40,
                       clip=(0.01, 10.0))
    build.render_settings(stage, cam, (16, 16))
    stage.GetRootLayer().Save()
    scene = load_stage(tmp_path / "sun.usda")
    result = _render(scene, spp=4)
    irradiance = intensity * np.array([1.0, 0.9, 0.7]) * math.pi * math.sin(
        math.radians(angle_deg) / 2) ** 2
    expected = np.array(rho) / math.pi * irradiance * math.cos(math.radians(30.0))
    beauty = result.aovs["beauty"].data
    np.testing.assert_allclose(beauty, np.broadcast_to(expected, beauty.shape), rtol=0.005)
    np.testing.assert_allclose(result.aovs["direct"].data, beauty, rtol=1e-6)
    assert np.all(result.aovs["indirect"].data == 0)


def _rect_corner_factor(a, b, d):
    """Form factor from a point to an a x b rectangle parallel to it, above one corner."""
    x, y = a / d, b / d
    return (x / math.sqrt(1 + x * x) * math.atan(y / math.sqrt(1 + x * x))
            + y / math.sqrt(1 + y * y) * math.atan(x / math.sqrt(1 + y * y))) / (2 * math.pi)


LIGHT_CASES = [(kind, s) for kind in ("rect", "disk", "sphere", "point") for s in (1.0, 1e-3)]


@pytest.mark.parametrize("kind, scale", LIGHT_CASES, ids=[f"{k}-s{s:g}" for k, s in LIGHT_CASES])
def test_area_and_point_lights_give_the_closed_form_irradiance(tmp_path, kind, scale):
    """A light at height d above a Lambertian plane, facing it; the plane point right below
    reflects rho / pi * E with (docs/lights.md units, radiance L = intensity, not normalised):
        rect w x h   E = pi L * 4 F(w/2, h/2, d)   (F: corner form factor)
        disk r       E = pi L r^2 / (r^2 + d^2)
        sphere r     E = pi L (r / d)^2
        point        E = I / d^2, I = intensity * pi r^2
    The whole stage sits under a uniform scale, which must not change any of these."""
    from pxr import Gf, UsdGeom, UsdLux

    d, intensity, rho = 2.0, 30.0, 0.6
    stage = build.new_stage(tmp_path / f"{kind}.usda")
    frame = UsdGeom.Xform.Define(stage, "/World/Frame")
    frame.AddScaleOp().Set(Gf.Vec3f(scale, scale, scale))
    mat = build.material(stage, "Plane", (rho, rho, rho))
    build.grid(stage, "/World/Frame/Plane", 20.0, 2, 0.0, mat)
    path = "/World/Frame/Light"
    if kind == "rect":
        light = UsdLux.RectLight.Define(stage, path)
        light.CreateWidthAttr(0.6)
        light.CreateHeightAttr(0.3)
        expected_e = math.pi * intensity * 4 * _rect_corner_factor(0.3, 0.15, d)
    elif kind == "disk":
        light = UsdLux.DiskLight.Define(stage, path)
        light.CreateRadiusAttr(0.25)
        expected_e = math.pi * intensity * 0.25 ** 2 / (0.25 ** 2 + d ** 2)
    else:
        light = UsdLux.SphereLight.Define(stage, path)
        light.CreateRadiusAttr(0.2)
        if kind == "point":
            light.CreateTreatAsPointAttr(True)
            expected_e = intensity * math.pi * 0.2 ** 2 / d ** 2
        else:
            expected_e = math.pi * intensity * (0.2 / d) ** 2
    light.CreateIntensityAttr(intensity)
    build.place(light, (0, d, 0), (-90, 0, 0))            # local -Z (emission) points down
    # The clipping range is in world units (GfCamera: the parent's scale does not scale it).
    cam = build.camera(stage, "/World/Frame/Camera", (0.0, 1.0, 3.0), (0, 0, 0), fov_deg=2.0,
                       clip=(0.01 * scale, 100.0 * scale))
    build.render_settings(stage, cam, (8, 8), effects=["direct"])
    stage.GetRootLayer().Save()
    scene = load_stage(tmp_path / f"{kind}.usda")
    result = _render(scene, spp=256)
    direct = result.aovs["direct"].data.reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(direct, rho / math.pi * expected_e, rtol=0.01)
