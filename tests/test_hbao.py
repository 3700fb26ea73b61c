"""HBAO (`gipipe.backends.gl.hbao`): the analytic cases, against HBAO's own closed forms.

Every test renders with the real moderngl context (llvmpipe here) at 64-96 px. HBAO's estimator
weights directions by solid angle and attenuates by W(d) = 1 - d^2 / R^2 of the first hit's
distance d (the module docstring), so its closed forms are not the contract's (tests/test_gtao.py
has those):
- a lone plane: AO = 1 (the contract: 1);
- a floor at distance c R from an infinite wall: AO = 1 - (1 - c)^2 / 2, 0.5 at the foot
  (the contract: 1 - (acos c - c sqrt(1 - c^2)) / pi, also 0.5 at the foot); without W
  (attenuation 0): 1 - (1 - c) / 2;
- parallel planes a gap h apart, R = 2h: AO = 1 - (1 - h/R)^2 = 0.75 (the contract: 0.25);
  without W: h / R = 0.5.
Tolerances are stated beside each assertion with the figure measured when they were set.
"""
from __future__ import annotations

import dataclasses
import math
import types
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (before anything that may import drjit)
from gipipe.scene.effects import EffectPlan
from gipipe.errors import BackendUnavailable, SettingsError
from gipipe.scene import load_stage

pytest.importorskip("moderngl")

from gipipe.backends.gl.hbao import HBAOBackend, HBAOSettings, hbao_constants  # noqa: E402
from gipipe.backends.registry import get_backend  # noqa: E402
from test_gtao import look_at, plane_stage, wall_ao, world_geometry  # noqa: E402, F401

ROOT = Path(__file__).resolve().parents[1]
STAGES = ROOT / "stages"
AO_PLAN = EffectPlan(frozenset({"ao"}), "authored", {})
# float32 rounding of neighbouring points on one plane: measured worst 1.1e-6 below 1 (64 px,
# 0-85 degrees); 1e-3 still catches any real self-occlusion.
PLANE_EPS = 1e-3
FAST = {"frames": 1, "warmup": 0}


@pytest.fixture(scope="module")
def backend():
    from gipipe.backends.gl.context import get_context

    try:
        get_context()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))
    return HBAOBackend()


def render(backend, scene, camera=None, preset="high", **overrides) -> np.ndarray:
    if camera is not None:
        scene = dataclasses.replace(scene, camera=camera)
    settings = backend.settings_for(preset, scene, **FAST, **overrides)
    return backend.render(scene, settings, AO_PLAN).aovs["ao"].data


def hbao_wall_ao(c, attenuation: float = 1.0):
    """HBAO's closed form at distance c (in radii) from an infinite wall's foot line."""
    c = np.clip(c, 0.0, 1.0)
    return 1.0 - 0.5 * (1.0 - c) ** (2 if attenuation else 1)


# --------------------------------------------------------------------------------------------
# Settings, presets, constants (no GL)
# --------------------------------------------------------------------------------------------

def test_registry_and_preset_ladder():
    backend = get_backend("hbao")
    assert isinstance(backend, HBAOBackend) and backend.effects == frozenset({"ao"})
    ladder = {name: (backend.presets[name]["directions"], backend.presets[name]["steps"])
              for name in ("low", "medium", "high", "ultra")}
    assert ladder == {"low": (4, 4), "medium": (8, 4), "high": (8, 6), "ultra": (16, 8)}
    assert backend.settings_for("default") == backend.settings_for("high")


def test_settings_reject_unknown_and_bad_values_and_round_trip():
    with pytest.raises(SettingsError, match="unknown setting"):
        HBAOSettings.from_dict({"direction": 3})
    for bad in ({"directions": 0}, {"steps": 40}, {"radius": -1.0}, {"radius": float("nan")},
                {"angle_bias": 90.0}, {"attenuation": 1.5}, {"strength": 0.0}, {"blur": 9},
                {"downsampling": 3}, {"seed": -1}):
        with pytest.raises(SettingsError):
            HBAOSettings.from_dict(bad)
    s = HBAOSettings.from_dict({"directions": "16", "angle_bias": "10", "radius": "0.25"})
    assert (s.directions, s.angle_bias, s.radius) == (16, 10.0, 0.25)
    assert HBAOSettings.from_dict(s.to_dict()) == s


def test_constants_are_a_pure_function_of_settings_camera_viewport():
    cam = look_at((0, 3, 3), (0, 0, 0), (0, 1, 0), fov_deg=50, resolution=(80, 40))
    projection = cam.projection_matrix()
    s = HBAOSettings()
    c = hbao_constants(s, projection, (80, 40), orthographic=False, radius=0.7)
    assert c == hbao_constants(s, projection, (80, 40), orthographic=False, radius=0.7)
    left, right, _, _ = cam.window
    assert c.radius_pixels == pytest.approx(0.7 / ((right - left) / 80), rel=1e-9)
    assert c.angle_bias == (1.0, 0.0)
    biased = hbao_constants(s.replace(angle_bias=30.0), projection, (80, 40),
                            orthographic=False, radius=0.7)
    assert biased.angle_bias == pytest.approx((math.sqrt(3) / 2, 0.5))
    assert c.defines == {"HBAO_DIRECTIONS": 8, "HBAO_STEPS": 6, "HBAO_ORTHOGRAPHIC": 0}
    # The radius arrives resolved: the template refuses one that is not a positive length.
    with pytest.raises(SettingsError):
        HBAOBackend.ao_radius(types.SimpleNamespace(ao_radius=0.0), s)


def test_plan_without_ao_computes_nothing(backend, plane_stage):
    plan = EffectPlan(frozenset({"direct"}), "authored", {})
    result = backend.render(plane_stage, backend.settings_for("high", plane_stage), plan)
    assert result.aovs == {} and result.timings_ms == {}


# --------------------------------------------------------------------------------------------
# Analytic cases
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("angle_deg", [0, 30, 60, 75, 85])
def test_lone_plane_is_unoccluded_at_every_view_angle(backend, plane_stage, angle_deg):
    """The tangent is taken per sample, so no bias is needed: AO >= 1 - eps at 0-85 degrees."""
    a = math.radians(angle_deg)
    cam = look_at((0.0, 3 * math.cos(a), 3 * math.sin(a)), (0, 0, 0),
                  (0, 0, -1) if angle_deg < 45 else (0, 1, 0), fov_deg=50, resolution=(64, 64))
    _, _, mask = world_geometry(plane_stage, cam)
    assert mask.sum() > 0.4 * mask.size
    for preset, overrides in (("low", {"blur": 0}), ("high", {}), ("ultra", {"blur": 0}),
                              ("high-half", {})):
        ao = render(backend, plane_stage, cam, preset, **overrides)
        assert ao[mask].min() >= 1 - PLANE_EPS, (angle_deg, preset, ao[mask].min())
        assert np.all(ao[~mask] == 1.0)


def test_lone_plane_orthographic(backend, plane_stage):
    """An orthographic camera (the zenith is then the camera axis everywhere): still 1."""
    a = math.radians(60)
    cam = look_at((0.0, 3 * math.cos(a), 3 * math.sin(a)), (0, 0, 0), (0, 1, 0),
                  resolution=(64, 64), orthographic_height=4.0)
    _, _, mask = world_geometry(plane_stage, cam)
    assert mask.sum() > 0.4 * mask.size
    ao = render(backend, plane_stage, cam, "high")
    assert ao[mask].min() >= 1 - PLANE_EPS, ao[mask].min()
    assert np.all(ao[~mask] == 1.0)


@pytest.fixture(scope="module")
def wall_foot():
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(96, 96))
    pw, nw, mask = world_geometry(scene)
    floor, wall = mask & (nw[..., 1] > 0.9), mask & (nw[..., 2] > 0.9)
    assert floor.sum() > 1000 and wall.sum() > 1000
    c = np.where(floor, pw[..., 2], pw[..., 1]) / scene.ao_radius   # to the foot line, radii
    return scene, mask, floor | wall, c


def test_wall_foot_matches_hbaos_closed_form(backend, wall_foot):
    scene, mask, faces, c = wall_foot
    truth = np.where(faces, hbao_wall_ao(c), 1.0)
    near, foot = mask & faces & (c < 1), mask & faces & (c < 0.05)
    assert foot.sum() >= 40
    # Measured (96 px, high 8x6, no blur): mean error +0.019 where the wall is within R (the
    # horizon missed between 6 steps), foot 0.583 vs 0.545; 32 x 32: +0.007, foot 0.541.
    # Beyond R, AO 1: measured min 0.999997.
    ao = render(backend, scene, None, "high", blur=0)
    error = ao - truth
    assert 0.0 < error[near].mean() < 0.04
    assert abs(ao[foot].mean() - truth[foot].mean()) < 0.06
    assert ao[mask & ~near].min() >= 1 - PLANE_EPS
    fine = render(backend, scene, None, "high", blur=0, directions=32, steps=32)
    assert abs((fine - truth)[near].mean()) < 0.5 * error[near].mean()
    assert abs(fine[foot].mean() - truth[foot].mean()) < 0.02    # measured 0.541 vs 0.545
    # And it is HBAO's form, not the contract's: the contract's is darker by 0.045 on average
    # here, more than the residual (measured error vs the contract: +0.052 at 32 x 32).
    contract = np.where(faces, wall_ao(c), 1.0)
    assert (fine - contract)[near].mean() > 0.03


def test_wall_foot_without_attenuation(backend, wall_foot):
    """attenuation 0 (a hard cut at R): 1 - (1 - c) / 2. Measured mean error +0.019 (8x6)."""
    scene, mask, faces, c = wall_foot
    truth = np.where(faces, hbao_wall_ao(c, 0.0), 1.0)
    near = mask & faces & (c < 1)
    ao = render(backend, scene, None, "high", blur=0, attenuation=0.0)
    assert 0.0 < (ao - truth)[near].mean() < 0.04


def test_angle_bias_removes_occlusion(backend, wall_foot):
    """Each degree of bias lifts the horizon: measured mean AO near the wall 0.861 unbiased
    (8x6, no blur), 0.889 at 10 degrees, 0.940 at 30 (preset nvidia); the foot 0.583, 0.651,
    0.786."""
    scene, mask, faces, c = wall_foot
    near = mask & faces & (c < 1)
    base = render(backend, scene, None, "high", blur=0)[near].mean()
    ten = render(backend, scene, None, "high", blur=0, angle_bias=10.0)[near].mean()
    thirty = render(backend, scene, None, "nvidia", blur=0)[near].mean()
    assert base + 0.01 < ten < thirty - 0.02


def test_parallel_planes_off_screen_top_is_invisible(backend):
    """The stage's own camera does not see the top plane: screen space reads 1 where the
    closed form is 0.75 (the method's blind spot, as GTAO's)."""
    scene = load_stage(STAGES / "parallel_planes.usda", resolution=(64, 64))
    _, nw, mask = world_geometry(scene)
    assert not np.any(mask & (nw[..., 1] < -0.5))
    assert render(backend, scene)[mask].min() >= 1 - PLANE_EPS


def test_parallel_planes_seen_from_between(backend):
    """A camera between the planes (gap 1, R = 2) looking along them. HBAO's closed form 0.75
    (0.5 without W); measured (96 px, bottom pixels 2-5 units away): high 0.774, 32 x 32 0.769;
    attenuation 0: 0.551, 32 x 32 0.528. The contract's 0.25 is far from all of them."""
    scene = load_stage(STAGES / "parallel_planes.usda", resolution=(96, 96))
    cam = look_at((0, 0.5, 0), (0, 0.5, -1), (0, 1, 0), fov_deg=60, resolution=(96, 96))
    pw, nw, mask = world_geometry(scene, cam)
    distance = np.linalg.norm(pw - np.array([0, 0.5, 0]), axis=-1)
    band = mask & (distance > 2) & (distance < 5)
    bottom, top = band & (nw[..., 1] > 0.9), band & (nw[..., 1] < -0.9)
    assert bottom.sum() > 500 and top.sum() > 500
    ao = render(backend, scene, cam, "high")
    for part in (bottom, top):
        assert abs(ao[part].mean() - 0.75) < 0.05, ao[part].mean()
    hard = render(backend, scene, cam, "high", attenuation=0.0)
    assert abs(hard[bottom].mean() - 0.5) < 0.08, hard[bottom].mean()
