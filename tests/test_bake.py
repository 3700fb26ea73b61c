"""The `bake` backend: analytic lightmap values first, then the view, the cache and the seams.

Monte Carlo texels are judged against the analytic value with their own standard error
(binomial for AO: p (1 - p) / n), per texel at 3 standard errors (at most 1% of texels beyond,
where 0.27% are expected) and pooled over all texels at 3 standard errors of the pooled mean.
Lightmaps stay tiny (a few thousand texels, <= 256 samples) so the whole file runs in seconds.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit loads)
from gipipe.backends.mitsuba import atlas as atlas_mod
from gipipe.backends.mitsuba.bake import (BakeBackend, BakeSettings, bake_lightmaps,
                                          clear_memory_cache)
from gipipe.scene.effects import EffectPlan
from gipipe.errors import SettingsError
from gipipe.scene import load_stage

ROOT = Path(__file__).resolve().parents[1]
STAGES = ROOT / "stages"
SMALL = dict(texels_per_diagonal=48.0, ao_samples=256)

# (scale, offset in multiples of the stage's size) of the transformed copies of a stage.
FRAMES = [(1.0, 0.0), (1e-3, 0.0), (1e3, 0.0), (1.0, 1e4)]
FRAME_IDS = ["unit", "scale1e-3", "scale1e3", "offset1e4"]


def transformed(src: Path, tmp_path: Path, scale: float, offset_sizes: float) -> Path:
    """A copy of ``src`` with /World scaled by ``scale`` and moved ``offset_sizes`` times its size
    along (1, 1, 1); gipipe:ao:radius scaled with it. Written with pxr into ``tmp_path``."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.Open(str(src))
    world = UsdGeom.Xformable(stage.GetPrimAtPath("/World"))
    bbox = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render"])
    size = bbox.ComputeWorldBound(stage.GetPrimAtPath("/World/Geometry")).ComputeAlignedRange()
    diagonal = (size.GetMax() - size.GetMin()).GetLength()
    shift = offset_sizes * diagonal * scale
    world.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(shift, shift, shift))
    world.AddScaleOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(scale, scale, scale))
    settings = stage.GetPrimAtPath("/World/Render/Settings")
    radius = settings.GetAttribute("gipipe:ao:radius") if settings else None
    if radius and radius.HasAuthoredValue():
        radius.Set(radius.Get() * scale)
    out = tmp_path / f"{src.stem}_{scale:g}_{offset_sizes:g}.usda"
    stage.GetRootLayer().Export(str(out))
    return out


def texels(lightmaps, name):
    """(positions (n, 3) world, values, variance) of the baked (not dilated) texels."""
    atlas = lightmaps.atlas
    filled = atlas.filled
    lm = lightmaps.channels[name]
    return atlas.texel_position[filled], lm.values[filled], lm.variance[filled]


def check_binomial(values, expected, samples, label):
    """Per-texel and pooled 3-standard-error checks of AO texels against analytic values."""
    expected = np.asarray(expected, np.float64)
    var = np.maximum(expected * (1 - expected), 1.0 / samples) / samples
    z = (values - expected) / np.sqrt(var)
    beyond = float(np.mean(np.abs(z) > 3))
    pooled = float(np.mean(values - expected))
    pooled_se = float(np.sqrt(var.sum()) / len(values))
    assert beyond <= 0.01, \
        f"{label}: {beyond:.2%} of texels beyond 3 SE (max |z| {np.abs(z).max():.1f})"
    assert abs(pooled) <= 3 * pooled_se + 1e-7, \
        f"{label}: pooled error {pooled:.5f} > 3 SE = {3 * pooled_se:.5f}"


def rays_offset_world(scene) -> float:
    """World-space distance the robust offset moves an origin near the Mitsuba-space centre
    (the camera: FLOAT_SCALE Mitsuba units of one AO radius each, translate.scene_frame)."""
    from gipipe.backends.mitsuba.rays import FLOAT_SCALE
    from gipipe.backends.mitsuba.translate import scene_frame

    return FLOAT_SCALE * scene_frame(scene)[1]


# --------------------------------------------------------------------------------------------
# Analytic AO (same scale/offset grid as the reference)
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("scale,offset", FRAMES, ids=FRAME_IDS)
def test_lone_plane_ao_is_exactly_one(tmp_path, scale, offset):
    scene = load_stage(transformed(STAGES / "lone_plane.usda", tmp_path, scale, offset))
    lightmaps = bake_lightmaps(scene, BakeSettings(**SMALL), ["ao"])
    _, values, _ = texels(lightmaps, "ao")
    assert lightmaps.atlas.texel_count > 500
    assert np.all(lightmaps.channels["ao"].values == 1.0), "self-occlusion on a lone plane"


@pytest.mark.parametrize("scale,offset", FRAMES, ids=FRAME_IDS)
def test_parallel_planes_ao_is_h_over_r_squared(tmp_path, scale, offset):
    """Between planes h apart, AO = (h / R)^2 under cosine weighting (h = 1, R = 2 -> 0.25).

    The robust offset starts a ray at most delta = FLOAT_SCALE Mitsuba units (one AO radius
    each, translate.scene_frame) off the surface, so the expectation is ((h - delta) / R)^2 =
    0.25 * (1 - 4e-6) here, far below what ~3000 texels resolve (with the old frame, unit
    diagonal, delta was 2^-20 * 283 and the expectation 0.24986).
    """
    scene = load_stage(transformed(STAGES / "parallel_planes.usda", tmp_path, scale, offset))
    settings = BakeSettings(**SMALL)
    lightmaps = bake_lightmaps(scene, settings, ["ao"])
    p, values, _ = texels(lightmaps, "ao")
    centre = 0.5 * (scene.bounds[0] + scene.bounds[1])
    local = (p - centre) / scale
    inner = (np.abs(local[:, 0]) < 95) & (np.abs(local[:, 2]) < 95)   # R from the plane edges
    h, radius = 1.0 * scale, scene.ao_radius
    expected = ((h - rays_offset_world(scene)) / radius) ** 2
    assert inner.sum() > 1000
    check_binomial(values[inner], np.full(inner.sum(), expected), settings.ao_samples,
                   f"parallel planes x{scale:g} +{offset:g}")
    assert not np.all(values[inner] == values[inner][0]), "no noise at all: not sampled"


def wall_foot_ao(distance, radius):
    """AO at ``distance`` from an infinite wall (on the floor, or on the wall above the floor).

    Cosine-weighted directions are uniform on the unit disk (projected); those beyond the chord
    at a = distance / radius reach the wall within the radius: AO = 1 - segment / pi.
    """
    a = np.clip(np.asarray(distance, np.float64) / radius, 0.0, 1.0)
    return 1.0 - (np.arccos(a) - a * np.sqrt(1.0 - a * a)) / np.pi


def test_wall_foot_ao_goes_to_one_half_at_the_foot():
    scene = load_stage(STAGES / "wall_foot.usda")
    settings = BakeSettings(texels_per_unit=6.0, ao_samples=256)
    lightmaps = bake_lightmaps(scene, settings, ["ao"])
    p, values, _ = texels(lightmaps, "ao")
    radius = scene.ao_radius                                   # 0.5
    on_wall = np.abs(p[:, 2]) < 1e-9
    distance = np.where(on_wall, p[:, 1], np.abs(p[:, 2]))
    away = (np.abs(p[:, 0]) < 19.0) & (on_wall | (np.abs(p[:, 2]) < 19.0))
    near = away & (distance < radius)
    assert near.sum() > 200
    check_binomial(values[near], wall_foot_ao(distance[near], radius), settings.ao_samples,
                   "wall foot (d < R)")
    far = away & (distance > radius + 1e-3) & (distance < 5.0)
    assert np.all(values[far] == 1.0)
    # The texels on the wall's bottom border sit (almost) on the foot line: AO 0.5.
    foot = away & on_wall & (distance < 0.01)
    assert foot.sum() > 50
    check_binomial(values[foot], wall_foot_ao(distance[foot], radius), settings.ao_samples,
                   "wall foot (d ~ 0)")
    assert abs(values[foot].mean() - 0.5) < 3 * math.sqrt(0.25 / settings.ao_samples /
                                                          foot.sum()) + 0.01


# --------------------------------------------------------------------------------------------
# Analytic irradiance: a white furnace, and a square light above a floor
# --------------------------------------------------------------------------------------------

FURNACE = """#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
)
def Xform "World"
{
    def Material "Glow"
    {
        token outputs:surface.connect = </World/Glow/S.outputs:surface>
        def Shader "S"
        {
            uniform token info:id = "UsdPreviewSurface"
            color3f inputs:diffuseColor = (0.5, 0.5, 0.5)
            color3f inputs:emissiveColor = (1, 1, 1)
            float inputs:roughness = 1
            token outputs:surface
        }
    }
    def Scope "Geometry"
    {
        def Mesh "Box" (prepend apiSchemas = ["MaterialBindingAPI"])
        {
            # a closed unit cube whose faces point inwards
            int[] faceVertexCounts = [4, 4, 4, 4, 4, 4]
            int[] faceVertexIndices = [3, 2, 1, 0, 5, 6, 7, 4, 1, 5, 4, 0, 2, 6, 5, 1,
                                       3, 7, 6, 2, 0, 4, 7, 3]
            point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1), (0, 1, 0),
                                (1, 1, 0), (1, 1, 1), (0, 1, 1)]
            uniform token subdivisionScheme = "none"
            rel material:binding = </World/Glow>
        }
    }
    def Camera "Camera"
    {
        float2 clippingRange = (0.01, 100)
        double3 xformOp:translate = (0.5, 0.5, 0.9)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }
}
"""


@pytest.mark.parametrize("scale,offset", FRAMES, ids=FRAME_IDS)
def test_white_furnace_irradiance(tmp_path, scale, offset):
    """Inside a closed emitter (radiance Le, albedo rho): E_direct = pi Le exactly and, with
    B bounces, E_indirect = pi Le (rho + ... + rho^B), at any scale and offset."""
    src = tmp_path / "furnace.usda"
    src.write_text(FURNACE)
    scene = load_stage(transformed(src, tmp_path, scale, offset))
    settings = BakeSettings(texels_per_diagonal=16.0, light_samples=64, indirect_samples=64,
                            bounces=3)
    lightmaps = bake_lightmaps(scene, settings, ["irradiance_direct", "irradiance_indirect"])
    rho, expected = 0.5, {"irradiance_direct": math.pi,
                          "irradiance_indirect": math.pi * (0.5 + 0.25 + 0.125)}
    for name, value in expected.items():
        _, values, variance = texels(lightmaps, name)
        mean = values[:, 0]
        se = math.sqrt(variance[:, 0].sum()) / len(mean)
        assert np.all(np.isfinite(values))
        assert abs(mean.mean() - value) <= 3 * se + 1e-4 * value, \
            f"{name}: {mean.mean():.5f} vs {value:.5f} (3 SE {3 * se:.5f})"


def rect_irradiance_corner(a, b, d):
    """Irradiance / L under a corner of an a x b Lambertian rectangle parallel to the receiver,
    at height d (the classic form factor of a rectangle to a parallel differential area)."""
    A, B = a / d, b / d
    sa, sb = np.sqrt(1 + A * A), np.sqrt(1 + B * B)
    return 0.5 * (A / sa * np.arctan(B / sa) + B / sb * np.arctan(A / sb))


SQUARE_LIGHT = """
def Material "FloorLook"
{
    token outputs:surface.connect = </World/FloorLook/S.outputs:surface>
    def Shader "S"
    {
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor = (0.5, 0.5, 0.5)
        float inputs:roughness = 1
        token outputs:surface
    }
}
def Material "LampLook"
{
    token outputs:surface.connect = </World/LampLook/S.outputs:surface>
    def Shader "S"
    {
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor = (0, 0, 0)
        color3f inputs:emissiveColor = (2, 2, 2)
        float inputs:roughness = 1
        token outputs:surface
    }
}
def Mesh "Floor" (prepend apiSchemas = ["MaterialBindingAPI"])
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-2, 0, 2), (2, 0, 2), (2, 0, -2), (-2, 0, -2)]
    rel material:binding = </World/FloorLook>
}
def Mesh "Lamp" (prepend apiSchemas = ["MaterialBindingAPI"])
{
    # faces down: emits towards the floor only
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 3, 2, 1]
    point3f[] points = [(-0.25, 1, 0.25), (0.25, 1, 0.25), (0.25, 1, -0.25), (-0.25, 1, -0.25)]
    rel material:binding = </World/LampLook>
}
"""


def test_square_light_direct_irradiance_matches_the_form_factor(usda):
    scene = load_stage(usda(SQUARE_LIGHT))
    settings = BakeSettings(texels_per_unit=16.0, light_samples=128, indirect_samples=8,
                            bounces=1)
    lightmaps = bake_lightmaps(scene, settings, ["irradiance_direct", "irradiance_indirect"])
    p, values, variance = texels(lightmaps, "irradiance_direct")
    floor = (np.abs(p[:, 1]) < 1e-9) & (np.abs(p[:, 0]) < 0.2) & (np.abs(p[:, 2]) < 0.2)
    x, z = p[floor, 0], p[floor, 2]
    expected = 2.0 * sum(rect_irradiance_corner(0.25 + sx * x, 0.25 + sz * z, 1.0)
                         for sx in (-1, 1) for sz in (-1, 1))
    error = values[floor, 0] - expected
    se = np.sqrt(variance[floor, 0])
    assert floor.sum() > 30
    assert np.mean(np.abs(error) > 3 * se) <= 0.05 and np.all(np.abs(error) <= 5 * se)
    assert abs(error.mean()) <= 3 * math.sqrt((se ** 2).sum()) / len(se) + 1e-6
    lamp = np.abs(p[:, 1] - 1) < 1e-9
    assert np.all(values[lamp] == 0), "the lamp faces away from everything"
    # Nothing bounces: the lamp is black and the floor cannot see itself.
    _, indirect, _ = texels(lightmaps, "irradiance_indirect")
    assert np.all(indirect[floor] == 0)


# --------------------------------------------------------------------------------------------
# The atlas: conservative coverage, dilation and seams
# --------------------------------------------------------------------------------------------

def test_thin_triangles_get_texels_and_empty_texels_stay_empty():
    # A sliver 0.1 texel wide still covers texels (conservative); its neighbours stay empty.
    w = h = 16
    uv = np.array([[2.0, 2.0], [12.0, 2.05], [12.0, 2.15]]) / [w, h]
    tri, bary = atlas_mod.rasterize_texels(uv.astype(np.float32), w, h)
    rows, cols = np.nonzero(tri >= 0)
    assert len(rows) >= 10 and set(rows) == {2}
    assert np.allclose(bary[tri >= 0].sum(axis=1), 1.0) and np.all(bary[tri >= 0] >= 0)


@pytest.mark.parametrize("stage", ["cornell_box", "forest", "hallway", "window_interior"])
def test_dilation_fills_every_texel_a_bilinear_lookup_reads(stage):
    scene = load_stage(STAGES / f"{stage}.usda")
    atlas = atlas_mod.build_atlas(scene, 64.0 / scene.diagonal)
    footprint = atlas_mod.footprint_texels(atlas.uv, atlas.width, atlas.height)
    _, covered = atlas_mod.dilate(np.zeros(atlas.filled.shape, np.float32), atlas.filled)
    holes = footprint & ~covered
    assert not holes.any(), f"{holes.sum()} texels read by the view are unfilled"
    assert (footprint & ~atlas.filled).any(), "the footprint test must reach beyond the charts"


def test_seam_metric_on_the_forest_is_within_noise():
    """Cut edges of the forest's smooth trunks: both sides agree to within noise.

    Thresholds (measured 0.026 / 0.16 at this density, sigma 0.012): the mean |difference| at
    most 2 x the mean standard deviation of one texel plus 0.02 (the AO gradient across the
    half texel between a seam and the texel centres on either side), the 99th percentile at
    most 0.25. The max is reported, not bounded: leaves that pierce a trunk put single texels
    under a leaf on one side only (measured 0.57).
    """
    scene = load_stage(STAGES / "forest.usda")
    lightmaps = bake_lightmaps(scene, BakeSettings(texels_per_diagonal=96.0, ao_samples=256),
                               ["ao"])
    seams = atlas_mod.seam_edges(scene, lightmaps.atlas)
    assert seams.cut_edges > 100
    ao = lightmaps.channels["ao"]
    report = atlas_mod.seam_error(ao.values, seams)
    sigma = float(np.sqrt(ao.variance[lightmaps.atlas.filled]).mean())
    print(f"forest seams: {report} sigma {sigma:.4f}")
    assert report["mean"] <= 2 * sigma + 0.02
    assert report["p99"] <= 0.25


def test_seam_metric_is_zero_where_nothing_is_cut():
    scene = load_stage(STAGES / "lone_plane.usda")
    lightmaps = bake_lightmaps(scene, BakeSettings(**SMALL), ["ao"])
    seams = atlas_mod.seam_edges(scene, lightmaps.atlas)
    assert seams.cut_edges == 0 and seams.shared_edges > 0
    assert atlas_mod.seam_error(lightmaps.channels["ao"].values, seams)["max"] == 0.0


def mesh_texels(scene, atlas) -> dict[str, int]:
    """Baked texels of each mesh instance, by prim path (instances summed)."""
    owner = np.full(max(scene.triangles().count, 1), "", object)
    for s, e, m, _ in atlas_mod._blocks(scene.triangles()):
        owner[s:e] = scene.meshes[m].path
    counts = {m.path: 0 for m in scene.meshes}
    for path, n in zip(*np.unique(owner[atlas.texel_triangle[atlas.filled]], return_counts=True)):
        counts[path] += int(n)
    return counts


def far_box_shrunk(tmp_path: Path, factor: float) -> Path:
    """stages/hard/depth_range.usda with its far box scaled by ``factor`` about its centre."""
    from pxr import Usd, UsdGeom, Vt

    stage = Usd.Stage.Open(str(STAGES / "hard" / "depth_range.usda"))
    far = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Geometry/Far"))
    points = np.array(far.GetPointsAttr().Get(), np.float64)
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    far.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(
        (centre + (points - centre) * factor).astype(np.float32)))
    far.GetExtentAttr().Clear()
    out = tmp_path / f"depth_range_far_{factor:g}.usda"
    stage.GetRootLayer().Export(str(out))
    return out


def test_depth_range_near_box_gets_texels_and_a_finite_view():
    """A 0.5-unit box next to the camera and a 1e6-unit box 3e6 away (scene diagonal 4.4e6):
    each mesh instance reaches xatlas in its own frame, so the near box, far below one texel at
    the low preset's density, still gets its charts (conservative coverage) and the view stays
    finite. Before: 0 texels on Near and NearFloor."""
    scene = load_stage(STAGES / "hard" / "depth_range.usda", resolution=(32, 32))
    backend = BakeBackend()
    settings = backend.settings_for("low", scene, ao_samples=16, light_samples=4,
                                    indirect_samples=4, bounces=1)
    clear_memory_cache()
    result = backend.render(scene, settings, scene.effects)
    atlas = bake_lightmaps(scene, settings, []).atlas
    counts = mesh_texels(scene, atlas)
    print(f"depth_range texels per mesh: {counts}")
    assert counts["/World/Geometry/Near"] >= 6          # one chart per face at least
    assert counts["/World/Geometry/NearFloor"] >= 1
    assert counts["/World/Geometry/Far"] > 1000
    assert result.metadata["atlas"]["warnings"] == []
    for aov in result.aovs.values():
        assert np.all(np.isfinite(aov.data)), aov.name


def test_atlas_cap_lowers_the_density_with_numbers_and_keeps_the_near_box():
    """1 texel/unit on a 6e12 unit^2 surface cannot fit 2048^2 texels: the density drops to
    ~6.5e-4 (docs/bake.md: one atlas density cannot serve a 1e7-unit span); the log says so with
    the numbers, and the near box still has texels."""
    scene = load_stage(STAGES / "hard" / "depth_range.usda", resolution=(32, 32))
    atlas = atlas_mod.build_atlas(scene, 1.0)
    lowered = [n for n in atlas.notes if n.startswith("texel density lowered from 1 to")]
    assert lowered and "surface area 6e+12" in lowered[0], atlas.notes
    assert 5e-4 < atlas.texels_per_unit < 7e-4 and max(atlas.width, atlas.height) <= 2048
    assert mesh_texels(scene, atlas)["/World/Geometry/Near"] >= 6


def test_far_box_shrunk_to_one_unit_gives_a_non_empty_atlas(tmp_path):
    """The far box shrunk to 1 unit 3e6 away: every mesh far below one texel (1.9e-5 texels per
    unit). Before: a 0 x 0 atlas with no note. Now every mesh has texels and no warning."""
    scene = load_stage(far_box_shrunk(tmp_path, 1e-6), resolution=(32, 32))
    atlas = atlas_mod.build_atlas(scene, 64.0 / scene.diagonal)    # the low preset
    counts = mesh_texels(scene, atlas)
    print(f"far box 1 unit: {atlas.width}x{atlas.height}, texels per mesh {counts}")
    assert atlas.texel_count > 0 and all(n > 0 for n in counts.values()), counts
    assert not any(n.startswith("warning") for n in atlas.notes), atlas.notes


NEEDLE = """
def Mesh "Floor"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-2, 0, 2), (2, 0, 2), (2, 0, -2), (-2, 0, -2)]
}
def Mesh "Needle"
{
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
    point3f[] points = [(0, 1, 0), (1, 1, 0), (0.5, 1.0000001, 0)]
}
"""


def test_a_mesh_left_without_texels_is_named_in_a_warning(usda):
    """A needle 1e-7 wide (kept by the loader, twice its area 1e-7 > 1e-12 x its longest edge
    squared, but below xatlas' area epsilon even in its own unit frame) gets no charts: the
    log and the metadata name it, and the view stays finite."""
    scene = load_stage(usda(NEEDLE), resolution=(32, 32))
    backend = BakeBackend()
    settings = backend.settings_for("low", scene, ao_samples=16, light_samples=4,
                                    indirect_samples=4, bounces=1)
    clear_memory_cache()
    result = backend.render(scene, settings, scene.effects)
    warnings = result.metadata["atlas"]["warnings"]
    assert len(warnings) == 1 and "1 of 2 mesh instance(s)" in warnings[0], warnings
    assert "/World/Needle" in warnings[0] and warnings[0] in result.log
    assert result.metadata["atlas"]["texels"] > 0
    for aov in result.aovs.values():
        assert np.all(np.isfinite(aov.data)), aov.name

# --------------------------------------------------------------------------------------------
# The backend: view, plan, timings, cache
# --------------------------------------------------------------------------------------------

def test_view_of_cornell_box_is_finite_and_reads_no_hole():
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(48, 48))
    backend = BakeBackend()
    settings = backend.settings_for("low", scene, ao_samples=64, light_samples=8,
                                    indirect_samples=8, bounces=2)
    result = backend.render(scene, settings, scene.effects)
    assert set(result.aovs) == {"ao", "direct", "indirect", "emission", "beauty"}
    for aov in result.aovs.values():
        assert np.all(np.isfinite(aov.data)), aov.name
    assert result.metadata["unfilled_lookups"] == 0
    assert result.metadata["bake_ms"] > 0 and "lightmap_shading" in result.timings_ms
    # The one-off bake is the "bake" pass (gipipe.scoring.score splits it off); the rest is per
    # frame.
    assert result.timings_ms["bake"] == pytest.approx(result.metadata["bake_ms"])
    assert result.time_ms - result.timings_ms["bake"] == pytest.approx(
        result.metadata["frame_ms"], abs=1e-3)
    beauty = result.aovs["beauty"].data
    parts = sum(result.aovs[n].data for n in ("direct", "indirect", "emission"))
    assert np.allclose(beauty, parts)
    assert result.aovs["direct"].data.mean() > 0 and result.aovs["indirect"].data.mean() > 0


def test_only_planned_channels_are_baked():
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(32, 32))
    backend = BakeBackend()
    settings = backend.settings_for("low", scene, ao_samples=16)
    clear_memory_cache()
    result = backend.render(scene, settings, EffectPlan(frozenset({"ao"}), "authored"))
    assert set(result.aovs) == {"ao"}
    assert result.metadata["baked_now"] == ["ao", "ao_back"]   # AO of both sides


def _recoloured(src: Path, dst: Path, material: str, attribute: str, value) -> Path:
    from pxr import Gf, Usd

    stage = Usd.Stage.Open(str(src))
    shader = stage.GetPrimAtPath(f"/World/Looks/{material}/PreviewSurface")
    shader.GetAttribute(f"inputs:{attribute}").Set(Gf.Vec3f(*value))
    stage.GetRootLayer().Export(str(dst))
    return dst


def test_cache_rebakes_only_what_a_change_can_affect(tmp_path):
    backend = BakeBackend()
    plan = EffectPlan(frozenset({"ao", "direct", "indirect", "emission"}), "authored")
    tiny = dict(ao_samples=16, light_samples=4, indirect_samples=4, bounces=1,
                output_dir=str(tmp_path / "out"))

    def run(path):
        scene = load_stage(path, resolution=(24, 24))
        clear_memory_cache()          # force the disk cache to be the one that answers
        return backend.render(scene, backend.settings_for("low", scene, **tiny), plan)

    stage = tmp_path / "cornell_box.usda"
    stage.write_text((STAGES / "cornell_box.usda").read_text())
    first = run(stage)
    assert first.metadata["baked_now"] == ["ao", "ao_back", "irradiance_direct",
                                           "irradiance_indirect", "emission"]
    folder = tmp_path / "out" / "cornell_box" / "bake" / "low" / "lightmaps"
    assert sorted(p.name for p in folder.iterdir()) == [
        "ao.exr", "ao_back.exr", "atlas.npz", "emission.exr", "irradiance_direct.exr",
        "irradiance_indirect.exr"]
    from gipipe.io.exr import read_layers
    layers, _ = read_layers(folder / "ao.exr")
    assert set(layers) == {"ao", "ao_var"}

    assert run(stage).metadata["baked_now"] == []                    # nothing changed
    _recoloured(stage, stage, "Red", "diffuseColor", (0.1, 0.6, 0.1))
    assert run(stage).metadata["baked_now"] == ["irradiance_indirect"]   # bounce light only
    _recoloured(stage, stage, "Light", "emissiveColor", (9.0, 9.0, 9.0))
    assert run(stage).metadata["baked_now"] == ["irradiance_direct", "irradiance_indirect",
                                                "emission"]


def test_stage_attributes_and_settings_round_trip(usda):
    backend = BakeBackend()
    settings = backend.settings_for("high")
    assert BakeSettings.from_dict(settings.to_dict()) == settings
    with pytest.raises(SettingsError):
        backend.settings_for("low", bounces=7)
    with pytest.raises(SettingsError):
        BakeSettings.from_dict({"texel_density": 3})
    path = usda(SQUARE_LIGHT + """
def "Render" {
    def RenderSettings "Settings" {
        custom uniform float gipipe:bake:texelsPerUnit = 3.5
        custom uniform int gipipe:bake:aoSamples = 77
    }
}""")
    scene = load_stage(path)
    s = backend.settings_for("low", scene)
    assert (s.texels_per_unit, s.ao_samples, s.preset) == (3.5, 77, "low")


# --------------------------------------------------------------------------------------------
# Against the reference
# --------------------------------------------------------------------------------------------

def test_baked_ao_in_view_matches_the_reference_on_the_cornell_box():
    """RMSE of the default preset's view AO vs the reference's AO <= 0.02 (128 x 128; the
    reference's own noise at 1024 spp, ~0.01, is part of the RMSE; measured 0.0138 against a
    4096-spp reference, and 0.0158 at the stage's 256 x 256 against 2048 spp)."""
    pytest.importorskip("gipipe.backends.mitsuba.reference")
    from gipipe.render import render_scene

    scene = load_stage(STAGES / "cornell_box.usda", resolution=(128, 128))
    scene.effects = EffectPlan(frozenset({"ao"}), "authored")
    reference = render_scene(scene, "reference", "default", spp=1024, cache_dir="off")
    baked = render_scene(scene, "bake", "default")
    error = baked.aovs["ao"].data - reference.aovs["ao"].data
    rmse = float(np.sqrt(np.mean(error ** 2)))
    print(f"cornell AO RMSE bake(default) vs reference(1024 spp): {rmse:.4f}; reference noise "
          f"{float(np.sqrt(reference.aovs['ao'].variance.mean())):.4f}")
    assert rmse <= 0.02


def test_bilateral_denoise_cuts_the_error_without_bias(tmp_path):
    """Denoising measured both ways against the analytic (h - delta)^2 / R^2 between the
    parallel planes: the per-texel RMSE must drop at least 2x, the pooled mean stay within
    3 SE, and the reported variance must shrink with it."""
    scene = load_stage(STAGES / "parallel_planes.usda")
    expected = ((1.0 - rays_offset_world(scene)) / scene.ao_radius) ** 2
    errors = {}
    for mode in ("off", "bilateral"):
        lightmaps = bake_lightmaps(scene, BakeSettings(**SMALL, denoise=mode), ["ao"])
        p, values, variance = texels(lightmaps, "ao")
        # Away from the plane edges by R plus the filter's reach (which blurs the real step).
        reach = 2.0 + (atlas_mod.DENOISE_RADIUS + 1) / lightmaps.atlas.texels_per_unit
        inner = (np.abs(p[:, 0]) < 100 - reach) & (np.abs(p[:, 2]) < 100 - reach)
        errors[mode] = (float(np.sqrt(np.mean((values[inner] - expected) ** 2))),
                        float(np.mean(values[inner]) - expected),
                        float(np.sqrt(np.mean(variance[inner]))))
    print(f"denoise: (rmse, bias, reported sigma) {errors}")
    (rmse_off, _, sigma_off), (rmse_on, bias_on, sigma_on) = errors["off"], errors["bilateral"]
    assert rmse_on <= rmse_off / 2
    assert abs(bias_on) <= 3 * math.sqrt(expected * (1 - expected) / SMALL["ao_samples"] / 1000)
    assert sigma_on < sigma_off / 2


# --------------------------------------------------------------------------------------------
# Textured materials in the view
# --------------------------------------------------------------------------------------------

TEXTURED_FLOOR = """
def Material "Checker"
{
    token outputs:surface.connect = </World/Checker/S.outputs:surface>
    def Shader "S"
    {
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor.connect = </World/Checker/Tex.outputs:rgb>
        color3f inputs:emissiveColor.connect = </World/Checker/Glow.outputs:rgb>
        float inputs:roughness = 1
        token outputs:surface
    }
    def Shader "Reader"
    {
        uniform token info:id = "UsdPrimvarReader_float2"
        string inputs:varname = "st"
        float2 outputs:result
    }
    def Shader "Tex"
    {
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @./checker.exr@
        float2 inputs:st.connect = </World/Checker/Reader.outputs:result>
        float3 outputs:rgb
    }
    def Shader "Glow"
    {
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @./glow.exr@
        float2 inputs:st.connect = </World/Checker/Reader.outputs:result>
        float3 outputs:rgb
    }
}
def Mesh "Floor" (prepend apiSchemas = ["MaterialBindingAPI"])
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-3.6, -3.6, 0), (3.6, -3.6, 0), (3.6, 3.6, 0), (-3.6, 3.6, 0)]
    texCoord2f[] primvars:st = [(0, 0), (1, 0), (1, 1), (0, 1)] (interpolation = "vertex")
    uniform token subdivisionScheme = "none"
    rel material:binding = </World/Checker>
}
def DistantLight "Sun"
{
    float inputs:angle = 0
    float inputs:intensity = 3.14159265
}
"""


def write_exr(path: Path, pixels: np.ndarray) -> None:
    import OpenImageIO as oiio

    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(w, h, c, "float"))
    assert out.write_image(np.ascontiguousarray(pixels, np.float32))
    out.close()


def test_textured_floor_view_reads_lightmaps_not_material_textures(usda, tmp_path):
    """A lone floor filling the view with a 4x4 checker albedo and a dim emission texture, lit
    by a sun of irradiance pi: the view's AO is exactly 1 (a lone plane) and its direct radiance
    (= the albedo) matches the reference's within 6% per checker cell and 2% over the eight
    cells of one albedo (both are Monte Carlo: 64 spp, the default bake; measured 4.4% and
    under 1%). When the material textures landed on the lightmaps' texture units the
    AO showed the checker and direct was albedo^2 / pi times the emission texture."""
    pytest.importorskip("gipipe.backends.mitsuba.reference")
    from gipipe.render import render_scene

    cells = (np.indices((64, 64)) // 16).sum(axis=0) % 2      # 4x4 cells of 16x16 texels
    checker = np.where(cells[..., None] == 1, [0.8, 0.2, 0.2], [0.1, 0.6, 0.3])
    write_exr(tmp_path / "checker.exr", checker)
    write_exr(tmp_path / "glow.exr", np.full((2, 2, 3), 0.01))
    scene = load_stage(usda(TEXTURED_FLOOR), resolution=(32, 32))
    scene.effects = EffectPlan(frozenset({"ao", "direct"}), "authored")
    baked = render_scene(scene, "bake", "default")
    reference = render_scene(scene, "reference", "default", spp=64, cache_dir="off")
    ao = baked.aovs["ao"].data
    print(f"bake AO on the lone textured floor: min {ao.min():.4f} max {ao.max():.4f}")
    assert np.all(np.abs(ao - 1.0) < 1e-6)
    mine, theirs = baked.aovs["direct"].data, reference.aovs["direct"].data
    # Cell means (8x8-pixel blocks of the 32x32 view, 1-pixel margins left out: the texture's
    # filtering differs at cell borders between the raster and the path tracer).
    def cells_of(image):
        blocks = image.reshape(4, 8, 4, 8, 3)[:, 1:-1, :, 1:-1]
        return blocks.mean(axis=(1, 3))
    relative = np.abs(cells_of(mine) / cells_of(theirs) - 1.0)
    red = cells.reshape(4, 16, 4, 16)[:, 0, :, 0] == 1
    pooled = [abs(cells_of(mine)[m].mean() / cells_of(theirs)[m].mean() - 1) for m in (red, ~red)]
    print(f"bake direct vs reference: max relative error per cell {relative.max():.4f}, "
          f"pooled per albedo {max(pooled):.4f}")
    assert relative.max() <= 0.06 and max(pooled) <= 0.02


# --------------------------------------------------------------------------------------------
# A production asset against the reference
# --------------------------------------------------------------------------------------------

def real_asset(*parts: str) -> Path:
    """A file under the external scenes' ``real/`` folder; the test is skipped without it."""
    from conftest import external_root

    root = external_root()
    path = root.joinpath("real", *parts) if root else None
    if path is None or not path.is_file():
        pytest.skip(f"no external real/{'/'.join(parts)}: set GIPIPE_EXTERNAL_SCENES or "
                    "../shared/external")
    return path


def _block_means(image: np.ndarray, by: int, bx: int) -> np.ndarray:
    """(H / by, W / bx, c) means of by x bx pixel blocks."""
    h, w = image.shape[:2]
    return image.reshape(h // by, by, w // bx, bx, -1).mean(axis=(1, 3))


def test_bake_agrees_with_the_reference_on_a_textured_asset():
    """McUsd (23 textured blocks: albedo, normal maps, cutouts, textured lava emission, a sun and
    a textured dome) at 48 x 27 px against the reference (64 spp, Lambertian materials, which
    is what the bake shades). Tolerances: AO image mean within 1% and every 8 x 9-pixel block
    mean within 6% (measured 0.06% and 4.0%); beauty's luminance mean within 6% (measured
    -4.4%) and its median block within 10% (6.0%; single blocks reach 24%, where shadows are
    sharper than a texel of this small bake). Before the view re-shaded the direct light with
    the normal maps (and the G-buffer's albedo carried the filtered map's length) the bake's
    beauty read 6.3% brighter: the reference shades every sample's bumpy normal. The -4.4% is
    the bake's approximation of normal-mapped light (a filtered normal and a dominant direction
    per pixel): it read -1.9% while the reference's normal maps went through Mitsuba's own
    normalmap, whose flip and terminator term moved them (reference beauty 0.4244, now 0.4361; its
    direct light is Lambert with the mapped normal to 1e-5, tests/test_normal_maps.py)."""
    pytest.importorskip("gipipe.backends.mitsuba.reference")
    from gipipe.render import render_scene

    scene = load_stage(real_asset("McUsd", "McUsd.usda"), resolution=(48, 27))
    assert any(m.normal_texture is not None for m in scene.materials)
    assert any(m.diffuse_texture is not None for m in scene.materials)
    scene.effects = EffectPlan(frozenset({"ao", "direct", "indirect", "emission"}), "authored")
    reference = render_scene(scene, "reference", "default", spp=64, cache_dir="off",
                             materials="diffuse")
    baked = render_scene(scene, "bake", "low", texels_per_diagonal=64.0, ao_samples=64,
                         light_samples=16, indirect_samples=16, bounces=3, frames=1)
    luminance = np.array([0.2126, 0.7152, 0.0722])
    ao, ao_ref = baked.aovs["ao"].data, reference.aovs["ao"].data
    ao_blocks = np.abs(_block_means(ao, 9, 8) / _block_means(ao_ref, 9, 8) - 1)
    mine = baked.aovs["beauty"].data @ luminance
    theirs = reference.aovs["beauty"].data @ luminance
    blocks = np.abs(_block_means(mine, 9, 8) / np.maximum(_block_means(theirs, 9, 8), 1e-6) - 1)
    print(f"McUsd bake vs reference: AO mean {ao.mean():.4f} / {ao_ref.mean():.4f}, worst "
          f"block {ao_blocks.max():.4f}; beauty luminance mean {mine.mean():.4f} / "
          f"{theirs.mean():.4f} ({mine.mean() / theirs.mean() - 1:+.4f}), blocks median "
          f"{np.median(blocks):.4f} max {blocks.max():.4f}")
    assert abs(ao.mean() / ao_ref.mean() - 1) <= 0.01
    assert ao_blocks.max() <= 0.06
    assert abs(mine.mean() / theirs.mean() - 1) <= 0.06
    assert np.median(blocks) <= 0.10


# The Teapot asset (real/Teapot) places no light and no camera. Its Fancy model variant is the
# textured one (PorcelainFlowers: a 2k diffuse texture, roughness/metallic from a second map);
# a user selects it by referencing the asset, adds a sun and a sky, and frames it with
# ``gipipe configure --frame``. The sun's angle 0 gives the hardest shadows the bake must hold.
FANCY_TEAPOT = """#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
)
def Xform "World"
{
    def "Teapot" (
        prepend references = @TEAPOT@</Teapot>
        variants = {
            string modelVariant = "Fancy"
        }
    )
    {
    }
    def DistantLight "Sun"
    {
        float inputs:angle = 0
        float inputs:intensity = 3.14159265
        float3 xformOp:rotateXYZ = (-50, 30, 0)
        uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
    }
    def DomeLight "Sky"
    {
        float inputs:intensity = 0.5
    }
}
"""


def test_bake_agrees_with_the_reference_on_the_textured_teapot(tmp_path):
    """The Teapot's Fancy variant (its diffuse texture read), lit by a sun and a uniform sky
    and framed by ``configure --frame``, at 96 x 54 px (the teapot covers ~1370 pixels) against
    the reference (64 spp, Lambertian materials, what the bake shades), over the pixels that see
    the teapot. Tolerances: AO mean within 2% (measured -0.7%), beauty's luminance mean within
    4% (measured -1.0%), and the median of 6 x 6-pixel blocks at least half on the teapot within
    10% (measured 2.0%, worst of its 35 blocks 8.9%: the edges and the sun shadow are sharper
    than a texel of this small bake). Measured with the frame fitted to the teapot's corners;
    the bounding-sphere frame it replaced left ~340 pixels and 10 blocks, with -0.8%, -1.0%,
    2.8% and 9.9%."""
    pytest.importorskip("gipipe.backends.mitsuba.reference")
    from gipipe.configure import configure_stage
    from gipipe.render import render_scene
    from gipipe.scoring.regions import geometry_regions

    teapot = real_asset("Teapot", "Teapot.usd")
    (tmp_path / "fancy.usda").write_text(FANCY_TEAPOT.replace("TEAPOT", str(teapot)))
    layer = configure_stage(tmp_path / "fancy.usda", frame=True,
                            effects=["ao", "direct", "indirect"],
                            into=tmp_path / "fancy_gipipe.usda")
    scene = load_stage(layer, resolution=(96, 54))
    assert any(m.diffuse_texture is not None for m in scene.materials)
    reference = render_scene(scene, "reference", "default", spp=64, cache_dir="off",
                             materials="diffuse")
    baked = render_scene(scene, "bake", "low", texels_per_diagonal=64.0, ao_samples=64,
                         light_samples=16, indirect_samples=16, bounces=3, frames=1)
    teapot_px = geometry_regions(scene)[1]
    assert teapot_px.sum() > 200
    luminance = np.array([0.2126, 0.7152, 0.0722])
    ao = baked.aovs["ao"].data.reshape(teapot_px.shape)
    ao_ref = reference.aovs["ao"].data.reshape(teapot_px.shape)
    mine = baked.aovs["beauty"].data @ luminance
    theirs = reference.aovs["beauty"].data @ luminance
    coverage = _block_means(teapot_px.astype(float), 6, 6)[..., 0]
    on = coverage >= 0.5
    masked = [np.where(teapot_px, image, 0.0) for image in (mine, theirs)]
    block_mine, block_theirs = (_block_means(m, 6, 6)[..., 0][on] for m in masked)
    blocks = np.abs(block_mine / np.maximum(block_theirs, 1e-6) - 1)
    ao_error = ao[teapot_px].mean() / ao_ref[teapot_px].mean() - 1
    beauty_error = mine[teapot_px].mean() / theirs[teapot_px].mean() - 1
    print(f"Fancy Teapot bake vs reference over {teapot_px.sum()} px: AO mean "
          f"{ao[teapot_px].mean():.4f} / {ao_ref[teapot_px].mean():.4f} ({ao_error:+.4f}); "
          f"beauty luminance {mine[teapot_px].mean():.4f} / {theirs[teapot_px].mean():.4f} "
          f"({beauty_error:+.4f}); {on.sum()} blocks, median {np.median(blocks):.4f} "
          f"max {blocks.max():.4f}")
    assert abs(ao_error) <= 0.02
    assert abs(beauty_error) <= 0.04
    assert np.median(blocks) <= 0.10
