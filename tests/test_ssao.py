"""The ``ssao`` backend: settings, and the hard cases on small analytic stages.

Every render is real (moderngl on llvmpipe here), 48-96 px. Tolerances are stated per test:
``EPS`` stands for "exactly unoccluded" (float32 positions; the sphere method's cosine bias of
0.05 and the hemisphere's depth bias absorb the rest). Stages are built in code with the helpers
of ``stages/build.py``. The thesis method is checked against a numpy evaluation of its formulas
(``thesis_numpy.py``).
"""
from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import thesis_numpy as tn   # beside this file: the numpy side of the thesis checks

from gipipe.backends.registry import get_backend
from gipipe.scene.effects import EffectPlan
from gipipe.errors import SettingsError
from gipipe.render import render_scene
from gipipe.scene import load_stage

from conftest import registered_backends

# Screen-space AO, and those of it with the depth-aware blur (a blur_depth_threshold setting).
SCREEN_SPACE_AO = registered_backends(lambda b: b.screen_space and "ao" in b.effects)
BLURRED_AO = [n for n in SCREEN_SPACE_AO if "blur_depth_threshold" in
              {f.name for f in dataclasses.fields(get_backend(n).Settings)}]

ROOT = Path(__file__).resolve().parents[1]
EPS = 1e-4
AO_ONLY = EffectPlan(frozenset({"ao"}), "authored")
METHODS = ("default", "hemisphere")      # sphere kernel (thesis formula), Crytek-style hemisphere


def _builders():
    spec = importlib.util.spec_from_file_location("gipipe_stage_build", ROOT / "stages/build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


B = _builders()


def plane_stage(path, angle_deg: float, resolution=(64, 64), clip=(0.01, 1000.0)) -> Path:
    """A 200 x 200 plane (y = 0) seen at ``angle_deg`` from its normal, AO radius 1."""
    stage = B.new_stage(path)
    grey = B.material(stage, "Grey", (0.5, 0.5, 0.5))
    B.grid(stage, "/World/Geometry/Plane", 200.0, 8, 0.0, grey)
    t = math.radians(angle_deg)
    up = (0, 0, -1) if angle_deg < 45 else (0, 1, 0)
    cam = B.camera(stage, "/World/Camera", (0, 4 * math.cos(t), 4 * math.sin(t)), (0, 0, 0),
                   up=up, fov_deg=50, clip=clip)
    B.render_settings(stage, cam, resolution, effects=["ao"], ao_radius=1.0)
    stage.GetRootLayer().Save()
    return Path(path)


def wall_stage(path, gap: float, radius: float = 0.5, clip=(0.1, 100.0), resolution=(64, 64)):
    """A wall (z = 0, facing +z) and a 1 x 1 occluder quad ``gap`` in front of it; camera on +z."""
    stage = B.new_stage(path)
    grey = B.material(stage, "Grey", (0.5, 0.5, 0.5))
    B.quad(stage, "/World/Geometry/Wall", [(-10, -10, 0), (10, -10, 0), (10, 10, 0), (-10, 10, 0)],
           grey)
    B.quad(stage, "/World/Geometry/Occluder", [(-0.5, -0.5, gap), (0.5, -0.5, gap),
                                               (0.5, 0.5, gap), (-0.5, 0.5, gap)], grey)
    cam = B.camera(stage, "/World/Camera", (0, 0, 6), (0, 0, 0), fov_deg=40, clip=clip)
    B.render_settings(stage, cam, resolution, effects=["ao"], ao_radius=radius)
    stage.GetRootLayer().Save()
    return Path(path)


def symmetric_stage(path, resolution) -> Path:
    """Floor, a centred box and a back wall, camera on the symmetry plane x = 0."""
    stage = B.new_stage(path)
    grey = B.material(stage, "Grey", (0.5, 0.5, 0.5))
    B.grid(stage, "/World/Geometry/Floor", 20.0, 4, 0.0, grey)
    B.box(stage, "/World/Geometry/Box", (0, 0.4, 0), (0.8, 0.8, 0.8), 0.0, grey)
    B.quad(stage, "/World/Geometry/Wall", [(-10, 0, -1), (10, 0, -1), (10, 5, -1), (-10, 5, -1)],
           grey)
    cam = B.camera(stage, "/World/Camera", (0, 1.5, 3), (0, 0.3, 0), fov_deg=50,
                   aspect=resolution[0] / resolution[1], clip=(0.05, 100.0))
    B.render_settings(stage, cam, resolution, effects=["ao"], ao_radius=0.5)
    stage.GetRootLayer().Save()
    return Path(path)


def ao_of(scene, preset="default", backend="ssao", **overrides) -> np.ndarray:
    overrides = {"frames": 1, "warmup": 0, **overrides}     # one frame: tests time nothing
    result = render_scene(scene, backend, preset, **overrides)
    ao = result.aovs["ao"].data
    assert ao.shape == (scene.camera.height, scene.camera.width)
    assert np.all(np.isfinite(ao)) and ao.min() >= 0.0 and ao.max() <= 1.0 + 1e-6
    return ao


def wall_pixels(scene, depth: float) -> np.ndarray:
    from gipipe.backends.gl.gbuffer import render_gbuffer

    gbuffer = render_gbuffer(scene)
    try:
        return np.abs(gbuffer.read("depth")[..., 0] - depth) < 1e-3
    finally:
        gbuffer.release()


# --------------------------------------------------------------------------------------------
# Settings and presets
# --------------------------------------------------------------------------------------------

def test_settings_reject_unknown_keys_and_round_trip():
    backend = get_backend("ssao")
    with pytest.raises(SettingsError, match="unknown setting"):
        backend.settings_for("default", samplez=8)
    with pytest.raises(SettingsError, match="samples"):
        backend.settings_for("default", samples=65)
    with pytest.raises(SettingsError, match="method"):
        backend.settings_for("default", method="hbao")
    with pytest.raises(SettingsError, match="blur"):
        backend.settings_for("default", blur=5)
    for bad in ({"falloff_units": "metres"}, {"offscreen": "wrap"}, {"time": -1.0},
                {"noise": "blue"}, {"blur_kind": "box"}, {"time": float("nan")}):
        with pytest.raises(SettingsError, match=next(iter(bad))):
            backend.settings_for("default", **bad)
    for preset in ("default", "low", "medium", "high", "ultra", "hemisphere"):
        settings = backend.settings_for(preset)
        assert type(settings).from_dict(settings.to_dict()) == settings
    assert backend.settings_for("low").samples < backend.settings_for("ultra").samples


def test_stage_attributes_and_radius(tmp_path):
    path = plane_stage(tmp_path / "p.usda", 30.0)
    from pxr import Sdf, Usd

    stage = Usd.Stage.Open(str(path))
    prim = stage.GetPrimAtPath("/World/Render/Settings")
    prim.CreateAttribute("gipipe:ssao:samples", Sdf.ValueTypeNames.Int).Set(12)
    prim.CreateAttribute("gipipe:ssao:blurRadius", Sdf.ValueTypeNames.Int).Set(2)
    stage.GetRootLayer().Save()
    scene = load_stage(path)
    settings = get_backend("ssao").settings_for("default", scene)
    assert (settings.samples, settings.blur_radius) == (12, 2)
    result = render_scene(scene, "ssao", "default", frames=1, warmup=0)
    assert "AO radius 1 world units" in result.log[0]    # from gipipe:ao:radius
    assert result.preset == "default"


# --------------------------------------------------------------------------------------------
# Hard cases every real-time backend must get right
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("angle", [0.0, 30.0, 60.0, 75.0, 85.0])
def test_lone_plane_is_unoccluded_at_every_angle(tmp_path, angle):
    """No self-occlusion banding: AO >= 1 - eps everywhere, full and half resolution."""
    scene = load_stage(plane_stage(tmp_path / "plane.usda", angle))
    for preset in METHODS:
        for downsampling in (0, 1):
            ao = ao_of(scene, preset, downsampling=downsampling)
            assert ao.min() >= 1.0 - EPS, (angle, preset, downsampling, ao.min())


def test_builtin_lone_plane_stage():
    scene = load_stage(ROOT / "stages/lone_plane.usda", resolution=(65, 64))
    for preset in ("low", "medium", "hemisphere"):
        assert ao_of(scene, preset).min() >= 1.0 - EPS


def test_plane_filling_the_screen_has_no_dark_border(tmp_path):
    """Samples that leave the image must not read as occluders: border mean == inside mean."""
    scene = load_stage(plane_stage(tmp_path / "plane.usda", 20.0, resolution=(72, 64)))
    for preset in METHODS:
        ao = ao_of(scene, preset, blur=0)
        border = np.concatenate([ao[:4].ravel(), ao[-4:].ravel(), ao[:, :4].ravel(),
                                 ao[:, -4:].ravel()])
        inside = ao[8:-8, 8:-8]
        assert abs(border.mean() - inside.mean()) <= EPS, preset


def test_occluder_beyond_the_radius_casts_no_halo(tmp_path):
    """An occluder 3 radii in front of a wall leaves the wall at AO 1; at 0.3 radii it darkens
    it (the control, unblurred: the same test detects a halo)."""
    radius = 0.5
    far = load_stage(wall_stage(tmp_path / "far.usda", gap=3 * radius, radius=radius))
    near = load_stage(wall_stage(tmp_path / "near.usda", gap=0.3 * radius, radius=radius))
    wall_far, wall_near = wall_pixels(far, 6.0), wall_pixels(near, 6.0)
    assert wall_far.sum() > 1000 and wall_near.sum() > 1000
    for preset in METHODS:
        for downsampling in (0, 1):
            ao = ao_of(far, preset, downsampling=downsampling)
            assert ao[wall_far].min() >= 1.0 - EPS, (preset, downsampling)
        assert ao_of(near, preset, blur=0)[wall_near].min() < 0.95, preset


def test_thesis_switches_of_the_sphere_method(tmp_path):
    """Each switch that puts one thesis behaviour back into the sphere method does what it says:
    without the cut at the radius the occluder 3 radii in front of the wall casts its halo;
    the falloff in world units is the one in radii exactly when the radius is 1 and not at 0.5;
    clamped off-screen samples change the image (only where samples leave it); the thesis' hash
    kernel replaces the tile noise and follows ``time``."""
    radius = 0.5
    far = load_stage(wall_stage(tmp_path / "far.usda", gap=3 * radius, radius=radius))
    wall = wall_pixels(far, 6.0)
    assert ao_of(far, blur=0)[wall].min() >= 1.0 - EPS
    assert ao_of(far, blur=0, cut_at_radius=False)[wall].min() < 0.99
    cornell = load_stage(ROOT / "stages/cornell_box.usda", resolution=(32, 32))
    radii = ao_of(cornell, blur=0)
    assert not np.array_equal(ao_of(cornell, blur=0, falloff_units="world"), radii)
    np.testing.assert_array_equal(ao_of(cornell, blur=0, radius=1.0, falloff_units="world"),
                                  ao_of(cornell, blur=0, radius=1.0))
    assert not np.array_equal(ao_of(cornell, blur=0, offscreen="clamp"), radii)
    hashed = ao_of(cornell, blur=0, noise="hash")
    assert not np.array_equal(hashed, radii)
    assert not np.array_equal(ao_of(cornell, blur=0, noise="hash", time=1.0), hashed)


@pytest.mark.parametrize("width", [63, 64])
def test_symmetric_scene_gives_mirror_symmetric_ao(tmp_path, width):
    """Odd and even widths: ao == ao mirrored left-right (float summation order aside)."""
    scene = load_stage(symmetric_stage(tmp_path / "sym.usda", (width, 48)))
    presets = [("default", {}), ("hemisphere", {})]
    if width % 2 == 0:
        presets.append(("default", {"downsampling": 1}))
    for preset, overrides in presets:
        ao = ao_of(scene, preset, **overrides)
        assert ao.min() < 0.95                         # there is occlusion to be symmetric
        assert np.abs(ao - ao[:, ::-1]).max() <= 2e-3, (preset, overrides)


def test_huge_clip_range_changes_nothing(tmp_path):
    """Clip [1, 1e7] (real assets): no NaN/Inf and the same AO as with clip [0.1, 100]."""
    tight = load_stage(wall_stage(tmp_path / "tight.usda", gap=0.15, clip=(0.1, 100.0)))
    huge = load_stage(wall_stage(tmp_path / "huge.usda", gap=0.15, clip=(1.0, 1e7)))
    for preset in METHODS:
        for blur in (0, 1):
            a, b = ao_of(tight, preset, blur=blur), ao_of(huge, preset, blur=blur)
            assert np.abs(a - b).max() <= 1e-3, (preset, blur)
        assert a.min() < 0.98 and ao_of(tight, preset, blur=0).min() < 0.95


def test_corner_is_darker_than_open_floor():
    """The wall foot: occlusion appears at the foot and nowhere on the open floor far from it."""
    scene = load_stage(ROOT / "stages/wall_foot.usda", resolution=(64, 64))
    from gipipe.backends.gl.gbuffer import render_gbuffer

    gbuffer = render_gbuffer(scene)
    normal = gbuffer.read("normal")
    gbuffer.release()
    floor = normal[..., 1] > 0.7
    for preset in METHODS:
        ao = ao_of(scene, preset)
        column = ao[:, 32]
        assert column.min() < 0.9
        assert ao[floor][-200:].min() >= 1.0 - EPS     # bottom rows: floor > 0.5 from the wall


def test_no_nan_on_builtin_stages():
    for name in ("cornell_box", "hallway", "window_interior", "forest", "parallel_planes"):
        scene = load_stage(ROOT / f"stages/{name}.usda", resolution=(48, 40))
        for preset in ("low", "hemisphere"):
            ao = render_scene(scene, "ssao", preset, frames=1, warmup=0).aovs["ao"].data
            assert np.all(np.isfinite(ao)) and 0.0 <= ao.min() <= ao.max() <= 1.0 + 1e-6


def test_deterministic_bit_identical(tmp_path):
    scene = load_stage(symmetric_stage(tmp_path / "sym.usda", (48, 40)))
    for preset in ("default", "low", "hemisphere"):
        assert np.array_equal(ao_of(scene, preset), ao_of(scene, preset)), preset
    # ... and the seed is what makes it so: another seed gives another noise pattern.
    assert not np.array_equal(ao_of(scene, blur=0), ao_of(scene, blur=0, seed=7))


def test_blur_is_geometry_aware_and_reduces_noise(tmp_path):
    scene = load_stage(symmetric_stage(tmp_path / "sym.usda", (64, 48)))
    raw, blurred = ao_of(scene, blur=0), ao_of(scene, blur=2)
    # Noise: the pixel-to-pixel differences shrink.
    assert np.abs(np.diff(blurred, axis=1)).mean() < 0.7 * np.abs(np.diff(raw, axis=1)).mean()
    # Edges: an occluder 0.5 in front of a wall (radius 1) darkens the wall around it, but its
    # own face (AO 1) keeps AO 1 after the blur: depth rejection (0.2) keeps the wall out.
    edge = load_stage(wall_stage(tmp_path / "edge.usda", gap=0.5, radius=1.0))
    face = wall_pixels(edge, 5.5)
    for preset in METHODS:
        ao = ao_of(edge, preset, blur=2)
        assert ao[wall_pixels(edge, 6.0)].min() < 0.95
        assert ao[face].min() >= 1.0 - EPS, preset


def test_only_the_plan_is_computed_and_timed(tmp_path):
    scene = load_stage(plane_stage(tmp_path / "plane.usda", 45.0))
    backend = get_backend("ssao")
    result = backend.render(scene, backend.settings_for("medium", scene, frames=3, warmup=1),
                            AO_ONLY)
    assert set(result.aovs) == {"ao"}
    assert {"gbuffer", "ao", "blur"} <= set(result.timings_ms)
    assert not {"shadow", "direct", "composite"} & set(result.timings_ms)
    assert all(v > 0 for v in result.timings_ms.values())
    assert result.clock in ("wall", "gpu-timer-query")
    assert result.preset == "medium"
    low = backend.render(scene, backend.settings_for("low", scene, frames=1, warmup=0), AO_ONLY)
    assert {"downsample", "upsample"} <= set(low.timings_ms)


def test_beauty_is_the_original_times_ao():
    """Composition (thesis 3.3.5): beauty = (direct + emission) x ao on a scene without a dome."""
    pytest.importorskip("gipipe.backends.gl.raster")
    scene = load_stage(ROOT / "stages/cornell_box.usda", resolution=(48, 48))
    result = render_scene(scene, "ssao", "default", frames=1, warmup=0)
    assert {"ao", "direct", "emission", "beauty"} <= set(result.aovs)
    ao = result.aovs["ao"].data[..., None]
    original = result.aovs["direct"].data + result.aovs["emission"].data
    np.testing.assert_allclose(result.aovs["beauty"].data, original * ao, rtol=1e-5, atol=1e-6)
    assert ao.min() < 0.9                         # the box corners are occluded


# --------------------------------------------------------------------------------------------
# Scale invariance of the blur, and the [1, 1e7] clip range of stages/hard/depth_range.usda
# --------------------------------------------------------------------------------------------

def scaled_cornell(path, scale: float) -> Path:
    import sys

    sys.path.insert(0, str(ROOT / "stages"))
    from hard_cases import build_cornell

    build_cornell(path, scale=scale, resolution=(32, 32), effects=["ao"])
    return Path(path)


def test_blur_depth_threshold_scales_with_the_stage(tmp_path):
    """The blur's depth threshold is in AO radii, so the Cornell box at scale 1e-3 and 1e3 (AO
    radius and clip range scaled alike) blurs as at scale 1. Measured: mean |dAO| at most 0.0046
    over these renders (hbao at half resolution at scale 1e-3; 0.0030 there without any blur:
    its samples snap to texels, and float32 rounding moves a few across a texel boundary), at
    most 0.0020 for the others (tolerance 0.006). The control: the thesis' 0.2 in
    world units (0.2 / radius radii) at scale 1e-3 keeps every neighbour, mean |dAO| 0.0115 (full
    resolution) and 0.0104 (half), so the comparison does detect a threshold that fails to scale
    (at 1e3, where it rejects every neighbour, the difference is smaller: 0.0008 and 0.0025)."""
    unit = load_stage(scaled_cornell(tmp_path / "unit.usda", 1.0))
    for scale in (1e-3, 1e3):
        scene = load_stage(scaled_cornell(tmp_path / f"s{scale:g}.usda", scale))
        for backend in BLURRED_AO:
            for downsampling in (0, 1):
                base = ao_of(unit, backend=backend, blur=2, downsampling=downsampling)
                ao = ao_of(scene, backend=backend, blur=2, downsampling=downsampling)
                assert np.abs(ao - base).mean() <= 6e-3, (scale, backend, downsampling)
    tiny = load_stage(scaled_cornell(tmp_path / "s0.001.usda", 1e-3))
    for downsampling in (0, 1):
        world_units = 0.2 / tiny.ao_radius          # the old convention, as a control
        ao = ao_of(tiny, blur=2, downsampling=downsampling, blur_depth_threshold=world_units)
        base = ao_of(unit, blur=2, downsampling=downsampling)
        assert np.abs(ao - base).mean() > 8e-3, downsampling


def clip_variant(path, clip=None, drop_far=False) -> Path:
    """stages/hard/depth_range.usda copied to ``path``, with another clip range or without the
    far box (a 1e6-unit box 3e6 units away, far beyond the 0.5 AO radius)."""
    from pxr import Gf, Sdf, Usd, UsdGeom

    source = Sdf.Layer.FindOrOpen(str(ROOT / "stages/hard/depth_range.usda"))
    source.Export(str(path))
    stage = Usd.Stage.Open(str(path))
    if clip is not None:
        UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera")).GetClippingRangeAttr().Set(
            Gf.Vec2f(*clip))
    if drop_far:
        stage.RemovePrim("/World/Geometry/Far")
    stage.GetRootLayer().Save()
    return Path(path)


def near_region(scene):
    """(near, top, front, foot, upper) masks of stages/hard/depth_range.usda's near box and floor
    (view depth < 10): its top face, its front face (view normal (0.66, 0, 0.75)), and the front
    face's bottom and top fifths."""
    from gipipe.backends.gl.gbuffer import render_gbuffer

    gbuffer = render_gbuffer(scene)
    depth, normal = gbuffer.read("depth")[..., 0], gbuffer.read("normal")
    position = gbuffer.read("position")
    gbuffer.release()
    near = (depth > 0) & (depth < 10)
    box = near & (position[..., 1] > -0.64)           # above the floor (y = -0.65)
    front = box & (normal[..., 0] > 0.5)
    return (near, box & (normal[..., 1] > 0.9), front, front & (position[..., 1] < -0.55),
            front & (position[..., 1] > -0.25))


@pytest.mark.parametrize("backend", SCREEN_SPACE_AO)
def test_depth_range_clip_changes_nothing_and_the_near_box_is_right(tmp_path, backend):
    """clip [1, 1e7] (stages/hard/depth_range.usda) gives the near box and its floor exactly the
    AO of clip [0.5, 20]: depth is stored as float32 view depth, whatever the far plane.

    The near box's front face does darken towards its foot, and rightly: it stands on the floor,
    with the AO radius (0.5) as tall as the box. An independent ray cast (numpy, 4000 cosine rays
    against the stage's triangles) gives AO 0.53, 0.61, 0.80, 0.98 at 0.02, 0.1, 0.25, 0.45 above
    the floor at the face's middle; the reference backend's 1.000 on that whole face (and on the
    floor in front of it) is a defect of the reference. So: top face AO 1 (nothing above it),
    front face darker at its foot than at its top."""
    huge = load_stage(ROOT / "stages/hard/depth_range.usda")
    tight = load_stage(clip_variant(tmp_path / "tight.usda", clip=(0.5, 20.0)))
    a, b = ao_of(huge, backend=backend), ao_of(tight, backend=backend)
    near, top, front, foot, upper = near_region(huge)
    assert near.sum() > 1500 and top.sum() > 10 and front.sum() > 300
    assert np.abs(a - b)[near].max() <= 1e-5, np.abs(a - b)[near].max()
    # 1e-3, not EPS: ssdo measures 0.99981 there; the top quad's two triangles are not quite
    # coplanar after the G-buffer's float32 cast.
    assert a[top].min() >= 1.0 - 1e-3, a[top].min()
    assert a[foot].mean() < 0.95 and a[upper].mean() > a[foot].mean() + 0.03, (a[foot].mean(),
                                                                        a[upper].mean())


def test_depth_range_far_box_does_not_move_the_near_box(tmp_path):
    """The far box (1e6 units, 3e6 away, far beyond the AO radius) cannot change the near box's
    AO: removing it must leave the near region as it is (float32 rounding aside). This held
    only once the G-buffer's frame became camera-relative (gipipe/backends/gl/gbuffer.py): with
    the scene recentred on its bounds and divided by its diagonal (4.4e6) the near box's
    vertices moved by up to 0.06 world units (AO radius 0.5)."""
    huge = load_stage(ROOT / "stages/hard/depth_range.usda")
    alone = load_stage(clip_variant(tmp_path / "alone.usda", drop_far=True))
    near = near_region(huge)[0] & near_region(alone)[0]
    for backend in SCREEN_SPACE_AO:
        a, b = ao_of(huge, backend=backend), ao_of(alone, backend=backend)
        assert np.abs(a - b)[near].max() <= 1e-3, (backend, np.abs(a - b)[near].max())


# --------------------------------------------------------------------------------------------
# The thesis' SSAO exactly (method "thesis"): against a numpy evaluation of the same formulas
# --------------------------------------------------------------------------------------------

# Float32 rounding: the GPU and numpy evaluate the same float32 expressions, in an order that
# may differ by a fused multiply-add; 16 terms of size <= 1 then agree to a few ulp of 1
# (observed: 2.4e-7 before the blur, 1.8e-7 after it, 1.9e-6 on beauty values up to 18).
THESIS_ATOL = 5e-6


@pytest.fixture(scope="module")
def cornell_small():
    return load_stage(ROOT / "stages/cornell_box.usda", resolution=(40, 32))


def test_thesis_preset_is_the_scripts_defaults():
    settings = get_backend("ssao").settings_for("thesis")
    assert (settings.method, settings.samples, settings.radius, settings.bias, settings.power,
            settings.blur, settings.downsampling, settings.debug) == \
        ("thesis", 16, 0.3, 0.6, 1.0, 2, 0, False)
    assert type(settings).from_dict(settings.to_dict()) == settings
    with pytest.raises(SettingsError, match="downsampling"):   # the script offers 0..1
        get_backend("ssao").settings_for("thesis", downsampling=2)


@pytest.mark.parametrize("downsampling", [0, 1])
def test_thesis_ssao_matches_numpy_before_and_after_the_blur(cornell_small, downsampling):
    """Raw AO, blurred AO, composed AO and beauty, per pixel, against thesis_numpy given the
    GPU's kernel, within float32 rounding before and after the blur (full-resolution blur
    targets, and targets at w >> 1 read back bilinearly)."""
    settings, g, out, kernel = tn.run_thesis_passes(cornell_small, "ssao", lit=True,
                                          downsampling=downsampling)
    # The kernel is the thesis' one: lengths lerp(0.1, 1, (j/N)^2), in the normal's hemisphere.
    geometry = g.depth > 0
    count = settings.samples
    lengths = np.linalg.norm(kernel, axis=-1)[:, geometry]
    expected = 0.1 + 0.9 * (np.arange(count) / count) ** 2
    np.testing.assert_allclose(lengths, np.broadcast_to(expected[:, None], lengths.shape),
                               rtol=1e-5)
    assert np.all(np.einsum("jpc,pc->jp", kernel[:, geometry], g.normal[geometry]) >= -1e-6)

    raw = tn.thesis_ssao(g, kernel, settings.radius, settings.bias, settings.power)
    np.testing.assert_allclose(out["raw"][..., 0], raw, atol=THESIS_ATOL, rtol=0)
    assert raw[geometry].min() < 0.95        # the box's corners are occluded: not a trivial 1
    blurred = tn.thesis_blur(g, out["raw"], settings.blur, settings.downsampling)
    assert blurred.shape[:2] == (32 >> downsampling, 40 >> downsampling)
    np.testing.assert_allclose(out["blurred"], blurred, atol=THESIS_ATOL, rtol=0)
    assert np.abs(blurred[..., 0] - out["raw"][..., 0][::1 << downsampling, ::1 << downsampling]
                  ).max() > 1e-3 if downsampling == 0 else True   # the blur did something
    beauty, ao = tn.thesis_composite(g, out["blurred"], ssdo=False)
    np.testing.assert_allclose(out["ao"][..., 0], ao, atol=THESIS_ATOL, rtol=0)
    np.testing.assert_allclose(out["beauty"][..., :3], beauty, atol=THESIS_ATOL, rtol=1e-5)


def test_thesis_hash_kernel_is_uniform_and_follows_the_time(tmp_path):
    """The GPU's hash kernel on a plane facing the camera (n = +z): the flipped sphere points
    are uniform over the hemisphere, i.e. n . w uniform in [0, 1] (Archimedes) and the azimuth
    uniform in [0, 2 pi). Chi-square over 16 bins of 40 x 40 x 16 = 25600 directions each,
    accepted below the 99.9 % quantile of chi2(15) = 37.7. Another ``time`` gives another
    pattern; the same time the same one, bit for bit."""
    stage = B.new_stage(tmp_path / "facing.usda")
    grey = B.material(stage, "Grey", (0.5, 0.5, 0.5))
    B.quad(stage, "/World/Geometry/Wall",
           [(-50, -50, 0), (50, -50, 0), (50, 50, 0), (-50, 50, 0)], grey)
    cam = B.camera(stage, "/World/Camera", (0, 0, 4), (0, 0, 0), fov_deg=40, clip=(0.1, 100.0))
    B.render_settings(stage, cam, (40, 40), effects=["ao"], ao_radius=0.5)
    stage.GetRootLayer().Save()
    scene = load_stage(tmp_path / "facing.usda")
    _, g, out, kernel = tn.run_thesis_passes(scene, "ssao")
    assert (g.depth > 0).all()
    w = kernel / np.linalg.norm(kernel, axis=-1, keepdims=True)
    cosine = w[..., 2].ravel()
    azimuth = (np.arctan2(w[..., 1], w[..., 0]).ravel() + 2 * np.pi) % (2 * np.pi)
    for values, top in ((cosine, 1.0), (azimuth, 2 * np.pi)):
        counts, _ = np.histogram(values, bins=16, range=(0.0, top))
        expected = values.size / 16
        chi2 = float(np.sum((counts - expected) ** 2 / expected))
        assert chi2 < 37.7, chi2
    assert np.all(out["raw"][..., 0] > 1 - 1e-6)   # a lone plane: no occlusion (bias 0.6)
    _, _, _, again = tn.run_thesis_passes(scene, "ssao")
    _, _, _, later = tn.run_thesis_passes(scene, "ssao", time=1.0)
    assert np.array_equal(kernel, again)
    assert np.mean(np.abs(kernel - later) > 1e-3) > 0.9


def test_thesis_debug_view_and_beauty(cornell_small):
    """beauty = colour x ao; with ``debug`` the debug view, ao alone."""
    plan = EffectPlan(frozenset({"ao", "direct", "emission"}), "authored")
    impl = get_backend("ssao")
    normal = impl.render(cornell_small, impl.settings_for("thesis", cornell_small, frames=1,
                                                          warmup=0), plan)
    debug = impl.render(cornell_small, impl.settings_for("thesis", cornell_small, frames=1,
                                                         warmup=0, debug=True), plan)
    a = {k: v.data for k, v in normal.aovs.items()}
    np.testing.assert_allclose(a["beauty"], (a["direct"] + a["emission"]) * a["ao"][..., None],
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(debug.aovs["beauty"].data,
                                  np.repeat(a["ao"][..., None], 3, -1))
    assert normal.preset == "thesis"


def test_thesis_blur_on_the_sphere_method_matches_numpy():
    """``blur_kind = "thesis"``: the sphere method's unblurred AO through the thesis' blur
    (stride 2) is thesis_numpy's blur of it, per pixel within float32 rounding."""
    from gipipe.backends.gl.gbuffer import render_gbuffer

    scene = load_stage(ROOT / "stages/cornell_box.usda", resolution=(40, 32))
    raw = ao_of(scene, blur=0)[::-1]                       # GL rows
    blurred = ao_of(scene, blur=2, blur_kind="thesis")[::-1]
    gbuffer = render_gbuffer(scene)
    try:
        g = tn.GBufferArrays(gbuffer)
    finally:
        gbuffer.release()
    expected = tn.thesis_blur(g, np.repeat(raw[..., None], 4, -1), 2, 0)[..., 0]
    np.testing.assert_allclose(blurred, expected, atol=THESIS_ATOL, rtol=0)
    assert np.abs(blurred - raw).max() > 1e-3
    with pytest.raises(SettingsError, match="blur_kind"):
        get_backend("ssao").settings_for("default", blur_kind="thesis", downsampling=1)


def test_constants_are_a_pure_function_of_settings_camera_viewport():
    """`ssao_constants` (XeGTAO's split): the uniforms and defines ``ssao.frag.glsl`` sees,
    from the settings, the projection and the AO target's size, without GL."""
    from gipipe.backends.gl.ssao import SSAOSettings, ssao_constants

    projection = np.arange(16, dtype=np.float64).reshape(4, 4)
    s = SSAOSettings(depth_bias=0.1, time=2.0, samples=8, method="hemisphere", noise="hash",
                     falloff_units="world", offscreen="clamp")
    c = ssao_constants(s, projection, (40, 20), radius=0.5)
    again = ssao_constants(s, projection, (40, 20), radius=0.5)
    assert c.uniforms.keys() == again.uniforms.keys()
    assert all(np.array_equal(c.uniforms[k], again.uniforms[k]) for k in c.uniforms)
    assert c.uniforms["u_projection"].dtype == np.float32
    assert np.array_equal(c.uniforms["u_projection"], projection.T)   # GLSL is column-major
    assert c.uniforms["u_size"] == (40, 20) and c.uniforms["u_radius"] == 0.5
    assert c.uniforms["u_depth_bias"] == pytest.approx(0.05)          # a fraction of R
    assert c.uniforms["u_time"] == pytest.approx(0.1)                 # Unity's _Time.x = t / 20
    assert (c.uniforms["u_falloff_world"], c.uniforms["u_offscreen_clamp"],
            c.uniforms["u_cut_at_radius"]) == (1, 1, 1)
    assert c.kernel.shape == (8, 3) and (c.kernel[:, 2] >= 0).all()  # hemisphere: tangent z >= 0
    assert c.defines == {"SAMPLE_COUNT": 8, "SSAO_HEMISPHERE": True, "SSAO_HASH_NOISE": True}
    sphere = ssao_constants(SSAOSettings(samples=8), projection, (40, 20), radius=0.5)
    assert (sphere.kernel[:, 2] < 0).any() and not sphere.defines["SSAO_HEMISPHERE"]
