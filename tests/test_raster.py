"""The raster backend: exact irradiance first, then images against analytic answers and the
path-traced reference. Every tolerance is stated where it is used.

- The Python closed forms of lighting.py (raster's light) against brute-force quadrature over
  the emitter surface.
- The GLSL (via the G-buffer) against those Python forms, per pixel, for every light type.
- A lone plane under a DistantLight: direct = E cos(theta) albedo / pi within 0.5 %.
- The Cornell box against ``reference`` direct: mean ratio within 2 %, relMSE <= 0.01.
- Odd / even resolutions, a [1, 1e7] clip range, determinism, the plan, the settings.
"""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (before anything that may import drjit)
from gipipe.scene.effects import EffectPlan
from gipipe.errors import BackendUnavailable, SettingsError
from gipipe.scene import load_stage

pytest.importorskip("moderngl")

from gipipe.backends.gl import context as glc  # noqa: E402
from gipipe.backends.gl import lighting, raster  # noqa: E402
from gipipe.backends.gl.gbuffer import read_texture, render_gbuffer  # noqa: E402
from gipipe.backends.registry import get_backend  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAGES = ROOT / "stages"
FAST = {"frames": 1, "warmup": 0}   # one frame: these tests check values, not timings
DIRECT = EffectPlan(frozenset({"direct"}), "authored")
ALL = EffectPlan(frozenset({"direct", "emission"}), "authored")


@pytest.fixture(scope="module")
def backend():
    try:
        glc.get_context()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))
    return get_backend("raster")


def _build_module():
    spec = importlib.util.spec_from_file_location("gipipe_stage_build", STAGES / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


build = _build_module()


def light_stage(path: Path, light: str, *, resolution=(48, 48), clip=(0.01, 100.0),
                occluder=False, eye=(0.0, 6.0, 6.0), emissive_quad=False, **light_args) -> Path:
    """A grey 20 x 20 plane (albedo 0.5) at y = 0 under one light centred 2 units above it."""
    from pxr import Gf, UsdLux

    stage = build.new_stage(path)
    grey = build.material(stage, "Grey", (0.5, 0.5, 0.5))
    build.grid(stage, "/World/Plane", 20.0, 4, mat=grey)
    if occluder:
        build.box(stage, "/World/Box", (0.0, 0.5, 0.0), (1.0, 1.0, 1.0), mat=grey)
    if light == "distant":
        lux = UsdLux.DistantLight.Define(stage, "/World/Light")
        lux.CreateAngleAttr(light_args.pop("angle", 0.0))
        build.place(lux, rotate_xyz=light_args.pop("rotate", (-60.0, 0.0, 0.0)))
    elif light == "mesh":
        glow = build.material(stage, "Glow", (0.0, 0.0, 0.0), light_args.pop("emission"))
        h = 0.4
        build.quad(stage, "/World/Lamp", [(-h, 2, -h), (h, 2, -h), (h, 2, h), (-h, 2, h)], glow)
        lux = None
    else:
        cls = {"rect": UsdLux.RectLight, "disk": UsdLux.DiskLight, "sphere": UsdLux.SphereLight,
               "point": UsdLux.SphereLight}[light]
        lux = cls.Define(stage, "/World/Light")
        if light == "point":
            lux.CreateTreatAsPointAttr(True)
        build.place(lux, translate=light_args.pop("translate", (0.3, 2.0, -0.2)),
                    rotate_xyz=light_args.pop("rotate", (-90.0, 0.0, 0.0)))
    if lux is not None:
        for name, value in light_args.items():
            getattr(lux, f"Create{name[0].upper()}{name[1:]}Attr")(value)
    cam = build.camera(stage, "/World/Camera", eye, (0.0, 0.0, 0.0), fov_deg=50.0, clip=clip)
    build.render_settings(stage, cam, resolution, effects=["direct", "emission"])
    stage.GetRootLayer().Save()
    return path


def world_samples(gbuffer):
    """World-space positions and normals (h, w, 3) of the G-buffer, and the geometry mask."""
    world_from_view = np.linalg.inv(gbuffer.view_from_world)
    pos, nrm = gbuffer.read("position"), gbuffer.read("normal")
    p = pos[..., :3].astype(np.float64) @ world_from_view[:3, :3].T + world_from_view[:3, 3]
    n = nrm[..., :3].astype(np.float64) @ world_from_view[:3, :3].T
    return p, n, pos[..., 3] > 0


# --------------------------------------------------------------------------------------------
# Closed forms against quadrature (no GL)
# --------------------------------------------------------------------------------------------

def quadrature_irradiance(points, normals_e, areas, n):
    """E / L = sum cos_r cos_e / d^2 dA over emitter patches (one-sided), at the origin."""
    d2 = np.einsum("ij,ij->i", points, points)
    w = points / np.sqrt(d2)[:, None]
    cos_r = np.clip(w @ n, 0, None)
    cos_e = np.clip(-np.einsum("ij,ij->i", w, normals_e), 0, None)
    return float(np.sum(cos_r * cos_e * areas / d2))


def rect_patches(centre, u, v, normal, k=600):
    s = (np.arange(k) + 0.5) / k * 2 - 1
    a, b = np.meshgrid(s, s)
    pts = centre + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    area = 4 * np.linalg.norm(np.cross(u, v)) / k ** 2
    return pts, np.broadcast_to(normal, pts.shape), np.full(len(pts), area)


def disk_patches(centre, u, v, normal, k=700):
    r = np.sqrt((np.arange(k) + 0.5) / k)
    phi = 2 * np.pi * (np.arange(k) + 0.5) / k
    rr, pp = np.meshgrid(r, phi)
    pts = centre + (rr * np.cos(pp)).reshape(-1, 1) * u + (rr * np.sin(pp)).reshape(-1, 1) * v
    area = np.pi * np.linalg.norm(u) * np.linalg.norm(v) / k ** 2
    return pts, np.broadcast_to(normal, pts.shape), np.full(len(pts), area)


def sphere_patches(centre, radius, k=700):
    z = (np.arange(k) + 0.5) / k * 2 - 1            # equal-area bands
    phi = 2 * np.pi * (np.arange(2 * k) + 0.5) / (2 * k)
    zz, pp = np.meshgrid(z, phi)
    s = np.sqrt(1 - zz ** 2)
    nrm = np.stack([s * np.cos(pp), s * np.sin(pp), zz], axis=-1).reshape(-1, 3)
    area = 4 * np.pi * radius ** 2 / nrm.shape[0]
    return centre + radius * nrm, nrm, np.full(len(nrm), area)


NORMALS = [np.array([0.0, 1.0, 0.0]), np.array([0.6, 0.8, 0.0]), np.array([0.0, 0.3, 0.95394])]


@pytest.mark.parametrize("n", NORMALS)
@pytest.mark.parametrize("centre", [(0.0, 2.0, 0.0), (1.5, 0.4, -0.3), (0.2, 1.0, 0.1)])
def test_rect_and_disk_closed_forms_match_quadrature(n, centre):
    """Includes emitters the horizon cuts (centre at height 0.4 with a tilted normal)."""
    n = n / np.linalg.norm(n)
    c = np.array(centre)
    down = np.array([0.0, -1.0, 0.0])
    u, v = np.array([0.5, 0.0, 0.0]), np.array([0.0, 0.0, 0.35])
    rect = [c + su * u + sv * v for su, sv in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    expected = quadrature_irradiance(*rect_patches(c, u, v, down), n)
    assert lighting.polygon_irradiance(rect, n) == pytest.approx(expected, rel=2e-3, abs=1e-6)
    du, dv = np.array([0.4, 0.0, 0.0]), np.array([0.0, 0.0, 0.4])
    expected = quadrature_irradiance(*disk_patches(c, du, dv, down), n)
    assert lighting.disk_irradiance(c, down, du, dv, n) == pytest.approx(expected, rel=2e-3,
                                                                        abs=1e-6)


@pytest.mark.parametrize("n", NORMALS + [np.array([1.0, 0.0, 0.0])])
@pytest.mark.parametrize("centre,radius", [((0.0, 2.0, 0.0), 0.5), ((1.0, 0.3, 0.0), 0.6),
                                           ((0.5, 0.05, 0.2), 0.3)])
def test_sphere_closed_form_matches_quadrature(n, centre, radius):
    """Snyder's formula, also for spheres the horizon cuts through."""
    n = n / np.linalg.norm(n)
    c = np.array(centre)
    pts, nrm, area = sphere_patches(c, radius)
    # Only the hemisphere of the sphere facing the origin is seen from it.
    expected = quadrature_irradiance(pts, -nrm, area, n)
    assert lighting.sphere_irradiance(c, radius, n) == pytest.approx(expected, rel=3e-3, abs=1e-6)


def test_polygon_is_zero_below_the_horizon_and_pi_for_a_huge_emitter():
    n = np.array([0.0, 1.0, 0.0])
    below = [(-1, -1, -1), (1, -1, -1), (1, -1, 1), (-1, -1, 1)]
    assert lighting.polygon_irradiance(below, n) == 0.0
    big = [(-1e4, 1, -1e4), (1e4, 1, -1e4), (1e4, 1, 1e4), (-1e4, 1, 1e4)]
    assert lighting.polygon_irradiance(big, n) == pytest.approx(math.pi, rel=1e-3)


# --------------------------------------------------------------------------------------------
# GLSL against the closed forms, per pixel
# --------------------------------------------------------------------------------------------

def _expected_direct(scene, light, p, n, mask, albedo):
    out = np.zeros(p.shape[:2])
    for j, i in zip(*np.nonzero(mask & (albedo > 0))):
        x, nn = p[j, i], n[j, i] / np.linalg.norm(n[j, i])
        if light.type == "rect":
            if np.dot(light.normal, x - light.position) <= 0:
                continue   # behind the one-sided emitter
            c = light.position - x
            u, v = light.axis_u, light.axis_v
            e = lighting.polygon_irradiance([c + u + v, c - u + v, c - u - v, c + u - v], nn)
            value = light.radiance[0] * e
        elif light.type == "disk":
            value = light.radiance[0] * lighting.disk_irradiance(
                light.position - x, light.normal, light.axis_u, light.axis_v, nn)
        elif light.type == "sphere":
            value = light.radiance[0] * lighting.sphere_irradiance(light.position - x, light.radius,
                                                                 nn)
        elif light.type == "point":
            d = light.position - x
            value = light.intensity[0] * max(np.dot(nn, d), 0) / np.linalg.norm(d) ** 3
        elif light.type == "mesh":
            corners, normals, counts = lighting.emitter_polygons(scene, light)
            value = light.radiance[0] * sum(
                lighting.polygon_irradiance(poly[:k] - x, nn)
                for poly, front, k in zip(corners, normals, counts) if front @ (x - poly[0]) > 0)
        out[j, i] = albedo[j, i] / math.pi * value
    return out


@pytest.mark.parametrize("light,args", [
    ("rect", {"width": 1.2, "height": 0.6, "intensity": 5.0}),
    ("rect", {"width": 1.0, "height": 1.0, "intensity": 3.0, "rotate": (-30.0, 20.0, 0.0),
              "translate": (0.0, 0.4, 0.0)}),                           # cut by the horizon
    ("disk", {"radius": 0.5, "intensity": 4.0}),
    ("disk", {"radius": 0.7, "intensity": 4.0, "rotate": (-10.0, 0.0, 0.0),
              "translate": (0.0, 0.3, 0.0)}),                           # cut by the horizon
    ("sphere", {"radius": 0.4, "intensity": 2.0}),
    ("sphere", {"radius": 0.6, "intensity": 2.0, "translate": (0.0, 0.3, 0.0)}),
    ("point", {"radius": 0.1, "intensity": 30.0}),
    ("mesh", {"emission": (3.0, 3.0, 3.0)}),
])
def test_unshadowed_direct_equals_closed_form_per_pixel(backend, tmp_path, light, args):
    """GLSL (float32) against the float64 mirrors: 1e-3 relative where the value matters."""
    scene = load_stage(light_stage(tmp_path / "s.usda", light, resolution=(24, 24), **dict(args)))
    gb = render_gbuffer(scene)
    light = lighting.shade_direct(scene, gb, lighting.ShadowSettings(shadows=False))
    got = read_texture(light.direct)[..., 0]
    p, n, mask = world_samples(gb)
    emitter = next(l for l in scene.lights if l.type != "dome")
    expected = _expected_direct(scene, emitter, p, n, mask, gb.read("albedo")[..., 0])
    assert expected.max() > 0
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-4 * expected.max())


def test_unoccluded_shadows_change_nothing(backend, tmp_path):
    """With nothing between light and plane, shadow maps must not darken it (no acne)."""
    scene = load_stage(light_stage(tmp_path / "s.usda", "rect", width=1.0, height=1.0,
                                   intensity=5.0, resolution=(32, 32)))
    on = backend.render(scene, backend.settings_for("default", **FAST), DIRECT)
    off = backend.render(scene, backend.settings_for("default", shadows=False, **FAST), DIRECT)
    a, b = on.aovs["direct"].data, off.aovs["direct"].data
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_occluder_casts_an_umbra_and_leaves_the_rest_lit(backend, tmp_path):
    """A unit box (top at y = 1) under a 0.1 x 0.1 rect light at y = 2.5: floor points with
    0.5 < |x| < 0.8 beside it see none of the light (the umbra, by similar triangles)."""
    scene = load_stage(light_stage(tmp_path / "s.usda", "rect", width=0.1, height=0.1,
                                   intensity=50.0, occluder=True, translate=(0.0, 2.5, 0.0),
                                   eye=(0.0, 4.0, 4.0), resolution=(64, 64)))
    direct = backend.render(scene, backend.settings_for("default", **FAST), DIRECT)
    img = direct.aovs["direct"].data[..., 0]
    p, n, mask = world_samples(render_gbuffer(scene))
    on_floor = mask & (np.abs(p[..., 1]) < 1e-4)
    umbra = on_floor & (np.abs(p[..., 0]) > 0.56) & (np.abs(p[..., 0]) < 0.74) & (
        np.abs(p[..., 2]) < 0.4)
    away = on_floor & (np.hypot(p[..., 0], p[..., 2]) > 2.0)
    assert umbra.sum() >= 8 and away.sum() > 100
    assert img[umbra].max() <= 1e-3 * img[away].max()
    assert img[away].min() > 0.0


# --------------------------------------------------------------------------------------------
# Analytic images
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("angle", [0.0, 0.53])
@pytest.mark.parametrize("clip", [(0.01, 100.0), (1.0, 1e7)])
def test_lone_plane_under_a_distant_light_is_e_cos_albedo_over_pi(backend, tmp_path, angle, clip):
    """lights.py: irradiance E on a perpendicular surface; the plane tilted by 30 degrees to
    the light reflects E cos(30) albedo / pi. Within 0.5 % at every pixel, shadows on."""
    scene = load_stage(light_stage(tmp_path / "s.usda", "distant", intensity=3.0, angle=angle,
                                   clip=clip, resolution=(40, 40)))
    light = scene.lights[0]
    result = backend.render(scene, backend.settings_for("default", **FAST), DIRECT)
    direct = result.aovs["direct"].data
    assert np.all(np.isfinite(direct))
    cos_theta = float(np.dot([0.0, 1.0, 0.0], -light.normal))
    assert cos_theta == pytest.approx(math.cos(math.radians(30.0)), abs=1e-6)
    expected = light.irradiance * cos_theta * 0.5 / math.pi
    mask = render_gbuffer(scene).read("normal")[..., 3] > 0
    assert mask.mean() > 0.9
    np.testing.assert_allclose(direct[mask], np.broadcast_to(expected, (mask.sum(), 3)), rtol=5e-3)


def test_dome_light_is_ambient_radiance_times_albedo(backend, tmp_path):
    from pxr import Usd, UsdLux

    path = light_stage(tmp_path / "s.usda", "point", radius=0.1, intensity=0.0)
    stage = Usd.Stage.Open(str(path))
    UsdLux.DomeLight.Define(stage, "/World/Sky").CreateIntensityAttr(0.8)
    stage.GetRootLayer().Save()
    scene = load_stage(path)
    direct = backend.render(scene, backend.settings_for("default", **FAST), DIRECT)
    mask = render_gbuffer(scene).read("normal")[..., 3] > 0
    np.testing.assert_allclose(direct.aovs["direct"].data[mask], 0.8 * 0.5, rtol=1e-6)


# --------------------------------------------------------------------------------------------
# Against the reference
# --------------------------------------------------------------------------------------------

def test_cornell_box_direct_agrees_with_the_reference(backend, tmp_path):
    """Raster direct against ``reference`` direct: mean ratio within 2 %, relMSE <= 0.01."""
    from gipipe.scoring.metrics import relmse

    try:
        reference = get_backend("reference")
        reference.check_available()
    except Exception as exc:  # no Mitsuba / LLVM here
        pytest.skip(f"reference backend unavailable: {exc}")
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(64, 64))
    ref = reference.render(scene, reference.settings_for("default", spp=256, cache_dir="off"),
                           DIRECT).aovs["direct"].data
    ours = backend.render(scene, backend.settings_for("default", **FAST), DIRECT)
    got = ours.aovs["direct"].data
    ratio = float(got.mean() / ref.mean())
    error = relmse(got, ref)
    if not (abs(ratio - 1) <= 0.02 and error <= 0.01):
        from gipipe.io.exr import write_layers

        out = tmp_path / "cornell_direct.exr"
        write_layers(out, {"raster": got, "reference": ref, "error": np.abs(got - ref)})
        pytest.fail(f"mean ratio {ratio:.4f}, relMSE {error:.4f}; images in {out}")
    print(f"cornell direct: mean ratio {ratio:.4f}, relMSE {error:.5f}")


# --------------------------------------------------------------------------------------------
# Hard cases, determinism, plan, settings
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("size", [32, 33])
def test_odd_and_even_resolutions_are_mirror_symmetric(backend, tmp_path, size):
    """A scene symmetric about x = 0 (box centred under a rect light, camera above the axis)."""
    scene = load_stage(light_stage(tmp_path / "s.usda", "rect", width=1.0, height=1.0,
                                   intensity=5.0, occluder=True, translate=(0.0, 2.5, 0.0),
                                   eye=(0.0, 6.0, 6.0), resolution=(size, size)))
    direct = backend.render(scene, backend.settings_for("default", **FAST), DIRECT)
    img = direct.aovs["direct"].data[..., 0]
    diff = np.abs(img - img[:, ::-1])
    # Shadow-map texel grids are symmetric too, up to float rounding in the lookups.
    assert diff.mean() <= 1e-3 * img.mean(), (diff.mean(), img.mean())
    assert diff.max() <= 0.05 * img.max(), (diff.max(), img.max())


def test_output_is_deterministic_and_finite(backend):
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(32, 32))
    settings = backend.settings_for("default", **FAST)
    a = backend.render(scene, settings, ALL)
    b = backend.render(scene, settings, ALL)
    for name in ("direct", "emission", "beauty"):
        assert np.array_equal(a.aovs[name].data, b.aovs[name].data), name
        assert np.all(np.isfinite(a.aovs[name].data))
    np.testing.assert_array_equal(a.aovs["beauty"].data,
                                  a.aovs["direct"].data + a.aovs["emission"].data)
    assert a.aovs["emission"].data.max() > 10.0   # the light quad is visible
    assert set(a.timings_ms) == {"gbuffer", "static_shadow_maps", "shadow", "direct"}
    assert a.clock == ("wall" if glc.is_software_renderer() else "gpu-timer-query")


def test_only_what_the_plan_asks_is_computed(backend):
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(16, 16))
    settings = backend.settings_for("default", **FAST)
    emission_only = backend.render(scene, settings, EffectPlan(frozenset({"emission"}), "authored"))
    assert set(emission_only.aovs) == {"emission", "beauty"}
    assert "shadow" not in emission_only.timings_ms and "direct" not in emission_only.timings_ms
    nothing = backend.render(scene, settings, EffectPlan(frozenset({"ao"}), "authored")
                             .restricted(backend.effects))
    assert nothing.aovs == {} and nothing.timings_ms == {}


def test_presets_and_settings(backend):
    for name in ("default", "low", "medium", "high", "ultra"):
        settings = backend.settings_for(name)
        assert raster.RasterSettings.from_dict(settings.to_dict()) == settings
    assert backend.preset_name(backend.settings_for("high")) == "high"
    with pytest.raises(SettingsError, match="unknown setting"):
        backend.settings_for("default", shadow_mapsize=512)
    with pytest.raises(SettingsError, match="outside"):
        backend.settings_for("default", pcf_taps=0)
    assert raster.RasterSettings(shadow_samples=10).sample_grid == 3


def test_cornell_light_quad_is_one_polygon():
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(8, 8))
    light = next(l for l in scene.lights if l.type == "mesh")
    corners, normals, counts = lighting.emitter_polygons(scene, light)
    assert counts.tolist() == [4]
    np.testing.assert_allclose(normals[0], [0.0, -1.0, 0.0], atol=1e-9)  # emits downwards
