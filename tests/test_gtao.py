"""GTAO (`gipipe.backends.gl.gtao`): analytic cases first, then the hard cases (docs/hard-cases.md).

Every test renders with the real moderngl context (llvmpipe here) at 48-96 px. Closed forms used:
- a lone plane: AO = 1 everywhere;
- a floor at distance x from an infinite wall, AO rays of length R (cosine-weighted = uniform on
  the unit disk after projection, Malley): occluded iff the disk point lies beyond the chord at
  c = x / R, so AO = 1 - (acos c - c sqrt(1 - c^2)) / pi (0.5 at the foot, 1 from x = R on);
  the wall at height y above the floor is the same with c = y / R;
- parallel planes a gap h apart, R = 2h: AO = (h / R)^2 = 0.25 (only where both are on screen).
Tolerances are stated beside each assertion with the figure measured when they were set.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (before anything that may import drjit)
from gipipe.scene.camera import Camera
from gipipe.scene.effects import EffectPlan
from gipipe.errors import BackendUnavailable, SettingsError
from gipipe.scene import load_stage

pytest.importorskip("moderngl")

from gipipe.backends.gl import gtao as gtao_module  # noqa: E402
from gipipe.backends.gl.gtao import GTAOBackend, GTAOSettings, gtao_constants  # noqa: E402
from gipipe.backends.registry import get_backend  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAGES = ROOT / "stages"
AO_PLAN = EffectPlan(frozenset({"ao"}), "authored", {})
# float32 reconstruction of neighbouring points on one plane: measured worst 1.6e-5 below 1
# (96 px, 3x3, angles 0-85 degrees); 1e-3 leaves margin and still catches any real banding
# (the paper's plain slice mean goes to 0.72 on lone_plane with 1 slice).
PLANE_EPS = 1e-3


@pytest.fixture(scope="module")
def backend():
    from gipipe.backends.gl.context import get_context

    try:
        get_context()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))
    return GTAOBackend()


def _build_helpers():
    spec = importlib.util.spec_from_file_location("gipipe_stage_build", STAGES / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def look_at(eye, target, up, *, fov_deg=50.0, resolution=(64, 64), near=0.01, far=1000.0,
            orthographic_height=None) -> Camera:
    """A camera at ``eye`` looking at ``target`` (gipipe.scene.camera conventions, square
    pixels)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, back, eye
    aspect = resolution[0] / resolution[1]
    if orthographic_height is None:
        t = math.tan(math.radians(fov_deg) / 2)
        return Camera("/test", "perspective", m, (-t * aspect, t * aspect, -t, t), near, far,
                      resolution)
    half = orthographic_height / 2
    return Camera("/test", "orthographic", m, (-half * aspect, half * aspect, -half, half), near,
                  far, resolution)


def render(backend, scene, camera=None, preset="high", **overrides) -> np.ndarray:
    settings = backend.settings_for(preset, scene, **overrides)
    return backend.render(scene, settings, AO_PLAN, camera=camera).aovs["ao"].data


def world_geometry(scene, camera=None):
    """(positions (h, w, 3) world, normals (h, w, 3) world, mask (h, w)) from the G-buffer."""
    from gipipe.backends.gl.gbuffer import render_gbuffer

    g = render_gbuffer(scene, camera)
    try:
        p, n = g.read("position"), g.read("normal")
        world_from_view = np.linalg.inv(g.view_from_world)
    finally:
        g.release()
    pw = p[..., :3].astype(np.float64) @ world_from_view[:3, :3].T + world_from_view[:3, 3]
    nw = n[..., :3].astype(np.float64) @ world_from_view[:3, :3].T
    return pw, nw, p[..., 3] > 0


def wall_ao(c):
    """Closed-form AO at distance c (in radii) from an infinite wall's foot line (module doc)."""
    c = np.clip(c, 0.0, 1.0)
    return 1.0 - (np.arccos(c) - c * np.sqrt(1.0 - c * c)) / np.pi


@pytest.fixture(scope="module")
def plane_stage(tmp_path_factory):
    """A 400 x 400 plane (y = 0, normal +Y), AO radius 1: fills any view of it."""
    build = _build_helpers()
    path = tmp_path_factory.mktemp("gtao") / "plane.usda"
    stage = build.new_stage(path)
    grey = build.material(stage, "Grey", (0.5, 0.5, 0.5))
    build.grid(stage, "/World/Geometry/Plane", 400.0, 8, 0.0, grey)
    cam = build.camera(stage, "/World/Camera", (0, 3, 3), (0, 0, 0), fov_deg=50)
    build.render_settings(stage, cam, (64, 64), effects=["ao"], ao_radius=1.0)
    stage.GetRootLayer().Save()
    return load_stage(path)


def box_stage(tmp_path, gap: float):
    """A wall (z = 0, facing +Z) with a unit box whose back face is ``gap`` in front of it;
    AO radius 0.5."""
    build = _build_helpers()
    path = tmp_path / f"halo_{gap:g}.usda"
    stage = build.new_stage(path)
    grey = build.material(stage, "Grey", (0.5, 0.5, 0.5))
    build.quad(stage, "/World/Geometry/Wall", [(-20, -20, 0), (20, -20, 0), (20, 20, 0),
                                                (-20, 20, 0)], grey)
    build.box(stage, "/World/Geometry/Box", (0, 0, gap + 0.5), (1, 1, 1), 0.0, grey)
    # Off-axis, so that two side faces of the box (the part that is near the wall) are visible.
    cam = build.camera(stage, "/World/Camera", (2.5, 2, 8), (0, 0, 0.5), fov_deg=40)
    build.render_settings(stage, cam, (64, 64), effects=["ao"], ao_radius=0.5)
    stage.GetRootLayer().Save()
    return load_stage(path)


# --------------------------------------------------------------------------------------------
# Settings, presets, constants (no GL)
# --------------------------------------------------------------------------------------------

def test_registry_and_preset_ladder():
    backend = get_backend("gtao")
    assert isinstance(backend, GTAOBackend) and backend.effects == frozenset({"ao"})
    ladder = {name: (backend.presets[name]["slices"], backend.presets[name]["steps"])
              for name in ("low", "medium", "high", "ultra")}
    assert ladder == {"low": (1, 2), "medium": (2, 2), "high": (3, 3), "ultra": (9, 3)}


def test_settings_reject_unknown_and_bad_values_and_round_trip():
    with pytest.raises(SettingsError, match="unknown setting"):
        GTAOSettings.from_dict({"slice": 3})
    for bad in ({"slices": 0}, {"steps": 40}, {"denoise_passes": 4}, {"radius": -1.0},
                {"falloff_range": 2.0}, {"radius": float("nan")}, {"radius_multiplier": 0.0},
                {"final_value_power": 0.0}, {"bent_normals": True, "downsampling": 1}):
        with pytest.raises(SettingsError):
            GTAOSettings.from_dict(bad)
    s = GTAOSettings.from_dict({"slices": "9", "multi_bounce": "true", "radius": "0.25"})
    assert (s.slices, s.multi_bounce, s.radius) == (9, True, 0.25)
    assert GTAOSettings.from_dict(s.to_dict()) == s


def test_constants_are_a_pure_function_of_settings_camera_viewport():
    cam = look_at((0, 3, 3), (0, 0, 0), (0, 1, 0), fov_deg=50, resolution=(80, 40))
    s = GTAOSettings()
    c = gtao_constants(s, cam, (80, 40), ao_radius=0.7)
    assert c == gtao_constants(s, cam, (80, 40), ao_radius=0.7)
    left, right, bottom, top = cam.window
    assert c.window_origin == pytest.approx((left, bottom), rel=1e-12)
    assert c.window_pixel == pytest.approx(((right - left) / 80, (top - bottom) / 40), rel=1e-12)
    assert c.radius == 0.7                                     # the resolved radius, as given
    assert c.radius_pixels == pytest.approx(0.7 / c.window_pixel[0])
    doubled = gtao_constants(s.replace(radius_multiplier=2.0), cam, (80, 40), ao_radius=0.7)
    assert doubled.radius == pytest.approx(1.4)
    assert c.falloff_far == pytest.approx(0.7)                 # default: a hard cut at R
    soft = gtao_constants(s.replace(falloff_range=0.2), cam, (80, 40), ao_radius=1.0)
    assert soft.falloff_far == pytest.approx(1.1) and soft.falloff_inv_width == pytest.approx(5)
    assert c.defines["GTAO_SLICE_COUNT"] == 3 and c.defines["GTAO_MULTI_BOUNCE"] == 0
    # A uniform scale in camera_to_world moves into the projection; the window read back from
    # that projection is the same.
    from gipipe.backends.gl.gbuffer import rigid_camera

    scaled = dataclasses.replace(cam, camera_to_world=cam.camera_to_world @ np.diag([2, 2, 2, 1.]))
    _, projection = rigid_camera(scaled)
    c2 = gtao_constants(s, scaled, (80, 40), ao_radius=0.7, projection=projection)
    assert c2.window_origin == pytest.approx(c.window_origin, rel=1e-9)


def test_temporal_noise_rotates_the_sequence_per_frame_as_xegtao():
    """XeGTAO with TAA: the noise index steps by 288 per frame, cycling every 64 frames;
    without temporal_noise every frame has the seed's noise."""
    cam = look_at((0, 3, 3), (0, 0, 0), (0, 1, 0), fov_deg=50, resolution=(8, 8))

    def offset(settings, frame):
        return gtao_constants(settings, cam, (8, 8), ao_radius=0.5,
                              frame_index=frame).noise_index_offset

    still, rotating = GTAOSettings(noise_seed=2), GTAOSettings(noise_seed=2, temporal_noise=True)
    assert {offset(still, f) for f in range(70)} == {2 * 288}
    assert [offset(rotating, f) for f in (0, 1, 5, 64)] == [576, 864, 2016, 576]
    assert len({offset(rotating, f) for f in range(64)}) == 64


def test_plan_without_ao_computes_nothing(backend, plane_stage):
    plan = EffectPlan(frozenset({"direct"}), "authored", {})
    result = backend.render(plane_stage, backend.settings_for("high", plane_stage), plan)
    assert result.aovs == {} and result.timings_ms == {}


# --------------------------------------------------------------------------------------------
# Analytic cases
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("angle_deg", [0, 30, 60, 75, 85])
def test_lone_plane_is_unoccluded_at_every_view_angle(backend, plane_stage, angle_deg):
    """No self-occlusion banding: AO >= 1 - eps on a plane seen 0-85 degrees from its normal."""
    a = math.radians(angle_deg)
    eye = (0.0, 3 * math.cos(a), 3 * math.sin(a))
    up = (0, 0, -1) if angle_deg < 45 else (0, 1, 0)
    cam = look_at(eye, (0, 0, 0), up, fov_deg=50, resolution=(64, 64))
    _, _, mask = world_geometry(plane_stage, cam)
    assert mask.sum() > 0.4 * mask.size
    for preset, passes in (("low", 0), ("high", 0), ("high", 1), ("ultra", 2)):
        ao = render(backend, plane_stage, cam, preset, denoise_passes=passes)
        assert ao[mask].min() >= 1 - PLANE_EPS, (angle_deg, preset, passes, ao[mask].min())
        assert np.all(ao[~mask] == 1.0)


def test_the_papers_plain_slice_mean_would_band_on_a_plane(backend, plane_stage):
    """Why slice_normalisation exists: without it one slice swings around 1 on a tilted plane
    (the test above would fail). Measured min 0.72 (lone_plane, low, 96 px)."""
    cam = look_at((0, 3 * math.cos(1.3), 3 * math.sin(1.3)), (0, 0, 0), (0, 1, 0))
    _, _, mask = world_geometry(plane_stage, cam)
    ao = render(backend, plane_stage, cam, "low", slice_normalisation=False, denoise_passes=0)
    assert ao[mask].min() < 0.9


def test_wall_foot_matches_the_closed_form(backend):
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(96, 96))
    radius = scene.ao_radius
    pw, nw, mask = world_geometry(scene)
    floor, wall = mask & (nw[..., 1] > 0.9), mask & (nw[..., 2] > 0.9)
    assert floor.sum() > 1000 and wall.sum() > 1000
    distance = np.where(floor, pw[..., 2], pw[..., 1])      # to the foot line, world units
    truth = np.where(floor | wall, wall_ao(distance / radius), 1.0)
    near = mask & (truth < 0.9)
    foot = mask & (distance < 0.05 * radius)
    assert foot.sum() >= 40

    ao = render(backend, scene, None, "high", denoise_passes=0)
    error = ao - truth
    # Measured (96 px, high 3x3, no denoise): foot mean 0.542 vs closed form 0.529; the mean error
    # where the wall occludes (+0.046) is the horizon missed between 3 steps (8 steps: +0.025).
    # Far from the wall AO must be 1: measured max |error| there 1.5e-5.
    assert abs(ao[foot].mean() - truth[foot].mean()) < 0.03
    assert 0.0 < error[near].mean() < 0.07
    assert np.abs(error[mask & (truth == 1.0)]).max() < PLANE_EPS
    # More steps and slices converge on the closed form (the integration is right; the residual
    # is sampling). Measured: 16 x 9 -> mean error +0.013 near the wall.
    fine = render(backend, scene, None, "high", steps=16, slices=9, denoise_passes=0)
    assert abs((fine - truth)[near].mean()) < 0.025
    assert abs((fine - truth)[near].mean()) < 0.5 * error[near].mean()


def test_parallel_planes_off_screen_top_is_invisible(backend):
    """With the stage's own camera (looking down 34 degrees, 60 degree field) the top plane is
    not in the image, so no screen-space method can see it: GTAO gives 1 on the bottom plane
    where the closed form is 0.25. This pins that the error there is the method's blind spot."""
    scene = load_stage(STAGES / "parallel_planes.usda", resolution=(64, 64))
    _, nw, mask = world_geometry(scene)
    assert not np.any(mask & (nw[..., 1] < -0.5))           # no pixel of the top plane
    ao = render(backend, scene)
    assert ao[mask].min() >= 1 - PLANE_EPS


def test_parallel_planes_seen_from_between(backend):
    """A camera between the planes looking along them sees both. Closed form 0.25. Measured
    (96 px, mean on bottom pixels 2-5 units away): high 0.50 (std 0.13), 16 steps x 9 slices
    0.36; doubling the screen radius does not help (0.71). So part is the 3 steps missing the
    horizon and the rest is the height-field model: one horizon per slice side, so the
    directions that escape between the planes on the far side of the top plane's horizon are
    counted as blocked or free with the rest of that side. Bounds [0.25, 0.75] for high: no
    occlusion found, or more than the truth, fails; 16 x 9 must be closer than high."""
    scene = load_stage(STAGES / "parallel_planes.usda", resolution=(96, 96))
    cam = look_at((0, 0.5, 0), (0, 0.5, -1), (0, 1, 0), fov_deg=60, resolution=(96, 96))
    pw, nw, mask = world_geometry(scene, cam)
    distance = np.linalg.norm(pw - np.array([0, 0.5, 0]), axis=-1)
    band = mask & (distance > 2) & (distance < 5)
    bottom, top = band & (nw[..., 1] > 0.9), band & (nw[..., 1] < -0.9)
    assert bottom.sum() > 500 and top.sum() > 500
    ao = render(backend, scene, cam, "high")
    for part in (bottom, top):
        assert 0.25 <= ao[part].mean() <= 0.75, ao[part].mean()
    fine = render(backend, scene, cam, "high", steps=16, slices=9)
    assert 0.25 <= fine[bottom].mean() < ao[bottom].mean() - 0.05


# --------------------------------------------------------------------------------------------
# Hard cases: screen borders, the radius edge, odd sizes, extreme clip ranges, orthographic
# --------------------------------------------------------------------------------------------

def test_full_screen_plane_has_no_dark_border(backend, plane_stage):
    for angle_deg in (0, 45, 70):
        a = math.radians(angle_deg)
        cam = look_at((0, 2 * math.cos(a), 2 * math.sin(a)), (0, 0, 0),
                      (0, 0, -1) if angle_deg < 45 else (0, 1, 0), fov_deg=40)
        _, _, mask = world_geometry(plane_stage, cam)
        assert mask.all()                                    # the plane fills the screen
        ao = render(backend, plane_stage, cam, "high")
        border = np.ones_like(mask)
        border[4:-4, 4:-4] = False
        # Off-screen samples are skipped, not clamped: measured |difference| <= 3.3e-6.
        assert abs(ao[border].mean() - ao[~border].mean()) < 1e-4


def test_occluder_beyond_radius_leaves_no_halo(backend, tmp_path):
    far = box_stage(tmp_path, gap=0.75)                      # 1.5 radii in front of the wall
    ao = render(backend, far)
    assert ao.min() >= 1 - PLANE_EPS, ao.min()
    # Control: the same box 0.2 radii from the wall does darken it (measured min 0.77).
    near = box_stage(tmp_path, gap=0.1)
    ao_near = render(backend, near)
    assert ao_near.min() < 0.85


@pytest.mark.parametrize("size", [64, 65])
def test_odd_and_even_resolutions_are_mirror_symmetric(backend, size):
    """wall_foot is symmetric about x = 0 and so is its camera."""
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(size, size))
    # Without noise every pixel uses the same slice set, itself mirror-symmetric: measured
    # max |ao - mirror| 7e-7 (float32 rounding of mirrored positions).
    ao = render(backend, scene, None, "high", noise=False)
    assert np.abs(ao - ao[:, ::-1]).max() < 1e-4
    # With noise the pattern is not mirrored, but the halves agree on average (measured 9e-5).
    noisy = render(backend, scene, None, "high")
    half = size // 2
    assert abs(noisy[:, :half].mean() - noisy[:, -half:].mean()) < 2e-3


def test_clip_range_1_to_1e7_no_nan_no_stair_steps(backend):
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(64, 64))
    base = render(backend, scene)
    wide = dataclasses.replace(scene.camera, near=1.0, far=1e7)
    ao = render(backend, scene, wide)
    assert np.all(np.isfinite(ao))
    # Linear float32 depth: the clip range changes nothing (measured max difference 0).
    assert np.abs(ao - base).max() < 1e-4


def test_orthographic_camera(backend, plane_stage):
    cam = look_at((0, 5, 5), (0, 0, 0), (0, 1, 0), resolution=(48, 48), orthographic_height=4)
    ao = render(backend, plane_stage, cam, "high")
    assert ao.min() >= 1 - PLANE_EPS
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(48, 48))
    cam = look_at((0, 2, 3), (0, 0, 0.5), (0, 1, 0), resolution=(48, 48), orthographic_height=2)
    ao = render(backend, scene, cam, "high")
    assert np.all(np.isfinite(ao)) and 0.45 < ao.min() < 0.7


# --------------------------------------------------------------------------------------------
# Determinism, timings, multi-bounce, NaN
# --------------------------------------------------------------------------------------------

def test_deterministic_bit_identical(backend):
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(64, 64))
    a = render(backend, scene)
    b = render(backend, scene)
    assert np.array_equal(a, b)
    c = render(backend, scene, None, "high", noise_seed=7)
    assert not np.array_equal(a, c) and abs(a.mean() - c.mean()) < 0.01
    assert np.all(np.isfinite(a)) and a.min() >= 0 and a.max() <= 1


def test_timings_per_pass_and_clock(backend):
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(64, 64))
    result = backend.render(scene, backend.settings_for("high", scene, frames=3, warmup=1), AO_PLAN)
    assert set(result.timings_ms) == {"gbuffer", "ao", "denoise"}
    assert all(v > 0 for v in result.timings_ms.values())
    assert result.clock in ("wall", "gpu-timer-query") and result.preset == "high"
    none = backend.render(scene, backend.settings_for("high", scene, denoise_passes=0), AO_PLAN)
    assert "denoise" not in none.timings_ms


def test_multi_bounce_is_off_by_default_and_applies_the_papers_fit(backend):
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(64, 64))
    assert backend.settings_for("high", scene).multi_bounce is False
    plain = render(backend, scene, None, "high", denoise_passes=0)
    bounced = render(backend, scene, None, "high", denoise_passes=0, multi_bounce=True)
    albedo = 0.5                                             # the stage's grey
    a, b, c = 2.0404 * albedo - 0.3324, -4.7951 * albedo + 0.6417, 2.7552 * albedo + 0.6903
    expected = np.clip(np.maximum(plain, ((plain * a + b) * plain + c) * plain), 0, 1)
    assert np.abs(bounced - expected).max() < 1e-5
    assert (bounced - plain).max() > 0.05                    # it does brighten the crease


# --------------------------------------------------------------------------------------------
# Half resolution (downsampling = 1)
# --------------------------------------------------------------------------------------------

def test_half_resolution_keeps_planes_exact_and_the_wall_foot(backend, plane_stage):
    """``downsampling = 1``: AO at half resolution, upsampled depth-aware to the camera's size.
    A lone plane stays at AO 1 (the prepare pass moves each block's point along its plane to the
    half-resolution texel centre; without that a plane at 85 degrees self-occludes), and the wall
    foot stays close to the full-resolution result (measured at 96 px, high, one denoise pass:
    foot mean 0.622 vs 0.581 at full resolution, mean |difference| 0.0049 over the image)."""
    for angle_deg in (0, 60, 85):
        a = math.radians(angle_deg)
        up = (0, 0, -1) if angle_deg < 45 else (0, 1, 0)
        cam = look_at((0.0, 3 * math.cos(a), 3 * math.sin(a)), (0, 0, 0), up, resolution=(65, 64))
        _, _, mask = world_geometry(plane_stage, cam)
        ao = render(backend, plane_stage, cam, "high-half")
        assert ao.shape == (64, 65)
        assert ao[mask].min() >= 1 - PLANE_EPS, (angle_deg, ao[mask].min())

    scene = load_stage(STAGES / "wall_foot.usda", resolution=(96, 96))
    pw, nw, mask = world_geometry(scene)
    floor = mask & (nw[..., 1] > 0.9)
    distance = np.where(floor, pw[..., 2], pw[..., 1])      # to the foot line, as above
    foot = mask & (distance < 0.05 * scene.ao_radius)
    assert foot.sum() >= 40
    full, half = render(backend, scene, None, "high"), render(backend, scene, None, "high-half")
    assert abs(half[foot].mean() - full[foot].mean()) < 0.06, (half[foot].mean(),
                                                                full[foot].mean())
    assert np.abs(half - full).mean() < 0.01
    result = backend.render(scene, backend.settings_for("high-half", scene, frames=1, warmup=0),
                            AO_PLAN)
    assert "upsample" in result.timings_ms
    with pytest.raises(SettingsError, match="downsampling"):
        GTAOSettings(downsampling=2)


# ---- XeGTAO as it ships (preset xegtao) --------------------------------------------------------

def test_xegtao_preset_has_xegtaos_defaults_and_constants():
    """XeGTAO 1.30's defaults (XeGTAO.h): radius x 1.457, a fade over the outer 0.615 of the
    radius ending at it, steps at s^2, FinalValuePower 2.2, the [0.03, 1.5] working range with the
    clamp to 1 after the last denoise, per-step noise, the plain slice mean."""
    s = get_backend("gtao").settings_for("xegtao")
    assert (s.slices, s.steps, s.denoise_passes, s.radius_multiplier, s.falloff_range,
            s.falloff_ends_at_radius, s.sample_distribution_power, s.final_value_power,
            s.clamp_after_denoise, s.per_step_noise, s.slice_normalisation) == \
        (3, 3, 1, 1.457, 0.615, True, 2.0, 2.2, True, True, False)
    cam = look_at((0, 3, 3), (0, 0, 0), (0, 1, 0), resolution=(40, 40))
    c = gtao_constants(s, cam, (40, 40), ao_radius=0.5)
    assert c.radius == pytest.approx(0.5 * 1.457)
    assert c.falloff_far == pytest.approx(c.radius)                      # the fade ends at R
    assert 1.0 / c.falloff_inv_width == pytest.approx(0.615 * c.radius)  # and starts 0.615 R in
    assert c.output_range == (0.03, 1.5) and c.denoise_output_max == 1.0
    assert c.defines["GTAO_PER_STEP_NOISE"] == 1
    assert s.depth_mips and c.defines["GTAO_DEPTH_MIPS"] == 1 and c.depth_mip_offset == 3.30
    undenoised = gtao_constants(s.replace(denoise_passes=0), cam, (40, 40), ao_radius=0.5)
    assert undenoised.output_range == (0.03, 1.0)    # the main pass is the last one: clamp there


def test_xegtao_final_power_clamp_and_step_noise(backend, plane_stage):
    """Per pixel on the wall foot: FinalValuePower 2.2 is ao^2.2 of the same pass (no denoise,
    float32: 1e-5). On a plane seen at 75 degrees XeGTAO's plain slice mean swings around 1;
    clamped after the denoise (XeGTAO) the overshoot averages back, so the plane's mean AO is
    higher than with the clamp to 1 before it (measured 0.9978 vs 0.9926), and within [0.03, 1].
    Per-step noise moves the steps (another image)."""
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(48, 48))
    plain = render(backend, scene, None, "high", denoise_passes=0)
    powered = render(backend, scene, None, "high", denoise_passes=0, final_value_power=2.2)
    np.testing.assert_allclose(powered, plain ** 2.2, atol=1e-5)
    assert plain.min() < 0.7                                   # the foot is occluded
    stepped = render(backend, scene, None, "high", per_step_noise=True)
    assert np.abs(stepped - render(backend, scene, None, "high")).max() > 1e-3

    a = math.radians(75)
    cam = look_at((0.0, 3 * math.cos(a), 3 * math.sin(a)), (0, 0, 0), (0, 1, 0))
    _, _, mask = world_geometry(plane_stage, cam)
    after = render(backend, plane_stage, cam, "xegtao", final_value_power=1.0)
    before = render(backend, plane_stage, cam, "xegtao", final_value_power=1.0,
                    clamp_after_denoise=False)
    assert after.min() >= 0.03 - 1e-7 and after.max() <= 1.0
    assert after[mask].mean() > before[mask].mean() + 1e-3, (after[mask].mean(),
                                                             before[mask].mean())


def test_bent_normals_on_a_plane_and_at_the_wall_foot(backend, plane_stage):
    """``bent_normals``: on a lone plane the bent normal is the plane's normal up to XeGTAO's
    own approximation: its slices are uniform in *screen* angle, which is uniform about the view
    vector only on the camera axis, so off-axis the slice integral leans (a numpy evaluation of
    its formula over 256 slices for one off-axis view vector: 1.7 degrees; measured here at 60
    degrees, 3 and 32 slices alike: up to 5.0 degrees, the mean over the plane within 0.004 of
    the normal). On the floor at the foot of a wall it leans away from the wall (+z), far from
    it it does not lean along z (measured: mean z 0.39 within 0.3 radii of the wall, -0.001
    beyond 1.5 radii). Unit length on geometry, 0 on the sky."""
    a = math.radians(60)
    cam = look_at((0.0, 3 * math.cos(a), 3 * math.sin(a)), (0, 0, 0), (0, 1, 0))
    settings = backend.settings_for("high", plane_stage, bent_normals=True)
    result = backend.render(plane_stage, settings, AO_PLAN, camera=cam)
    bent = result.aovs["bent_normal"].data
    _, _, mask = world_geometry(plane_stage, cam)
    angle = np.degrees(np.arccos(np.clip(bent[mask][:, 1], -1, 1)))
    assert angle.max() < 6.0, angle.max()
    np.testing.assert_allclose(bent[mask].mean(axis=0), [0, 1, 0], atol=0.005)
    np.testing.assert_allclose(result.aovs["ao"].data, render(backend, plane_stage, cam, "high"))

    scene = load_stage(STAGES / "wall_foot.usda", resolution=(64, 64))
    radius = scene.ao_radius
    pw, nw, mask = world_geometry(scene)
    floor = mask & (nw[..., 1] > 0.9)
    bent = backend.render(scene, backend.settings_for("high", scene, bent_normals=True),
                          AO_PLAN).aovs["bent_normal"].data
    np.testing.assert_allclose(np.linalg.norm(bent[mask], axis=-1), 1.0, atol=1e-5)
    assert np.all(bent[~mask] == 0.0)
    near, open_floor = floor & (pw[..., 2] < 0.3 * radius), floor & (pw[..., 2] > 1.5 * radius)
    assert near.sum() > 20 and open_floor.sum() > 20
    assert bent[near][:, 2].mean() > 0.1, bent[near][:, 2].mean()
    assert abs(bent[open_floor][:, 2].mean()) < 0.02, bent[open_floor][:, 2].mean()
    with pytest.raises(SettingsError, match="bent_normals"):
        backend.settings_for("high", scene, bent_normals=True, downsampling=1)


def test_depth_mip_chain_is_xegtaos_prefilter(backend):
    """Levels 1..5 of the depth MIP chain against a numpy evaluation of XeGTAO's
    XeGTAO_DepthMIPFilter on random depths (a tenth of them background, 0), odd sizes (edge
    texels clamp): per texel within float32 rounding (1e-6 relative)."""
    from gipipe.backends.gl.context import get_context

    ctx = get_context()
    rng = np.random.default_rng(3)
    w, h = 37, 22
    depth = rng.uniform(1.0, 3.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.1] = 0.0
    packed = np.zeros((h, w, 4), np.float32)
    packed[..., 0] = depth
    cam = look_at((0, 3, 3), (0, 0, 0), (0, 1, 0), resolution=(w, h))
    c = gtao_constants(backend.settings_for("xegtao"), cam, (w, h), ao_radius=0.5)
    source = ctx.texture((w, h), 4, packed.tobytes(), dtype="f4")
    textures, framebuffers = gtao_module._depth_mip_chain(ctx, source, c)
    mul, add = c.depth_mip_falloff
    try:
        level = depth
        for texture in textures:
            lw, lh = texture.size
            iy, ix = np.mgrid[0:lh, 0:lw]
            blocks = [level[np.minimum(2 * iy + dy, level.shape[0] - 1),
                            np.minimum(2 * ix + dx, level.shape[1] - 1)]
                      for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1))]
            d = np.stack(blocks).astype(np.float64)
            weights = np.clip((d.max(axis=0) - d) * mul + add, 0, 1)
            expected = (weights * d).sum(axis=0) / weights.sum(axis=0)
            got = np.frombuffer(texture.read(), np.float32).reshape(lh, lw)
            np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-7)
            level = got
        assert [t.size for t in textures] == [(18, 11), (9, 5), (4, 2), (2, 1), (1, 1)]
    finally:
        for obj in framebuffers + textures + [source]:
            obj.release()


def test_depth_mips_change_only_the_far_steps(backend):
    """Steps closer than 2^(3.3 + 0.5) = 13.9 px read level 0 exactly as without the chain (the
    same image bit for bit at a small radius); at the wall foot's radius they reach level 1."""
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(64, 64))
    small = dict(radius=0.05 * scene.ao_radius)
    np.testing.assert_array_equal(render(backend, scene, None, "high", depth_mips=True, **small),
                                  render(backend, scene, None, "high", **small))
    assert np.abs(render(backend, scene, None, "high", depth_mips=True, radius_multiplier=2.0)
                  - render(backend, scene, None, "high", radius_multiplier=2.0)).max() > 1e-3
