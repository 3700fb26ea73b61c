"""Hostile lights: every UsdLux light type (and an emissive mesh) with extreme inputs, run
through the in-process CLI: ``gipipe info --json``, ``gipipe render`` with every registered
backend (16x16) and ``gipipe score`` on two of them.

Each case must either load, with every number ``info`` prints finite and every backend's EXR
finite (or that backend refused in one line, e.g. for effects it does not produce), or be
refused in ONE line naming the file and the light prim; never a traceback, an internal error
or NaN. The rule (docs/lights.md, "Range"): a light's radiance, irradiance or intensity must be
finite and at most `MAX_LIGHT_QUANTITY` in magnitude; one that rounds to 0 (exposure -1100, or
intensity 0 whatever the exposure) is valid and left out, like any light of intensity 0.
"""
from __future__ import annotations

import csv
import dataclasses
import importlib
import json
import math

import numpy as np
import pytest

from conftest import registered_backends, stage_text
from gipipe.scene.lights import MAX_LIGHT_QUANTITY

QUAD = """def Mesh "M"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)]
    uniform token subdivisionScheme = "none"
}
"""
# Above the quad, facing it (rect, disk and distant lights emit along local -Z).
PLACE = '    double3 xformOp:translate = (0, 0, 3)\n    uniform token[] xformOpOrder = ' \
        '["xformOp:translate"]\n'


def light(kind: str, *attrs: str, place: str = PLACE) -> str:
    return f'def {kind} "L"\n{{\n{place}' + "".join(f"    {a}\n" for a in attrs) + "}\n"


def emissive(color: str) -> str:
    """A 2 x 2 quad above the floor, facing it, whose UsdPreviewSurface emits ``color``."""
    return f"""def Mesh "E" (prepend apiSchemas = ["MaterialBindingAPI"])
{{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-1, -1, 3), (-1, 1, 3), (1, 1, 3), (1, -1, 3)]
    uniform token subdivisionScheme = "none"
    rel material:binding = </World/Glow>
}}
def Material "Glow"
{{
    token outputs:surface.connect = </World/Glow/S.outputs:surface>
    def Shader "S"
    {{
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:emissiveColor = {color}
        token outputs:surface
    }}
}}
"""


def textured_dome(tmp_path, texel: float, intensity: float) -> str:
    """A DomeLight whose 4 x 2 lat-long EXR is 1 but for one texel of ``texel``."""
    import OpenImageIO as oiio

    image = np.ones((2, 4, 3), np.float32)
    image[0, 0] = texel
    path = tmp_path / "sky.exr"
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(4, 2, 3, oiio.FLOAT))
    out.write_image(image)
    out.close()
    return light("DomeLight", f"float inputs:intensity = {intensity}",
                 f"asset inputs:texture:file = @{path}@", 'token inputs:texture:format = "latlong"')


KINDS = ("SphereLight", "RectLight", "DiskLight", "DistantLight", "DomeLight")
REFUSED = {
    # 2^1100 overflows float64: an OverflowError (exit 1, "internal error") before.
    **{f"{kind}_exposure_1100": (light(kind, "float inputs:exposure = 1100"), "/World/L",
                                 "beyond float64") for kind in KINDS},
    # 5e29 nits passed the old bound (1e30) and every MSE of it was inf in float32: the score
    # ended in "math domain error".
    **{f"{kind}_intensity_5e29": (light(kind, "float inputs:intensity = 5e29"), "/World/L",
                                  f"at most {MAX_LIGHT_QUANTITY:.0e}") for kind in KINDS},
    # An authored 1e16 is 1.00000003e16 once stored as a float32: above the bound, and the
    # message shows the digits that say so (three would read "1e+16; at most 1e+16").
    "sphere_intensity_1e16": (light("SphereLight", "float inputs:intensity = 1e16"), "/World/L",
                              "is 1.00000003e+16; at most 1e+16"),
    "emissive_5e29": (emissive("(5e29, 5e29, 5e29)"), "/World/E",
                      f"at most {MAX_LIGHT_QUANTITY:.0e}"),
    "sphere_negative_1e20": (light("SphereLight", "color3f inputs:color = (1, -1e20, 1)"),
                             "/World/L", "1e+20"),
    "point_radius_1e19": (light("SphereLight", "float inputs:radius = 1e19",
                                "bool treatAsPoint = 1"), "/World/L", "light intensity"),
    # A world radius of 1e200: its area (r^2) overflowed float64 in Python (OverflowError).
    "sphere_scaled_1e200": (light("SphereLight", place='    double3 xformOp:scale = (1e200, '
                                  '1e200, 1e200)\n    uniform token[] xformOpOrder = '
                                  '["xformOp:scale"]\n'), "/World/L", "light radius reaches"),
    # The mean of the texture (5e17 / 8 x 1e6) is within float32, its brightest texel is not.
    "dome_texel_1e12": ("dome texture", "/World/L", "brightest texel"),
}
LOADS = {
    "SphereLight_exposure_minus_1100": light("SphereLight", "float inputs:exposure = -1100"),
    "RectLight_intensity_0_exposure_1100": light("RectLight", "float inputs:intensity = 0",
                                                 "float inputs:exposure = 1100"),
    "SphereLight_intensity_9e15": light("SphereLight", "float inputs:intensity = 9e15"),
    "SphereLight_radius_1e-30": light("SphereLight", "float inputs:radius = 1e-30"),
    "point_radius_1e-30": light("SphereLight", "float inputs:radius = 1e-30",
                                "bool treatAsPoint = 1"),
    "RectLight_1e30_by_1e-30": light("RectLight", "float inputs:width = 1e30",
                                     "float inputs:height = 1e-30"),
    "DiskLight_radius_1e30_normalized": light("DiskLight", "float inputs:radius = 1e30",
                                              "bool inputs:normalize = 1"),
    "DistantLight_angle_1e-30": light("DistantLight", "float inputs:angle = 1e-30"),
    "DistantLight_angle_180": light("DistantLight", "float inputs:angle = 180",
                                    "float inputs:intensity = 1e15"),
    "DomeLight_intensity_9e15": light("DomeLight", "float inputs:intensity = 9e15"),
    "emissive_1e15": emissive("(1e15, 1e15, 1e15)"),
}


def write_stage(usda, tmp_path, body: str):
    if body == "dome texture":
        body = textured_dome(tmp_path, 1e12, 1e6)
    return usda(QUAD + body)


def one_line(result, *needles) -> str:
    code, out, err = result
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, (code, out, err)
    assert "Traceback" not in out + err and "internal error" not in err, err
    assert len(lines) == 1 and lines[0].startswith("gipipe: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def finite_info(result) -> dict:
    code, out, err = result
    assert code == 0, err
    assert "Traceback" not in out + err
    data = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} in info --json"))
    flat = json.dumps(data)
    assert "NaN" not in flat and "Infinity" not in flat
    return data


def has_setting(backend: str, name: str) -> bool:
    from gipipe.backends.registry import available_backends

    module, cls = available_backends()[backend].split(":")
    settings = getattr(importlib.import_module(module), cls).Settings
    return name in {f.name for f in dataclasses.fields(settings)}


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_light_out_of_range_is_refused_in_one_line(cli, usda, tmp_path, name):
    body, prim, needle = REFUSED[name]
    path = write_stage(usda, tmp_path, body)
    one_line(cli("info", "--json", path), f"{path}:{prim}", needle)
    backend = registered_backends()[0]
    one_line(cli("render", path, "--backend", backend, "--resolution", "16x16",
                 "--out", tmp_path / "out"), f"{path}:{prim}", needle)


@pytest.mark.parametrize("name", sorted(LOADS))
def test_extreme_light_loads_and_renders_finite_in_every_backend(cli, usda, tmp_path, name):
    from gipipe.io.exr import read_layers

    path = usda(QUAD + LOADS[name])
    data = finite_info(cli("info", "--json", path))
    for light in data["lights"]:
        values = [abs(v) for key in ("radiance", "irradiance", "intensity")
                  for v in light.get(key, [])]
        assert max(values) <= MAX_LIGHT_QUANTITY, light
    for backend in registered_backends():
        out = tmp_path / "out" / backend
        spp = ["--spp", "4"] if has_setting(backend, "spp") else []
        code, stdout, err = result = cli("render", path, "--backend", backend,
                                         "--resolution", "16x16", *spp, "--out", out)
        if code == 2:       # e.g. a stage asking for effects this backend does not produce
            one_line(result, str(path))
            continue
        assert code == 0 and "Traceback" not in stdout + err, (backend, code, err)
        layers, _ = read_layers(next(out.rglob("aovs.exr")))
        bad = [layer for layer, image in layers.items() if not np.all(np.isfinite(image))]
        assert not bad, f"{backend}: non-finite layers {bad}"


def test_score_of_the_brightest_light_allowed_is_finite(cli, usda, tmp_path):
    """A light at 0.9 `MAX_LIGHT_QUANTITY` scores (its squared errors fit float32) in every
    backend that lights directly and is not Monte Carlo; one of 5e29 nits is refused before any
    work (it used to end in "math domain error")."""
    backends = ",".join(registered_backends(
        lambda b: not b.monte_carlo and "direct" in b.effects))
    path = usda(QUAD + light("SphereLight", f"float inputs:intensity = "
                                            f"{0.9 * MAX_LIGHT_QUANTITY:g}"))
    code, out, err = cli("score", path, "--backends", backends, "--resolution", "16x16",
                         "--spp", "4", "--no-flip", "--out", tmp_path / "score")
    assert code == 0 and "Traceback" not in out + err and "failed" not in err, err
    with open(tmp_path / "score" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows
    for row in rows:
        for key in ("mse", "relmse", "smape"):
            if row.get(key) not in (None, ""):
                assert math.isfinite(float(row[key])), row

    bright = usda(QUAD + light("SphereLight", "float inputs:intensity = 5e29"), "bright.usda")
    one_line(cli("score", bright, "--backends", backends, "--resolution", "16x16",
                 "--spp", "4", "--no-flip", "--out", tmp_path / "bright"),
             f"{bright}:/World/L", f"at most {MAX_LIGHT_QUANTITY:.0e}")
