"""The ``probes`` backend's known answers (gipipe/backends/mitsuba/probes.py, gl/probes.py).

Analytic answers first, each on a stage built here (small grids, 24 x 24 pixels, few rays):
- white furnace, emission 1 and albedo 0: every probe's irradiance is pi in every direction, and
  the view's light on an albedo-rho surface is rho (direct: the emitters are lights);
- the same furnace at albedo 1/2: radiance 1 + 1/2 + 1/4 + ... = 2, so the indirect irradiance
  is pi (L - Le = 1) and the view's indirect on an albedo-rho surface is rho;
- one distant light of irradiance E, nothing else: the SH L2 irradiance at every probe is
  E (1/4 + x/2 + (5/32)(3x^2 - 1)), x = n . l, the L2 truncation of E max(x, 0): 1.0625 E at
  x = 1 (not E), 0.094 E at the horizon (not 0) and 0.0625 E at x = -1 (not 0). That ringing is
  the basis, not a bug: a bug would miss these numbers;
then the grid, validity, dynamic prims (a shot bakes once) and similarity invariance.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (before mitsuba)
from gipipe.backends.registry import get_backend
from gipipe.scene.effects import EffectPlan
from gipipe.errors import SettingsError
from gipipe.scene import load_stage

SIZE = 24
PLAN = EffectPlan(frozenset({"direct", "indirect", "emission"}), "authored")
FAST = {"frames": 1, "warmup": 0, "rays": 64, "light_samples": 4, "probes_per_axis": 3}


def material(name: str, albedo: float, emission: float = 0.0) -> str:
    return f"""
def Material "{name}"
{{
    token outputs:surface.connect = </World/{name}/Surface.outputs:surface>
    def Shader "Surface"
    {{
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor = ({albedo}, {albedo}, {albedo})
        color3f inputs:emissiveColor = ({emission}, {emission}, {emission})
        float inputs:roughness = 1
        token outputs:surface
    }}
}}
"""


def face(name: str, corners, normal, look: str, extra: str = "") -> str:
    """A quad through ``corners`` (4, 3), wound so that its normal is ``normal``."""
    c = np.asarray(corners, float)
    if np.dot(np.cross(c[1] - c[0], c[2] - c[0]), normal) < 0:
        c = c[::-1]
    points = ", ".join(f"({x:.9g}, {y:.9g}, {z:.9g})" for x, y, z in c)
    return f"""
def Mesh "{name}" (prepend apiSchemas = ["MaterialBindingAPI"])
{{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [{points}]
    uniform bool doubleSided = 0
    rel material:binding = </World/{look}>
    {extra}
}}
"""


def box_faces(half: float, look: str) -> str:
    """The six inward-facing walls of the cube [-half, half]^3."""
    out = []
    for axis in range(3):
        for sign in (-1, 1):
            u, v = [a for a in range(3) if a != axis]
            corners = []
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = [0.0, 0.0, 0.0]
                p[axis], p[u], p[v] = sign * half, a * half, b * half
                corners.append(p)
            normal = np.zeros(3)
            normal[axis] = -sign
            out.append(face(f"Wall{axis}{'np'[sign > 0]}", corners, normal, look))
    return "".join(out)


def receiver(z: float, half: float, look: str) -> str:
    """The dynamic albedo-rho panel facing the camera (+Z), left out of the bake."""
    corners = [(-half, -half, z), (half, -half, z), (half, half, z), (-half, half, z)]
    return face("Receiver", corners, (0, 0, 1), look, "custom bool gipipe:dynamic = 1")


def camera(z: float, near: float = 0.01, far: float = 100.0) -> str:
    return f"""
def Camera "Camera"
{{
    float focalLength = 50
    float horizontalAperture = 36
    float verticalAperture = 36
    float2 clippingRange = ({near:.9g}, {far:.9g})
    double3 xformOp:translate = (0, 0, {z:.9g})
    uniform token[] xformOpOrder = ["xformOp:translate"]
}}
"""


def render_settings(ao_radius: float = 0.5) -> str:
    return f"""
def RenderSettings "Settings"
{{
    custom uniform float gipipe:ao:radius = {ao_radius:.9g}
    uniform int2 resolution = ({SIZE}, {SIZE})
}}
"""


def write_stage(tmp_path, name: str, body: str):
    path = tmp_path / f"{name}.usda"
    path.write_text('#usda 1.0\n(\n    defaultPrim = "World"\n    metersPerUnit = 1\n'
                    f'    upAxis = "Y"\n)\n\ndef Xform "World"\n{{\n{body}\n}}\n')
    return load_stage(path)


def furnace(tmp_path, albedo: float):
    return write_stage(tmp_path, f"furnace_{albedo}", material("Wall", albedo, 1.0)
                       + material("Grey", 0.5) + box_faces(1.0, "Wall")
                       + receiver(-0.5, 0.3, "Grey") + camera(0.9) + render_settings())


def bake(scene, **overrides):
    from gipipe.backends.mitsuba.probes import bake_probes

    backend = get_backend("probes")
    return bake_probes(scene, backend.settings_for("default", scene, **{**FAST, **overrides}))


def directions(count: int = 40, seed: int = 1) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(count, 3))
    return np.vstack([np.eye(3), -np.eye(3), d / np.linalg.norm(d, axis=1, keepdims=True)])


def irradiance(field_sh: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(P, n, 3) E(n) of every probe."""
    from gipipe.backends.mitsuba.probes import evaluate_sh

    return np.stack([evaluate_sh(c, normals) for c in field_sh])


@pytest.fixture(autouse=True)
def fresh_cache():
    from gipipe.backends.mitsuba.probes import clear_memory_cache

    clear_memory_cache()
    yield
    clear_memory_cache()


# --------------------------------------------------------------------------------------------
# Known answers
# --------------------------------------------------------------------------------------------

# Every ray of the emission-1 furnace returns exactly 1, so the only error is the quadrature of
# a constant by 64 rotated Fibonacci directions (the L1 and L2 sums of Y(d_j) are not exactly 0).
# Measured: max |E - pi| / pi = 3.8e-3 over 12 seeds x 27 probes x 46 normals; the view's rho,
# 2.9e-3 off. The tolerance leaves 2.6x.
FURNACE_QUADRATURE = 1e-2


def test_white_furnace_every_probe_sees_pi_and_the_view_gives_rho(tmp_path):
    scene = furnace(tmp_path, albedo=0.0)
    field = bake(scene)
    assert field.valid.all() and field.dynamic == ("/World/Receiver",)
    e = irradiance(field.irradiance_direct, directions())
    np.testing.assert_allclose(e, math.pi, rtol=FURNACE_QUADRATURE)
    np.testing.assert_allclose(field.irradiance_indirect, 0.0, atol=1e-6)   # albedo 0: no bounce
    backend = get_backend("probes")
    result = backend.render(scene, backend.settings_for("baked-direct", scene, **FAST), PLAN)
    centre = result.aovs["direct"].data[SIZE // 2, SIZE // 2]
    np.testing.assert_allclose(centre, 0.5, rtol=FURNACE_QUADRATURE)        # rho = 0.5
    np.testing.assert_allclose(result.aovs["indirect"].data[SIZE // 2, SIZE // 2], 0.0,
                               atol=1e-6)


def test_white_furnace_at_albedo_one_half_gives_indirect_rho(tmp_path):
    """L = Le / (1 - a) = 2: what bounced (L - Le = 1) is the indirect field, E = pi.

    The paths end by Russian roulette (unbiased), so each probe is a Monte Carlo estimate: the
    probes are independent, and their mean must be within 4 standard errors (from the probes'
    own spread) of pi, every probe within 5 standard deviations."""
    scene = furnace(tmp_path, albedo=0.5)
    field = bake(scene, bounces=60, rays=128)
    # One value per probe (the probes are the independent estimates; grey: one channel).
    e = irradiance(field.irradiance_indirect, np.array([[0.0, 0.0, 1.0]]))[:, 0, 0]
    spread = e.std(ddof=1)
    assert 0 < spread < 0.1 * math.pi
    assert abs(e.mean() - math.pi) < 4 * spread / math.sqrt(len(e))
    assert np.all(np.abs(e - math.pi) < 5 * spread)
    backend = get_backend("probes")
    result = backend.render(scene, backend.settings_for("baked-direct", scene, bounces=60,
                                                        **{**FAST, "rays": 128}), PLAN)
    centre = result.aovs["indirect"].data[SIZE // 2 - 1:SIZE // 2 + 1, SIZE // 2 - 1:SIZE // 2 + 1]
    # The view blends 8 probes: its error is at most the probes' (rho / pi times it).
    assert np.all(np.abs(centre - 0.5) < 5 * 0.5 / math.pi * spread)


def l2_clamped_cosine(x: np.ndarray) -> np.ndarray:
    """The SH L2 truncation of max(x, 0) (Ramamoorthi & Hanrahan 2001): what probes store."""
    return 0.25 + x / 2 + (5 / 32) * (3 * x * x - 1)


def test_a_distant_light_gives_the_l2_truncation_of_the_clamped_cosine(tmp_path):
    sun = """
def DistantLight "Sun"
{
    float inputs:intensity = 2
    float inputs:angle = 0
    float3 xformOp:rotateXYZ = (-40, 25, 0)
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}
"""
    scene = write_stage(tmp_path, "sun", material("Grey", 0.5) + receiver(0.0, 1.0, "Grey")
                        + sun + camera(5.0) + render_settings())
    light = scene.lights[0]
    toward_light = -np.asarray(light.normal, float)       # normal: where the light travels
    field = bake(scene)
    normals = directions()
    x = normals @ toward_light
    expected = np.asarray(light.irradiance, float)[None, None, :] \
        * l2_clamped_cosine(x)[None, :, None]
    # One delta light: every emitter sample picks it, so the value is exact up to float32 (the
    # direction and weight come back as float32; measured max |error| 7e-7 E).
    np.testing.assert_allclose(irradiance(field.irradiance_direct, normals),
                               np.broadcast_to(expected, (field.grid.count,) + expected.shape[1:]),
                               rtol=0, atol=1e-5 * float(np.max(light.irradiance)))
    assert l2_clamped_cosine(np.array([1.0, 0.0, -1.0])) == pytest.approx([1.0625, 0.09375,
                                                                           0.0625])
    np.testing.assert_allclose(field.irradiance_indirect, 0.0, atol=1e-6)


# --------------------------------------------------------------------------------------------
# The grid, validity, dynamic prims
# --------------------------------------------------------------------------------------------

def test_the_grid_tiles_the_bounds_at_cell_centres_and_refuses_past_its_cap():
    from gipipe.backends.mitsuba.probes import probe_grid

    grid = probe_grid([[0, 0, 0], [4, 2, 0]], 0.0, 4, 4096)
    assert grid.counts == (4, 2, 2)              # z has no extent: a probe either side
    np.testing.assert_allclose(grid.cell, [1, 1, 1])
    np.testing.assert_allclose(grid.positions[[0, -1]], [[0.5, 0.5, -0.5], [3.5, 1.5, 0.5]])
    with pytest.raises(SettingsError, match=r"4 x 2 x 2 = 16 probes exceeds max_probes=8; "
                                            r"raise max_probes or the spacing"):
        probe_grid([[0, 0, 0], [4, 2, 0]], 0.0, 4, 8)


def test_a_grid_past_its_cap_is_one_line_and_exit_2(cli, tmp_path):
    root = Path(__file__).resolve().parents[1]
    code, out, err = cli("render", root / "stages" / "cornell_box.usda", "--backend", "probes",
                         "--set", "max_probes=8", "--resolution", "8x8", "--out", tmp_path)
    assert code == 2 and "Traceback" not in err
    lines = [line for line in err.splitlines() if "max_probes" in line]
    assert lines == ["gipipe: error: probes: a grid of 8 x 8 x 8 = 512 probes exceeds "
                     "max_probes=8; raise max_probes or the spacing"]
    assert not (tmp_path / "cornell_box").exists() or not any(
        (tmp_path / "cornell_box").rglob("aovs.exr"))


def test_octahedral_maps_round_trip():
    from gipipe.backends.mitsuba.probes import octahedral_decode, octahedral_encode

    d = directions(200)
    np.testing.assert_allclose(octahedral_decode(octahedral_encode(d)), d, atol=1e-12)


def test_invalid_probes_are_counted_and_filled_from_valid_neighbours(tmp_path):
    """A solid cube in the middle of a closed room: the probe inside it sees only back faces."""
    from gipipe.backends.mitsuba.probes import _fill_invalid, probe_grid

    grid = probe_grid([[0, 0, 0], [3, 3, 3]], 1.0, 3, 100)
    valid = np.ones(27, bool)
    valid[13] = False                            # the centre
    values = np.arange(27, dtype=float)[:, None]
    values[13] = -100.0
    assert _fill_invalid(grid, valid, [values]) == 1
    weights = np.array([1 / (dx * dx + dy * dy + dz * dz) for dz in (-1, 0, 1)
                        for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dx, dy, dz) != (0, 0, 0)])
    neighbours = [i for i in range(27) if i != 13]
    assert values[13, 0] == pytest.approx(weights @ np.array(neighbours) / weights.sum())

    cube = material("Grey", 0.5) + box_faces(1.5, "Grey").replace("Wall", "Room")
    solid = []
    for axis in range(3):
        for sign in (-1, 1):
            u, v = [a for a in range(3) if a != axis]
            corners = []
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = [0.0, 0.0, 0.0]
                p[axis], p[u], p[v] = sign * 0.4, a * 0.4, b * 0.4
                corners.append(p)
            normal = np.zeros(3)
            normal[axis] = sign                  # outward: the cube is solid
            solid.append(face(f"Cube{axis}{'np'[sign > 0]}", corners, normal, "Grey"))
    light = '\ndef SphereLight "Bulb"\n{\n    float inputs:radius = 0.1\n' \
            '    double3 xformOp:translate = (0, 1.2, 0.6)\n' \
            '    uniform token[] xformOpOrder = ["xformOp:translate"]\n}\n'
    scene = write_stage(tmp_path, "solid", cube + "".join(solid) + light + camera(1.4)
                        + render_settings())
    field = bake(scene)
    assert field.grid.counts == (3, 3, 3)
    assert not field.valid[13] and field.valid.sum() == 26
    assert "26 valid, 1 invalid" in field.log[0] and "1 filled from neighbours" in field.log[0]


def test_a_shot_whose_only_motion_is_a_dynamic_prim_bakes_once(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    backend = get_backend("probes")
    fields = []
    for time in (0.0, 8.0):
        scene = load_stage(root / "stages" / "moving_occluder.usda", time=time,
                           resolution=(16, 16))
        result = backend.render(scene, backend.settings_for("default", scene, **FAST), PLAN)
        fields.append(result.metadata)
    assert fields[0]["probes"]["key"] == fields[1]["probes"]["key"]
    assert fields[0]["bake_cached"] is False and fields[1]["bake_cached"] is True
    assert fields[0]["dynamic_prims"] == ["/World/Geometry/Occluder/Box"]
    assert fields[1]["bake_ms"] == fields[0]["bake_ms"]     # the one-off cost, as first baked


def test_timings_json_has_the_one_off_bake_and_the_resident_memory(tmp_path):
    import json

    from gipipe.backends.base import is_one_off_pass
    from gipipe.render import write_result

    scene = furnace(tmp_path, albedo=0.0)
    backend = get_backend("probes")
    result = backend.render(scene, backend.settings_for("default", scene, **FAST), PLAN)
    timings = json.loads((write_result(result, tmp_path / "out", "furnace")
                          / "timings.json").read_text())
    assert {"bake", "gbuffer", "probe_lighting"} <= set(timings["passes_ms"])
    # One-off: the probes' bake and raster's static shadow maps (`is_one_off_pass`).
    one_off = sum(v for k, v in timings["passes_ms"].items() if is_one_off_pass(k))
    assert timings["passes_ms"]["bake"] > 0 and result.bake_ms == pytest.approx(one_off)
    assert result.frame_ms == pytest.approx(sum(timings["passes_ms"].values()) - result.bake_ms)
    r = backend.settings_for("default").depth_resolution
    per_probe = 2 * 9 * 3 * 4 + r * r * 2 * 4 + 1      # two SH fields, moments, validity
    assert timings["memory_bytes"] == 27 * per_probe


def test_the_bias_and_grid_uniforms_are_one_pure_function():
    from gipipe.backends.gl.probes import NORMAL_BIAS_CELLS, VIEW_BIAS_CELLS, probe_constants
    from gipipe.backends.mitsuba.probes import probe_grid

    backend = get_backend("probes")
    grid = probe_grid([[0, 0, 0], [4, 2, 1]], 0.5, 8, 4096)
    c = probe_constants(backend.settings_for("default"), grid, [1, 1, 1], False, 7)
    assert c["u_normal_bias"] == pytest.approx(NORMAL_BIAS_CELLS * 0.5)
    assert c["u_view_bias"] == pytest.approx(VIEW_BIAS_CELLS * 0.5)
    assert c["u_first"] == pytest.approx((-0.75, -0.75, -0.75))
    assert c["u_counts"] == (8, 4, 2) and c["u_visibility"] == 1
    c = probe_constants(backend.settings_for("no-visibility", normal_bias=0.3), grid, [0, 0, 0],
                        True, 7)
    assert c["u_normal_bias"] == 0.3 and c["u_visibility"] == 0 and c["u_orthographic"] == 1


# --------------------------------------------------------------------------------------------
# Similarity invariance
# --------------------------------------------------------------------------------------------

def corner_stage(tmp_path, scale: float):
    """A floor, a back wall and a red side wall under a sun and a dome, every length x scale."""
    s = scale
    floor = face("Floor", [(-s, -s, -s), (s, -s, -s), (s, -s, s), (-s, -s, s)], (0, 1, 0),
                 "Grey")
    back = face("Back", [(-s, -s, -s), (s, -s, -s), (s, s, -s), (-s, s, -s)], (0, 0, 1), "Grey")
    side = face("Side", [(-s, -s, -s), (-s, s, -s), (-s, s, s), (-s, -s, s)], (1, 0, 0), "Red")
    lights = """
def DistantLight "Sun"
{
    float inputs:intensity = 3
    float inputs:angle = 0
    float3 xformOp:rotateXYZ = (-50, -30, 0)
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}
def DomeLight "Sky"
{
    float inputs:intensity = 0.3
}
"""
    red = material("Red", 0.6).replace("(0.6, 0.6, 0.6)", "(0.7, 0.2, 0.1)", 1)
    return write_stage(tmp_path, f"corner_{scale:g}", material("Grey", 0.6) + red
                       + floor + back + side + lights + camera(3.5 * s, 0.01 * s, 100 * s)
                       + render_settings(0.5 * s))


# Same seed, same rays in the same camera-relative Mitsuba frame (lengths in AO radii, which scale
# with the stage): the scales differ only by float rounding. Measured at 24 x 24: max |difference|
# of the indirect images 4.8e-7 (1e-3) and 2.8e-7 (1e3) of their peak. The tolerance leaves 20x
# (a path whose hit flipped with rounding would show as one larger difference).
INVARIANCE_RTOL = 1e-5
# Raster's direct light (its shadow maps, not the probes) differs by up to 3.2e-5 of its peak
# (measured: 1.6e-5 at 1e-3, 3.2e-5 at 1e3): 3x that.
DIRECT_INVARIANCE_RTOL = 1e-4


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_a_scaled_stage_with_scaled_spacing_gives_the_same_image(tmp_path, scale):
    backend = get_backend("probes")
    images = []
    for s in (1.0, scale):
        scene = corner_stage(tmp_path, s)
        settings = backend.settings_for("default", scene, **{**FAST, "spacing": 0.8 * s})
        result = backend.render(scene, settings, PLAN)
        images.append((result.aovs["indirect"].data, result.aovs["direct"].data))
    (ind1, dir1), (ind2, dir2) = images
    assert ind1.max() > 0.01
    np.testing.assert_allclose(ind2, ind1, atol=INVARIANCE_RTOL * ind1.max())
    np.testing.assert_allclose(dir2, dir1, atol=DIRECT_INVARIANCE_RTOL * dir1.max())


# --------------------------------------------------------------------------------------------
# Leaks: the two-rooms stage
# --------------------------------------------------------------------------------------------

TWO_ROOMS = Path(__file__).resolve().parents[1] / "stages" / "two_rooms.usda"
TWO_ROOMS_SIZE = (48, 36)
# Measured at 48 x 36, the default grid (8 x 6 x 7) and 256 rays per probe, seeds 0..2: the
# dark room's mean indirect is 0.0041..0.0043 with visibility none, 0.00028..0.00029 with
# chebyshev (14.7x..14.9x; the leak is the half cell next to the shared wall); the lit room's
# squared error against a 256 spp reference (its noise variance subtracted) goes from
# 1.4e-4..1.6e-4 to 5.4e-5..7.6e-5: the test keeps Chebyshev from paying for the dark room there.
LEAK_RATIO = 10.0
LIT_ERROR_GROWTH = 1.2


@pytest.mark.skipif(not TWO_ROOMS.is_file(), reason="stages/two_rooms.usda is not built here")
def test_chebyshev_visibility_stops_the_leak_through_a_thin_wall():
    """Two closed rooms share a wall 1/20 of the probe spacing thick, one lit. The camera looks
    straight down at the floors (x < 0 lit, x > 0 dark; the wall is at x = 0)."""
    scene = load_stage(TWO_ROOMS, resolution=TWO_ROOMS_SIZE)
    backend = get_backend("probes")
    plan = EffectPlan(frozenset({"indirect"}), "authored")
    indirect = {}
    for visibility in ("none", "chebyshev"):
        settings = backend.settings_for("default", scene, visibility=visibility, frames=1,
                                        warmup=0)
        indirect[visibility] = backend.render(scene, settings, plan).aovs["indirect"].data
    reference = get_backend("reference")
    truth = reference.render(scene, reference.settings_for(
        "default", scene, spp=256, materials="diffuse", cache_dir="off",
        pixel_sampling="centre"), plan).aovs["indirect"]
    # Where each pixel centre's ray meets the floor (y = 0): x > 0 is the dark room. The wall is
    # 0.0253 thick; pixels within a wall thickness of it are neither room.
    origins, directions = scene.camera.primary_rays()
    x = origins[..., 0] - origins[..., 1] / directions[..., 1] * directions[..., 0]
    dark, lit = x > 0.0253, x < -0.0253
    leak = {v: float(image[dark].mean()) for v, image in indirect.items()}
    assert leak["none"] > 0                                 # the leak is there to stop
    assert leak["chebyshev"] * LEAK_RATIO <= leak["none"], leak
    noise = float(truth.variance[lit].mean())
    error = {v: float(((image - truth.data)[lit] ** 2).mean()) - noise
             for v, image in indirect.items()}
    assert error["chebyshev"] <= LIT_ERROR_GROWTH * error["none"], error
