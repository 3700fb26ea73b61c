"""DomeLight textures (lat-long, UsdLux/OpenEXR orientation) in every backend of the registry.

Analytic cases, 48 x 48 pixels with conftest's camera (z = 10 looking down -Z):
- Furnace-like: a dome textured with one colour c equals the untextured dome of colour c. A
  plane facing the camera, albedo rho, sees a full hemisphere of radiance L: direct = rho L.
- Orientation: a dome bright (L = 1) where the dome-frame direction has x > 0 and black
  elsewhere. A panel of normal n sees E(n) / pi = (1 + n_x) / 2 (a half-space sky), so the panel
  tilted towards +X gets rho (1 + sin 60) / 2 and the one tilted towards -X rho (1 - sin 60) / 2;
  turned 180 degrees about Y the dome swaps them. The sky is bright on the image's right half.
Deterministic backends must match to 2e-3 (the spherical-harmonic prefilter of a 64 x 32 map);
Monte Carlo ones (reference, bake) within 5 standard errors of the pixel mean plus 1 % for the
envmap's bilinear filtering across the hemisphere's edge.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import gipipe  # noqa: F401  (before mitsuba)
from gipipe.backends.registry import available_backends, get_backend
from gipipe.scene.effects import EffectPlan
from gipipe.errors import BackendUnavailable
from gipipe.scene.lights import latlong_directions
from gipipe.scene import load_stage

from conftest import stage_text
from test_conventions import SIZE, fast_settings, pixel, quad
from test_scene_materials import _write_image

ALBEDO = 0.5                         # the quads' displayColor
PLAN = EffectPlan(frozenset({"ao", "direct", "indirect", "emission"}), "authored")
MONTE_CARLO = {"reference", "bake"}
COLOUR = np.array([0.5, 1.0, 2.0])
SETTINGS = """
def RenderSettings "Settings"
{
    custom uniform float gipipe:ao:radius = 0.5
    uniform int2 resolution = (48, 48)
}
"""


def _dome(texture: str | None, colour=(1, 1, 1), rotate_y: float = 0.0) -> str:
    file = f"asset inputs:texture:file = @./{texture}@" if texture else ""
    return f"""
def DomeLight "Sky"
{{
    color3f inputs:color = {tuple(float(c) for c in colour)}
    {file}
    float3 xformOp:rotateXYZ = (0, {rotate_y}, 0)
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}}
"""


def _radiance_backends():
    names = []
    for name in sorted(available_backends()):
        if "direct" in get_backend(name).effects:
            names.append(name)
    return names


def _render(backend: str, path) -> dict[str, np.ndarray]:
    return {k: v.data for k, v in _render_result(backend, path).aovs.items()}


def _block(image: np.ndarray, x: float, y: float = 0.0, z: float = 0.0, half: int = 1):
    row, col = pixel(x, y, z)
    return image[row - half:row + half + 1, col - half:col + half + 1, :3].reshape(-1, 3)


def _close(backend: str, values: np.ndarray, expected, what: str) -> None:
    expected = np.broadcast_to(np.asarray(expected, float), values.shape[1:])
    mean = values.mean(axis=0)
    if backend in MONTE_CARLO:
        sem = values.std(axis=0, ddof=1) / math.sqrt(len(values))
        tolerance = 5 * sem + 0.01 * np.abs(expected) + 1e-3
    else:
        tolerance = 2e-3 * np.maximum(np.abs(expected), 1.0)
    assert np.all(np.abs(mean - expected) <= tolerance), \
        f"{backend} {what}: {mean} vs {expected} (tolerance {tolerance})"


@pytest.mark.parametrize("backend", _radiance_backends())
def test_uniform_texture_dome_equals_the_constant_dome(backend, tmp_path):
    _write_image(tmp_path / "sky.exr", np.broadcast_to(np.float32(COLOUR), (32, 64, 3)).copy(),
                 "float")
    plane = quad("Panel", 1.0)
    textured = tmp_path / "textured.usda"
    textured.write_text(stage_text(plane + _dome("sky.exr") + SETTINGS))
    constant = tmp_path / "constant.usda"
    constant.write_text(stage_text(plane + _dome(None, COLOUR) + SETTINGS))
    a, b = _render(backend, textured), _render(backend, constant)
    for aovs, what in ((a, "textured"), (b, "constant")):
        _close(backend, _block(aovs["direct"], 0.0), ALBEDO * COLOUR, f"{what} direct")
        _close(backend, _block(aovs["emission"], 0.0, 3.0), COLOUR, f"{what} sky")
    if backend not in MONTE_CARLO:
        np.testing.assert_allclose(a["direct"], b["direct"], rtol=2e-3, atol=1e-5)
        np.testing.assert_allclose(a["emission"], b["emission"], rtol=1e-6)


@pytest.mark.parametrize("backend", _radiance_backends())
@pytest.mark.parametrize("rotate_y", [0.0, 180.0])
def test_dome_bright_in_one_hemisphere_lights_the_panel_facing_it(backend, rotate_y, tmp_path):
    d, _ = latlong_directions(32, 64)
    _write_image(tmp_path / "half.exr", np.repeat((d[..., :1] > 0).astype(np.float32), 3, 2),
                 "float")
    panels = (quad("TowardsX", 0.8, rotate="(0, 60, 0)", translate="(1.2, 0, 0)")
              + quad("TowardsMinusX", 0.8, rotate="(0, -60, 0)", translate="(-1.2, 0, 0)"))
    path = tmp_path / "half.usda"
    path.write_text(stage_text(panels + _dome("half.exr", rotate_y=rotate_y) + SETTINGS))
    aovs = _render(backend, path)
    lit, unlit = ALBEDO * (1 + math.sin(math.radians(60))) / 2, \
        ALBEDO * (1 - math.sin(math.radians(60))) / 2
    bright_x = 1.0 if rotate_y == 0 else -1.0     # the world side the dome's bright half faces
    _close(backend, _block(aovs["direct"], 1.2 * bright_x), lit, "panel facing the bright half")
    _close(backend, _block(aovs["direct"], -1.2 * bright_x), unlit, "panel facing away")
    # The sky behind: rays towards -Z lean to +x on the image's right half.
    row = SIZE // 6
    right, left = aovs["emission"][row, SIZE - 4, :3], aovs["emission"][row, 3, :3]
    np.testing.assert_allclose(right if bright_x > 0 else left, 1.0, atol=1e-6)
    np.testing.assert_allclose(left if bright_x > 0 else right, 0.0, atol=1e-6)


def test_dome_texture_is_read_and_named(usda, tmp_path):
    _write_image(tmp_path / "sky.exr", np.full((2, 4, 3), 0.25, np.float32), "float")
    scene = load_stage(usda(quad("Panel", 1.0) + _dome("sky.exr", (2, 2, 2))))
    (dome,) = scene.lights
    assert dome.texture.shape == (2, 4, 3) and dome.texture_path.endswith("sky.exr")
    assert dome.describe()["mean_radiance"] == pytest.approx([0.5, 0.5, 0.5])
    assert not any("ignored" in w for w in scene.warnings)


@pytest.mark.parametrize("body, expected", [
    ('token inputs:texture:format = "mirroredBall"', "format 'mirroredBall' not supported"),
    ("", "not found"),
])
def test_unsupported_or_missing_dome_texture_is_named_in_a_warning(usda, tmp_path, body,
                                                                   expected):
    _write_image(tmp_path / "sky.exr", np.full((2, 4, 3), 0.25, np.float32), "float")
    text = _dome("nope.exr" if not body else "sky.exr").replace(
        "uniform token[] xformOpOrder", f"{body}\n    uniform token[] xformOpOrder")
    scene = load_stage(usda(quad("Panel", 1.0) + text))
    assert scene.lights[0].texture is None
    assert any(expected in w and "/World/Sky" in w for w in scene.warnings), scene.warnings


def test_broken_dome_texture_is_one_line_naming_it(usda, tmp_path, cli):
    (tmp_path / "sky.exr").write_bytes(b"not an image at all")
    path = usda(quad("Panel", 1.0) + _dome("sky.exr"))
    code, out, err = cli("info", path)
    assert code == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "sky.exr" in err and "/World/Sky" in err


SUN = """
def DistantLight "Sun"
{
    float inputs:angle = 0
    float inputs:intensity = 3.14159265
}
"""


def _render_result(backend: str, path):
    impl = get_backend(backend)
    try:
        impl.check_available()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))
    scene = load_stage(path)
    return impl.render(scene, fast_settings(backend, scene), PLAN.restricted(impl.effects))


@pytest.mark.parametrize("backend", _radiance_backends())
def test_zero_intensity_textured_dome_is_the_scene_without_it(backend, tmp_path):
    """A textured DomeLight of intensity 0 emits nothing: alone, every radiance AOV is 0 and
    finite; beside a sun (irradiance pi, albedo 0.5), the render equals the sun-only one (the
    same scene once the dome is left out: Monte Carlo backends' image means within 5 standard
    errors (from their variance layers, else the pixels' spread) plus 1e-4, the others to
    1e-6 per pixel). Mitsuba's envmap of an all-zero image filled the
    reference with NaN (nearly one a pixel), set to 0 in the image."""
    _write_image(tmp_path / "sky.exr", np.broadcast_to(np.float32(COLOUR), (32, 64, 3)).copy(),
                 "float")
    dark = _dome("sky.exr").replace("color3f inputs:color", "float inputs:intensity = 0\n"
                                    "    color3f inputs:color")
    plane = quad("Panel", 1.0)
    alone, with_sun, sun_only = (tmp_path / f"{name}.usda" for name in ("alone", "sun", "only"))
    alone.write_text(stage_text(plane + dark + SETTINGS))
    with_sun.write_text(stage_text(plane + dark + SUN + SETTINGS))
    sun_only.write_text(stage_text(plane + SUN + SETTINGS))
    result = _render_result(backend, alone)
    radiance = [name for name in ("direct", "indirect", "emission", "beauty")
                if name in result.aovs]
    assert radiance and not any(result.non_finite().get(name, 0) for name in radiance), \
        result.non_finite()
    for name in radiance:
        data = result.aovs[name].data
        assert np.all(np.isfinite(data)) and np.abs(data).max() == 0.0, name
    a, b = _render_result(backend, with_sun), _render_result(backend, sun_only)
    assert not any(a.non_finite().values()), a.non_finite()
    for name in radiance:
        x, y = a.aovs[name].data[..., :3], b.aovs[name].data[..., :3]
        if backend in MONTE_CARLO:
            n = x.shape[0] * x.shape[1]
            va, vb = a.aovs[name].variance, b.aovs[name].variance
            se = (np.sqrt((va[..., :3] + vb[..., :3]).sum(axis=(0, 1))) / n if va is not None
                  and vb is not None else np.sqrt(2 * x.reshape(-1, 3).var(axis=0) / n))
            assert np.all(np.abs(x.mean(axis=(0, 1)) - y.mean(axis=(0, 1))) <= 5 * se + 1e-4), name
        else:
            np.testing.assert_allclose(x, y, atol=1e-6, err_msg=name)
    if "direct" in a.aovs:
        _close(backend, _block(a.aovs["direct"].data, 0.0), ALBEDO, "panel under the sun")
