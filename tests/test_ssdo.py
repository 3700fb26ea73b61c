"""The ``ssdo`` backend: directional occlusion + one bounce (Ritschel et al. 2009).

Real renders (moderngl on llvmpipe), 48-64 px, stages built in code with ``stages/build.py``.
The bounce is checked against an analytic one-bounce answer (a lit wall over an unlit floor,
computed here by Monte Carlo in numpy); SSDO is an approximation, so that test states a
ratio band, wide enough for the screen-space estimator and narrow enough to catch a wrong
factor of pi or of the sender area.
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

ROOT = Path(__file__).resolve().parents[1]
EPS = 1e-4
WALL_ALBEDO, FLOOR_ALBEDO, SUN_IRRADIANCE, RADIUS = 0.8, 0.5, 3.0, 0.5


def _builders():
    spec = importlib.util.spec_from_file_location("gipipe_stage_build", ROOT / "stages/build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


B = _builders()


def lit_wall_stage(path, resolution=(64, 64), dome: float = 0.0) -> Path:
    """A wall (z = 0, facing +z, albedo 0.8) lit head-on by a sun of irradiance 3, over a floor
    (y = 0, albedo 0.5) the sun grazes (cos = 0: no direct light). One bounce lights the floor."""
    from pxr import UsdLux

    stage = B.new_stage(path)
    floor = B.material(stage, "Floor", (FLOOR_ALBEDO,) * 3)
    wall = B.material(stage, "Wall", (WALL_ALBEDO,) * 3)
    B.quad(stage, "/World/Geometry/Floor", [(-10, 0, 20), (10, 0, 20), (10, 0, 0), (-10, 0, 0)],
           floor)
    B.quad(stage, "/World/Geometry/Wall", [(-10, 0, 0), (10, 0, 0), (10, 10, 0), (-10, 10, 0)],
           wall)
    sun = UsdLux.DistantLight.Define(stage, "/World/Lights/Sun")   # travels along -Z
    sun.CreateIntensityAttr(SUN_IRRADIANCE)
    sun.CreateNormalizeAttr(True)
    if dome > 0:
        UsdLux.DomeLight.Define(stage, "/World/Lights/Sky").CreateIntensityAttr(dome)
    cam = B.camera(stage, "/World/Camera", (0, 1.5, 3), (0, 0.2, 0.3), fov_deg=50,
                   clip=(0.05, 100.0))
    B.render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect"],
                      ao_radius=RADIUS)
    stage.GetRootLayer().Save()
    return Path(path)


def plane_stage(path, angle_deg: float, resolution=(64, 64)) -> Path:
    """A lone 200 x 200 plane seen at ``angle_deg`` from its normal, lit by a sun from above."""
    from pxr import UsdLux

    stage = B.new_stage(path)
    grey = B.material(stage, "Grey", (0.5, 0.5, 0.5))
    B.grid(stage, "/World/Geometry/Plane", 200.0, 8, 0.0, grey)
    sun = UsdLux.DistantLight.Define(stage, "/World/Lights/Sun")
    sun.CreateIntensityAttr(2.0)
    B.place(sun, (0, 0, 0), (-90, 0, 0))                          # travels along -Y
    t = math.radians(angle_deg)
    up = (0, 0, -1) if angle_deg < 45 else (0, 1, 0)
    cam = B.camera(stage, "/World/Camera", (0, 4 * math.cos(t), 4 * math.sin(t)), (0, 0, 0),
                   up=up, fov_deg=50, clip=(0.01, 1000.0))
    B.render_settings(stage, cam, resolution, effects=["ao", "direct", "indirect"],
                      ao_radius=1.0)
    stage.GetRootLayer().Save()
    return Path(path)


def render(scene, preset="default", **overrides):
    overrides = {"frames": 1, "warmup": 0, **overrides}     # one frame: tests time nothing
    result = render_scene(scene, "ssdo", preset, **overrides)
    for aov in result.aovs.values():
        assert np.all(np.isfinite(aov.data)), aov.name
    return result


def floor_distance(scene):
    """(floor mask, distance from the wall z) per pixel of the lit-wall stage."""
    from gipipe.backends.gl.gbuffer import render_gbuffer

    gbuffer = render_gbuffer(scene)
    position, normal = gbuffer.read("position"), gbuffer.read("normal")
    world_from_view = np.linalg.inv(gbuffer.view_from_world)
    gbuffer.release()
    world = position[..., :3] @ world_from_view[:3, :3].T + world_from_view[:3, 3]
    floor = (normal[..., 3] > 0) & (np.abs(world[..., 1]) < 1e-3)
    return floor, world[..., 2], world[..., 0]


# --------------------------------------------------------------------------------------------
# Settings and plan
# --------------------------------------------------------------------------------------------

def test_settings_reject_unknown_keys_and_round_trip():
    backend = get_backend("ssdo")
    with pytest.raises(SettingsError, match="unknown setting"):
        backend.settings_for("default", bounce_radius=1.0)
    with pytest.raises(SettingsError, match="sender"):
        backend.settings_for("default", sender="diffuse")
    with pytest.raises(SettingsError, match="downsampling"):
        backend.settings_for("default", downsampling=3)
    with pytest.raises(SettingsError, match="layers=2"):
        backend.settings_for("two-layer", downsampling=1)
    for preset in ("default", "low", "medium", "high", "ultra", "thesis", "thesis-composite",
                   "two-layer"):
        settings = backend.settings_for(preset)
        assert type(settings).from_dict(settings.to_dict()) == settings


def test_ao_only_plan_runs_no_bounce_and_no_light(tmp_path):
    """An AO-only stage: no direct light pass, no bounce loop, only the ao AOV."""
    scene = load_stage(lit_wall_stage(tmp_path / "wall.usda"))
    backend = get_backend("ssdo")
    plan = EffectPlan(frozenset({"ao"}), "authored")
    result = backend.render(scene, backend.settings_for("default", scene, frames=1, warmup=0),
                            plan)
    assert set(result.aovs) == {"ao"}
    assert not {"shadow", "direct", "composite"} & set(result.timings_ms)
    assert any("bounce skipped" in line for line in result.log)
    full = render(scene)
    assert {"ao", "direct", "indirect", "beauty"} <= set(full.aovs)
    assert {"shadow", "direct", "ao", "blur", "composite"} <= set(full.timings_ms)
    assert any("bounce computed" in line for line in full.log)
    # The same AO either way (the two shader variants may round differently in the last bit).
    np.testing.assert_allclose(result.aovs["ao"].data, full.aovs["ao"].data, atol=1e-5)


# --------------------------------------------------------------------------------------------
# The bounce (eq. 2) and the composition
# --------------------------------------------------------------------------------------------

def truncated_one_bounce(x: np.ndarray, radius: float) -> np.ndarray:
    """Floor radiance at distance x from the lit wall from light reflected once by the wall
    within ``radius`` (SSDO's senders are bounded so): rho_f * L_wall * (1/pi) * integral of
    cos over the directions that reach the wall within the radius. Monte Carlo, 2e5 rays."""
    rng = np.random.default_rng(1)
    u1, u2 = rng.random(200_000), rng.random(200_000)
    towards_wall = np.sqrt(u1) * np.sin(2 * np.pi * u2)   # cosine-weighted: -z component
    grid = np.linspace(0.0, radius, 51)
    with np.errstate(divide="ignore"):
        t = np.where(towards_wall < 0, grid[:, None] / -towards_wall[None, :], np.inf)
    fraction = np.mean(t <= radius, axis=1)
    wall_radiance = WALL_ALBEDO * SUN_IRRADIANCE / math.pi
    return FLOOR_ALBEDO * wall_radiance * np.interp(x, grid, fraction, right=0.0)


def test_bounce_matches_the_one_bounce_answer_near_a_lit_wall(tmp_path):
    scene = load_stage(lit_wall_stage(tmp_path / "wall.usda"))
    floor, z, x = floor_distance(scene)
    near = floor & (np.abs(x) < 1.0) & (z < 0.3)
    far = floor & (z > 2 * RADIUS)        # beyond the radius and the blur's reach
    assert near.sum() > 50 and far.sum() > 200
    truth = truncated_one_bounce(z[near], RADIUS).mean()
    for preset in ("high", "ultra"):
        result = render(scene, preset)
        indirect = result.aovs["indirect"].data.mean(axis=-1)
        # Measured 0.32 (high), 0.29 (ultra). Low because of the energy cap (ssdo.frag.glsl: the
        # senders' form factor <= 1 - ao) and the point samples' undercount of the occlusion
        # next to a wall; without the cap 1.14 / 0.78, at the price of the white furnace
        # reaching 2.4 (test_white_furnace_creates_no_energy). The upper bound 0.5 sits below
        # both uncapped ratios, so losing the cap fails here too, not only in the furnace.
        assert 0.25 <= indirect[near].mean() / truth <= 0.5, (preset, indirect[near].mean(), truth)
        assert indirect[far].max() <= 1e-3 * truth    # senders beyond the radius do not count
        assert result.aovs["direct"].data[floor].max() < 1e-4   # the sun grazes the floor
        wall_radiance = WALL_ALBEDO * SUN_IRRADIANCE / math.pi
        wall = ~floor & (result.aovs["direct"].data.mean(axis=-1) > 0)
        np.testing.assert_allclose(result.aovs["direct"].data[wall].mean(), wall_radiance,
                                   rtol=0.02)


def test_composition_with_a_dome(tmp_path):
    """beauty = direct + emission + indirect, direct = D + rho L_dome ao ("ambient");
    the thesis' composite multiplies everything by ao."""
    scene = load_stage(lit_wall_stage(tmp_path / "wall.usda", dome=0.5))
    raster = render_scene(scene, "raster", "default", frames=1, warmup=0).aovs["direct"].data
    result = render(scene)
    ao = result.aovs["ao"].data[..., None]
    aovs = {k: v.data for k, v in result.aovs.items()}
    np.testing.assert_allclose(aovs["beauty"], aovs["direct"] + aovs["indirect"], atol=1e-5)
    floor = floor_distance(scene)[0]
    # On the floor D = 0: direct is the dome term alone, rho L_dome ao.
    np.testing.assert_allclose(aovs["direct"][floor], (raster * ao)[floor], rtol=1e-4, atol=1e-6)
    assert ao[floor].min() < 0.9                    # the foot of the wall is occluded
    thesis = render(scene, "thesis-composite")
    t = {k: v.data for k, v in thesis.aovs.items()}
    np.testing.assert_allclose(t["direct"], raster, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(t["beauty"], (t["direct"] + t["indirect"]) * t["ao"][..., None],
                               rtol=1e-4, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Hard cases
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("angle", [0.0, 45.0, 85.0])
def test_lone_plane_has_no_occlusion_and_no_bounce(tmp_path, angle):
    scene = load_stage(plane_stage(tmp_path / "plane.usda", angle))
    for overrides in ({"downsampling": 0}, {"downsampling": 1}, {"layers": 2}):
        result = render(scene, **overrides)
        assert result.aovs["ao"].data.min() >= 1.0 - EPS, (angle, overrides)
        assert result.aovs["indirect"].data.max() <= 1e-6, (angle, overrides)


def test_occluder_beyond_the_radius_casts_no_halo(tmp_path):
    stage = B.new_stage(tmp_path / "halo.usda")
    grey = B.material(stage, "Grey", (0.5, 0.5, 0.5))
    B.quad(stage, "/World/Geometry/Wall", [(-10, -10, 0), (10, -10, 0), (10, 10, 0), (-10, 10, 0)],
           grey)
    gap = 3 * RADIUS
    B.quad(stage, "/World/Geometry/Occluder", [(-0.5, -0.5, gap), (0.5, -0.5, gap),
                                               (0.5, 0.5, gap), (-0.5, 0.5, gap)], grey)
    cam = B.camera(stage, "/World/Camera", (0, 0, 6), (0, 0, 0), fov_deg=40, clip=(1.0, 1e7))
    B.render_settings(stage, cam, (64, 64), effects=["ao"], ao_radius=RADIUS)
    stage.GetRootLayer().Save()
    scene = load_stage(tmp_path / "halo.usda")
    from gipipe.backends.gl.gbuffer import render_gbuffer

    gbuffer = render_gbuffer(scene)
    wall = np.abs(gbuffer.read("depth")[..., 0] - 6.0) < 1e-3
    gbuffer.release()
    for overrides in ({"downsampling": 0}, {"downsampling": 1}, {"layers": 2}):
        ao = render(scene, **overrides).aovs["ao"].data
        assert ao[wall].min() >= 1.0 - EPS, overrides    # a lone quad is open: no volume


@pytest.mark.parametrize("width", [47, 48])
def test_symmetric_scene_is_mirror_symmetric_and_deterministic(tmp_path, width):
    stage = B.new_stage(tmp_path / "sym.usda")
    grey = B.material(stage, "Grey", (0.6, 0.6, 0.6))
    B.grid(stage, "/World/Geometry/Floor", 20.0, 4, 0.0, grey)
    B.box(stage, "/World/Geometry/Box", (0, 0.4, 0), (0.8, 0.8, 0.8), 0.0, grey)
    from pxr import UsdLux

    sun = UsdLux.DistantLight.Define(stage, "/World/Lights/Sun")
    sun.CreateIntensityAttr(2.0)
    B.place(sun, (0, 0, 0), (-60, 0, 0))        # in the symmetry plane
    cam = B.camera(stage, "/World/Camera", (0, 1.5, 3), (0, 0.3, 0), fov_deg=50,
                   aspect=width / 40, clip=(0.05, 100.0))
    B.render_settings(stage, cam, (width, 40), effects=["ao", "direct", "indirect"],
                      ao_radius=0.5)
    stage.GetRootLayer().Save()
    scene = load_stage(tmp_path / "sym.usda")
    first, second = render(scene), render(scene)
    for name in ("ao", "indirect", "beauty"):
        a = first.aovs[name].data
        assert np.array_equal(a, second.aovs[name].data), name          # bit-identical
        assert np.abs(a - a[:, ::-1]).max() <= 2e-3 * max(1.0, float(a.max())), name
    assert first.aovs["ao"].data.min() < 0.95 and first.aovs["indirect"].data.max() > 0


def test_no_nan_on_builtin_stages():
    for name in ("cornell_box", "hallway", "window_interior", "forest"):
        scene = load_stage(ROOT / f"stages/{name}.usda", resolution=(40, 32))
        for preset in ("low", "default"):
            result = render(scene, preset)
            assert set(scene.effects.restricted(get_backend("ssdo").effects).aovs) == \
                set(result.aovs)
            assert result.aovs["ao"].data.max() <= 1.0 + 1e-6
            assert result.aovs["indirect"].data.min() >= 0.0


def test_second_depth_layer_finds_what_the_first_hides(tmp_path):
    """A box 0.2 in front of a wall, seen head-on (radius 0.6): the box's front face is 0.7 from
    the wall, beyond the radius, so one layer sees no occluder on the wall around it; its back
    face, 0.2 from the wall, is the second layer: occlusion, and a sender lit by a bulb between
    box and wall (paper sec. 3.3)."""
    from pxr import UsdLux

    stage = B.new_stage(tmp_path / "gap.usda")
    wall = B.material(stage, "Wall", (0.7, 0.7, 0.7))
    red = B.material(stage, "Box", (0.8, 0.3, 0.2))
    B.quad(stage, "/World/Geometry/Wall", [(-4, -4, 0), (4, -4, 0), (4, 4, 0), (-4, 4, 0)], wall)
    B.box(stage, "/World/Geometry/Box", (0, 0, 0.45), (1.0, 1.0, 0.5), 0.0, red)
    bulb = UsdLux.SphereLight.Define(stage, "/World/Lights/Bulb")
    bulb.CreateRadiusAttr(0.05)
    bulb.CreateIntensityAttr(300.0)
    B.place(bulb, (0, 0.9, 0.12))
    cam = B.camera(stage, "/World/Camera", (0, 0, 5), (0, 0, 0), fov_deg=30, clip=(0.05, 100.0))
    B.render_settings(stage, cam, (48, 48), effects=["ao", "direct", "indirect"], ao_radius=0.6)
    stage.GetRootLayer().Save()
    scene = load_stage(tmp_path / "gap.usda")
    from gipipe.backends.gl.gbuffer import render_gbuffer

    gbuffer = render_gbuffer(scene)
    depth = gbuffer.read("depth")[..., 0]
    gbuffer.release()
    # The wall, away from the bulb: the G-buffer shows the bulb's sphere (0.12 from the wall,
    # within the radius), a real occluder; its silhouette, grown by the radius (11 px) and the
    # blur (4 px), is left out.
    from scipy.ndimage import binary_dilation

    bulb = (depth > 4.8) & (depth < 4.95)
    on_wall = (np.abs(depth - 5.0) < 1e-3) & ~binary_dilation(bulb, iterations=16)
    assert on_wall.sum() > 800
    one, two = render(scene), render(scene, "two-layer")
    assert one.aovs["ao"].data[on_wall].min() >= 1.0 - EPS
    assert one.aovs["indirect"].data[on_wall].max() <= 1e-6
    assert two.aovs["ao"].data[on_wall].min() < 0.95
    assert two.aovs["indirect"].data[on_wall].max() > 1e-3
    assert "peel" in two.timings_ms and any("second depth layer" in x for x in two.log)


def test_second_depth_layer_skips_cut_out_surfaces(tmp_path):
    """An opaque card 4 from the camera hides a card cut out everywhere (opacity 0 under
    opacityThreshold 0.5) at 4.5 and a wall at 5: the second layer behind the opaque card is the
    wall (the cut-out card is absent, as the G-buffer, the reference and the bake treat it), and
    where the opaque card does not cover, the first layer is the wall too. Before the peel
    shader tested cutouts its second layer was the card at 4.5."""
    from pxr import Gf, Sdf, UsdShade

    from gipipe.backends.gl.gbuffer import render_gbuffer
    from gipipe.backends.gl.ssdo import render_second_layer

    stage = B.new_stage(tmp_path / "cutout_peel.usda")
    grey = B.material(stage, "Grey", (0.5, 0.5, 0.5))
    cut = B.material(stage, "Cut", (0.8, 0.2, 0.2))
    shader = UsdShade.Shader(stage.GetPrimAtPath(cut.GetPath().AppendChild("PreviewSurface")))
    shader.CreateInput("opacity", Sdf.ValueTypeNames.Float).Set(0.0)
    shader.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(0.5)
    B.quad(stage, "/World/Geometry/Wall", [(-4, -4, 0), (4, -4, 0), (4, 4, 0), (-4, 4, 0)], grey)
    B.quad(stage, "/World/Geometry/Cut", [(-2, -2, 0.5), (2, -2, 0.5), (2, 2, 0.5), (-2, 2, 0.5)],
           cut)
    B.quad(stage, "/World/Geometry/Card", [(-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1)], grey)
    cam = B.camera(stage, "/World/Camera", (0, 0, 5), (0, 0, 0), fov_deg=40, clip=(0.05, 100.0))
    B.render_settings(stage, cam, (32, 32), effects=["ao"], ao_radius=0.6)
    stage.GetRootLayer().Save()
    scene = load_stage(tmp_path / "cutout_peel.usda")
    assert scene.materials[scene.meshes[1].material].cutout
    first = render_gbuffer(scene)
    second = render_second_layer(scene, first)
    near, behind = first.read("depth")[..., 0], second.read("depth")[..., 0]
    first.release()
    second.release()
    card = np.abs(near - 4.0) < 1e-3
    assert card.sum() > 50 and np.all((np.abs(near - 5.0) < 1e-3) | card)
    print(f"second layer behind the opaque card: depth {np.unique(behind[card].round(4))}")
    assert np.all(np.abs(behind[card] - 5.0) < 1e-3)


# Beauty above the exact white-furnace answer (1): float32 rounding of the capped sum only.
FURNACE_TOLERANCE = 1e-3


def test_white_furnace_creates_no_energy():
    """stages/hard/white_furnace.usda: albedo 1 under a dome of radiance 1, exact radiance 1 on
    every surface (one bounce gives less). beauty = ao + bounce must stay <= 1: the senders' form
    factor is capped at 1 - ao (ssdo.frag.glsl). Without the cap, d clamped at 0.1 r_ind let one
    sender disk count up to 100 / N of the hemisphere: beauty reached 2.36 (p99 1.30, 5.8 % of
    the pixels above 1.05). Measured with the cap: max 1.0000002 at every setting below."""
    from gipipe.backends.gl.gbuffer import render_gbuffer

    scene = load_stage(ROOT / "stages/hard/white_furnace.usda")
    gbuffer = render_gbuffer(scene)
    geometry = gbuffer.read("depth")[..., 0] > 0
    gbuffer.release()
    assert geometry.mean() > 0.5
    for preset, overrides in (("default", {}), ("default", {"blur": 0}),
                              ("default", {"downsampling": 1}), ("high", {}),
                              ("default", {"min_distance": 1e-4}), ("thesis-composite", {}),
                              ("two-layer", {})):
        result = render(scene, preset, **overrides)
        beauty, indirect = result.aovs["beauty"].data, result.aovs["indirect"].data
        assert beauty[geometry].max() <= 1.0 + FURNACE_TOLERANCE, (preset, overrides,
                                                                   beauty[geometry].max())
        assert indirect[geometry].max() > 0.05, (preset, overrides)   # the bounce is there


# --------------------------------------------------------------------------------------------
# The thesis' SSDO exactly (method "thesis"): against a numpy evaluation of the same formulas
# --------------------------------------------------------------------------------------------

# Float32 rounding as in tests/test_ssao.py, relative too: the bounce and the light-weighted AO
# scale with the light (up to 3.4 here, beauty up to ~30 under the emitter). Observed: 6.5e-7
# relative before the blur, 1.7e-7 after it, 2.9e-7 on beauty.
THESIS_RTOL = 2e-5
THESIS_ATOL = 5e-6


def test_thesis_preset_is_the_scripts_defaults():
    s = get_backend("ssdo").settings_for("thesis")
    assert (s.method, s.samples, s.radius, s.indirect_radius, s.bias, s.power, s.indirect_scale,
            s.environment_scale, s.distance_scale, s.distance_offset, s.blur,
            s.downsampling) == ("thesis", 16, 0.3, 0.3, 0.6, 1.0, 0.1, 0.1, 0.1, 0.1, 2, 0)
    assert get_backend("ssdo").settings_for("thesis", downsampling=4).downsampling == 4
    with pytest.raises(SettingsError, match="layers=2"):
        get_backend("ssdo").settings_for("thesis", layers=2)
    for bad in ({"method": "paper"}, {"distance_offset": 0.0}, {"indirect_scale": -0.1},
                {"downsampling": 5}):
        with pytest.raises(SettingsError, match=next(iter(bad))):
            get_backend("ssdo").settings_for("thesis", **bad)


@pytest.mark.parametrize("downsampling", [0, 2])
def test_thesis_ssdo_matches_numpy_before_and_after_the_blur(downsampling):
    """(e, ao) of the SSDO pass, the blurred effect, the composed ao and beauty, per pixel,
    against thesis_numpy given the GPU's kernel."""
    scene = load_stage(ROOT / "stages/cornell_box.usda", resolution=(40, 32))
    settings, g, out, kernel = tn.run_thesis_passes(scene, "ssdo", downsampling=downsampling)
    raw = tn.thesis_ssdo(g, kernel, settings.radius, settings.indirect_radius, settings.bias,
                         settings.power, settings.indirect_scale, settings.environment_scale,
                         settings.distance_scale, settings.distance_offset)
    geometry = g.depth > 0
    assert raw[geometry][:, :3].max() > 1e-4            # a bounce, not a trivial zero
    assert np.ptp(raw[geometry][:, 3]) > 0.05           # the light-weighted AO varies
    np.testing.assert_allclose(out["raw"], raw, rtol=THESIS_RTOL, atol=THESIS_ATOL)
    blurred = tn.thesis_blur(g, out["raw"], settings.blur, settings.downsampling)
    np.testing.assert_allclose(out["blurred"], blurred, rtol=THESIS_RTOL, atol=THESIS_ATOL)
    beauty, ao = tn.thesis_composite(g, out["blurred"], ssdo=True)
    np.testing.assert_allclose(out["ao"][..., 0], ao, rtol=THESIS_RTOL, atol=THESIS_ATOL)
    np.testing.assert_allclose(out["beauty"][..., :3], beauty, rtol=THESIS_RTOL,
                               atol=THESIS_ATOL)


def test_thesis_composition_and_debug_view():
    """beauty = (e + colour) ao, indirect = e, direct = D + rho L_dome; debug (e + 0.1) ao."""
    scene = load_stage(ROOT / "stages/cornell_box.usda", resolution=(32, 32))
    result = render(scene, "thesis")
    a = {k: v.data for k, v in result.aovs.items()}
    colour = a["direct"] + a["emission"]
    np.testing.assert_allclose(a["beauty"], (a["indirect"] + colour) * a["ao"][..., None],
                               rtol=1e-5, atol=1e-6)
    debug = render(scene, "thesis", debug=True).aovs["beauty"].data
    np.testing.assert_allclose(debug, (a["indirect"] + 0.1) * a["ao"][..., None],
                               rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------------------------
# The Cornell box's short-box front face: black in direct light by geometry
# --------------------------------------------------------------------------------------------

def _short_box_front_face(stage_path, gbuffer):
    """(face plane point, unit normal, light corners, pixel mask of the face's interior).

    The face is the ShortBox's first quad (normal about +z, towards the camera); the mask keeps
    the G-buffer pixels on its plane whose four neighbours are on it too, so that no pixel
    footprint of the reference's jittered samples reaches the box's top or the floor.
    """
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(stage_path))
    box = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Geometry/ShortBox"))
    points = np.asarray(box.GetPointsAttr().Get(), float)
    quad = points[np.asarray(box.GetFaceVertexIndicesAttr().Get())[:4]]
    normal = np.cross(quad[1] - quad[0], quad[2] - quad[0])
    normal /= np.linalg.norm(normal)
    light = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Geometry/Light"))
                       .GetPointsAttr().Get(), float)
    position, gnormal = gbuffer.read("position"), gbuffer.read("normal")
    world_from_view = np.linalg.inv(gbuffer.view_from_world)
    world = position[..., :3] @ world_from_view[:3, :3].T + world_from_view[:3, 3]
    on = (gnormal[..., 3] > 0) & (np.abs((world - quad[0]) @ normal) < 1e-3)
    interior = on.copy()
    interior[1:-1, 1:-1] &= on[:-2, 1:-1] & on[2:, 1:-1] & on[1:-1, :-2] & on[1:-1, 2:]
    interior[[0, -1], :] = interior[:, [0, -1]] = False
    return quad[0], normal, light, interior


# The fewest samples and frames each backend's settings allow (a key a backend lacks is left out).
CHEAP = {"frames": 1, "warmup": 0, "spp": 16, "cache_dir": "off", "light_samples": 16,
         "indirect_samples": 8, "ao_samples": 16, "texels_per_diagonal": 64.0}


def test_short_box_front_face_receives_no_direct_light():
    """The Cornell light quad lies wholly behind the plane of the short box's front face (all four
    corners, checked here from the stage), so that face's direct light is exactly 0, in the
    reference and in every other backend that computes direct light: any light there is indirect.
    (The face looks dark in ssdo because its screen-space bounce finds almost no senders there:
    docs/realtime.md, "The short box's front face".)"""
    from gipipe.backends.gl.gbuffer import render_gbuffer
    from gipipe.backends.registry import available_backends

    path = ROOT / "stages/cornell_box.usda"
    scene = load_stage(path, resolution=(48, 36))
    gbuffer = render_gbuffer(scene)
    try:
        point, normal, light, face = _short_box_front_face(path, gbuffer)
    finally:
        gbuffer.release()
    assert np.all((light - point) @ normal < -0.3), "the light must lie behind the face's plane"
    assert face.sum() >= 40, face.sum()
    plan = EffectPlan(frozenset({"direct"}), "authored")
    checked = []
    for name in available_backends():
        backend = get_backend(name)
        if "direct" not in backend.effects:
            continue
        try:
            backend.check_available()
        except Exception as exc:  # noqa: BLE001 (no Mitsuba / LLVM / GL here)
            print(f"{name}: skipped, {exc}")
            continue
        fields = {f.name for f in dataclasses.fields(backend.Settings)}
        overrides = {key: value for key, value in CHEAP.items() if key in fields}
        direct = backend.render(scene, backend.settings_for("default", **overrides),
                                plan).aovs["direct"].data
        assert np.all(np.isfinite(direct)), name
        assert float(np.abs(direct[face]).max()) == 0.0, (name, float(direct[face].max()))
        checked.append(name)
    assert "ssdo" in checked and "reference" in checked, checked


def test_constants_are_a_pure_function_of_settings_camera_viewport():
    """`ssdo_constants` (XeGTAO's split): the uniforms and defines ``ssdo.frag.glsl`` sees,
    from the settings, the projection, the AO target's size and whether the plan bounces."""
    from gipipe.backends.gl.ssdo import SENDER_MODES, SSDOSettings, ssdo_constants

    projection = np.arange(16, dtype=np.float64).reshape(4, 4)
    s = SSDOSettings(samples=8, depth_bias=0.1, min_distance=0.2, sender="thesis")
    c = ssdo_constants(s, projection, (40, 20), radius=0.5, bounce=True)
    assert np.array_equal(c.uniforms["u_projection"], projection.T)
    assert c.uniforms["u_indirect_radius"] == 0.5                     # 0 = the AO radius
    assert c.uniforms["u_depth_bias"] == pytest.approx(0.05)          # a fraction of R
    assert c.uniforms["u_min_distance"] == pytest.approx(0.1)         # a fraction of r_ind
    assert c.uniforms["u_sender_mode"] == SENDER_MODES.index("thesis")
    assert c.defines == {"SAMPLE_COUNT": 8, "SSDO_BOUNCE": True, "SSDO_SENDER_FETCH": True,
                         "SSDO_LAYERS": 1}
    wide = ssdo_constants(s.replace(indirect_radius=2.0, downsampling=1), projection, (20, 10),
                          radius=0.5, bounce=False)
    assert wide.uniforms["u_indirect_radius"] == 2.0
    assert wide.uniforms["u_min_distance"] == pytest.approx(0.4)
    # Downsampled, the downsample pass precomputes the senders' radiance per texel.
    assert not wide.defines["SSDO_SENDER_FETCH"] and not wide.defines["SSDO_BOUNCE"]
