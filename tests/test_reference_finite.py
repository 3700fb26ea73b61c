"""The path tracer produces no NaN/Inf on finite input, and counts what user data forces.

The bad configuration: a shading point on a rect light's own plane (the light's surface, or a
wall where it meets the light's height) that samples a point on that light. The sampled
direction lies in the plane, so the light's cosine is a rounding residue (~1e-16 .. 1e-20) and
the solid-angle pdf dist^2 / (cos A) exceeds 1.8e19, whose square overflows float32. The power
heuristic written as a^2 / (a^2 + b^2) then gives inf / inf = NaN, and the reference's guard
zeroed a few pixels per million samples (the Cornell box with a UsdLux RectLight: 27 in
``indirect`` at 256x256x256). The stage is authored here with usd-core: the twin of
``mi.cornell_box()``, lit by a RectLight instead of an emissive quad, the camera under the light
looking up so that most camera samples land on it.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401
from gipipe.render import render_scene, write_result
from gipipe.scene import load_stage

mi = pytest.importorskip("mitsuba")

FLOAT32_MAX = float(np.finfo(np.float32).max)
LIGHT_RADIANCE = (18.387, 13.9873, 6.75357)   # mi.cornell_box()'s light


def author_rect_light_cornell_box(path, *, camera_eye=(0.0, 0.5, 0.0), look_up=True,
                                  resolution=16, intensity=LIGHT_RADIANCE[0],
                                  effects=("direct",)):
    """The Cornell box (2 units, mi.cornell_box()'s albedos and boxes) lit by a 0.46 x 0.38
    RectLight at y = 0.99 facing down; the camera at ``camera_eye``, looking up (+Y) or down -Z."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())

    def material(name, rgb):
        mat = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
        shader = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/Surface")
        shader.CreateIdAttr("UsdPreviewSurface")
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*rgb))
        mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        return mat

    def mesh(name, points, counts, mat):
        m = UsdGeom.Mesh.Define(stage, f"/World/{name}")
        m.CreatePointsAttr([Gf.Vec3f(*map(float, p)) for p in points])
        m.CreateFaceVertexCountsAttr(counts)
        m.CreateFaceVertexIndicesAttr(list(range(sum(counts))))
        UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(mat)

    def box(name, centre, half, yaw_deg, mat):
        t = math.radians(yaw_deg)
        rot = np.array([[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]])
        c = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                      [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]]) * half @ rot.T + centre
        faces = [[4, 5, 6, 7], [1, 0, 3, 2], [5, 1, 2, 6], [0, 4, 7, 3], [7, 6, 2, 3], [0, 1, 5, 4]]
        mesh(name, [c[i] for f in faces for i in f], [4] * 6, mat)

    white = material("White", (0.725, 0.71, 0.68))
    red = material("Red", (0.63, 0.065, 0.05))
    green = material("Green", (0.14, 0.45, 0.091))
    mesh("Floor", [(-1, -1, 1), (1, -1, 1), (1, -1, -1), (-1, -1, -1)], [4], white)
    mesh("Ceiling", [(-1, 1, -1), (1, 1, -1), (1, 1, 1), (-1, 1, 1)], [4], white)
    mesh("Back", [(-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1)], [4], white)
    mesh("RedWall", [(-1, -1, 1), (-1, -1, -1), (-1, 1, -1), (-1, 1, 1)], [4], red)
    mesh("GreenWall", [(1, -1, -1), (1, -1, 1), (1, 1, 1), (1, 1, -1)], [4], green)
    box("TallBox", (-0.33, -0.39, -0.28), (0.3, 0.61, 0.3), 18.0, white)
    box("ShortBox", (0.335, -0.7, 0.38), (0.3, 0.3, 0.3), -17.0, white)
    light = UsdLux.RectLight.Define(stage, "/World/Light")
    light.CreateWidthAttr(0.46)
    light.CreateHeightAttr(0.38)
    light.CreateIntensityAttr(float(intensity))
    light.CreateColorAttr(Gf.Vec3f(*(c / LIGHT_RADIANCE[0] for c in LIGHT_RADIANCE)))
    xf = UsdGeom.Xformable(light)
    xf.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.99, 0.0))
    xf.AddRotateXOp().Set(-90.0)          # local -Z (the emitting side) -> world -Y
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    aperture = 2 * 50 * math.tan(math.radians(39.3077) / 2)
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(aperture)
    cam.CreateVerticalApertureAttr(aperture)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.01, 100.0))
    UsdGeom.Xformable(cam).AddTranslateOp().Set(Gf.Vec3d(*camera_eye))
    if look_up:
        UsdGeom.Xformable(cam).AddRotateXOp().Set(90.0)    # -Z -> +Y
    settings = UsdRender.Settings.Define(stage, "/World/Render/Settings")
    settings.CreateCameraRel().SetTargets([cam.GetPath()])
    settings.CreateResolutionAttr(Gf.Vec2i(resolution, resolution))
    settings.GetPrim().CreateAttribute("gipipe:effects", Sdf.ValueTypeNames.TokenArray).Set(
        list(effects))
    stage.SetMetadata("renderSettingsPrimPath", "/World/Render/Settings")
    stage.GetRootLayer().Save()
    return path


def _integrators():
    from gipipe.backends.mitsuba.reference import load_integrators

    return load_integrators("llvm_ad_rgb")


def _power_heuristic_float64(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^2 / (a^2 + b^2) in float64, with its limits where float64 overflows too."""
    with np.errstate(all="ignore"):
        out = np.where(a > 0, 1.0 / (1.0 + (b / a) ** 2), 0.0)
    both_inf = np.isinf(a) & np.isinf(b)
    return np.where(both_inf, 0.5, out)


def test_mis_weight_is_the_power_heuristic_for_every_float32_pdf():
    _integrators()
    from gipipe.backends.mitsuba.estimators import mis_weight

    # (Dr.Jit flushes float32 subnormals to zero: a pdf below 1.2e-38 counts as 0.)
    pdfs = np.array([0.0, 1e-37, 1e-20, 1e-3, 1.0, 7.0, 1e10, 1.8e19, 2e19, 8.3e19, 1e30,
                     FLOAT32_MAX, np.inf], np.float32)
    a, b = (x.ravel() for x in np.meshgrid(pdfs, pdfs, indexing="ij"))
    weight = np.asarray(mis_weight(mi.Float(a), mi.Float(b)))
    assert np.all(np.isfinite(weight)), (a[~np.isfinite(weight)], b[~np.isfinite(weight)])
    assert np.all((weight >= 0) & (weight <= 1))
    np.testing.assert_allclose(weight, _power_heuristic_float64(a.astype(np.float64),
                                                                b.astype(np.float64)),
                               rtol=1e-6, atol=1e-7)
    # The two strategies' weights of one direction add up to one wherever either can sample it.
    other = np.asarray(mis_weight(mi.Float(b), mi.Float(a)))
    some = (a > 0) | (b > 0)
    np.testing.assert_allclose((weight + other)[some], 1.0, rtol=1e-6)


def test_the_authored_stage_reaches_light_pdfs_whose_square_overflows(tmp_path):
    """The configuration above is real: camera samples on the light's surface draw light
    samples with pdf > sqrt(float32 max); the weight stays finite on every one of them."""
    _integrators()
    from gipipe.backends.mitsuba.estimators import mis_weight
    from gipipe.backends.mitsuba.translate import build_mitsuba_scene

    scene = load_stage(author_rect_light_cornell_box(tmp_path / "up.usda"),
                       resolution=(32, 32))
    translated = build_mitsuba_scene(scene)
    n = 32 * 32 * 64
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(1, n)
    ray, _ = translated.sensor.sample_ray(0.0, sampler.next_1d(), sampler.next_2d(),
                                          sampler.next_2d())
    si = translated.mi_scene.ray_intersect(ray)
    ds, _ = translated.mi_scene.sample_emitter_direction(si, sampler.next_2d(), False,
                                                         si.is_valid())
    pdf = np.asarray(ds.pdf)
    huge = pdf > math.sqrt(FLOAT32_MAX)
    assert huge.sum() > 0, f"max light pdf {pdf.max():.3g}: the stage no longer grazes the light"
    bsdf_pdf = mi.Float(np.zeros(int(huge.sum()), np.float32))
    weight = np.asarray(mis_weight(mi.Float(pdf[huge]), bsdf_pdf))
    np.testing.assert_array_equal(weight, 1.0)


def test_rect_light_cornell_box_renders_no_non_finite_value(tmp_path):
    """16x16 at 256 spp, direct light only (9 NaN pixels with the overflowing weight)."""
    scene = load_stage(author_rect_light_cornell_box(tmp_path / "up.usda"))
    result = render_scene(scene, "reference", spp=256, seed=0, cache_dir="off")
    assert result.metadata["non_finite"] == {name: 0 for name in result.aovs}, result.log
    assert not [line for line in result.log if "non-finite" in line]
    for name, aov in result.aovs.items():
        assert np.all(np.isfinite(aov.data)) and np.all(np.isfinite(aov.variance)), name
    assert result.aovs["beauty"].data.mean() > 0   # the light, seen from below


def test_non_finite_values_user_data_forces_are_counted_in_timings_json(tmp_path):
    """A light of 5e29 nits is finite, but its squared samples overflow float32 (the per-pixel
    variance): the guard zeroes those pixels and timings.json counts them per AOV. The loader
    refuses such a light (docs/lights.md, Range), so the scene is loaded at a light the loader
    accepts and brightened in memory, as another loader's scene could arrive."""
    scene = load_stage(author_rect_light_cornell_box(tmp_path / "hot.usda", resolution=4,
                                                     effects=("emission",)))
    (light,) = scene.lights
    hot = dataclasses.replace(light, radiance=np.full(3, 5e29))
    scene = dataclasses.replace(scene, lights=[hot])
    result = render_scene(scene, "reference", spp=4, seed=0, cache_dir="off")
    folder = write_result(result, tmp_path / "out", "hot")
    timings = json.loads((Path(folder) / "timings.json").read_text())
    assert timings["non_finite"]["emission"] > 0
    assert timings["non_finite"]["beauty"] > 0
    assert any("non-finite" in line for line in timings["log"])


def test_gate_fails_a_reference_with_non_finite_values(tmp_path, cli):
    """A score whose metrics.csv says its reference zeroed NaN/Inf values fails the folder gate
    (``biased-reference``), whatever its images: nothing scored against it holds. (Scoring a
    stage whose squared samples overflow, as above, fails in the metrics: the zeroed pixels'
    error overflows float32 too; so the run here is the table such a score writes.)"""
    from gipipe.scoring.gate import gate_folder, write_folder_baseline
    from gipipe.io.csv import write_metrics

    row = {"stage": "hot", "backend": "reference-noise", "preset": "default", "aov": "beauty",
           "region": "all", "metric": "mse", "value": 0.01, "reference_non_finite": 0}
    write_metrics(tmp_path / "run" / "metrics.csv", [row])
    baseline = write_folder_baseline(tmp_path / "run", tmp_path / "baseline")
    assert gate_folder(tmp_path / "run", baseline).passed
    write_metrics(tmp_path / "run" / "metrics.csv", [dict(row, reference_non_finite=3)])
    failing = [f for f in gate_folder(tmp_path / "run", baseline).findings if f.fails]
    assert [(f.status, f.key[0], f.key[3], f.value) for f in failing] == [
        ("biased-reference", "hot", "beauty", 3.0)]
    code, out, _ = cli("gate", tmp_path / "run", "--baseline", baseline)
    assert code == 1 and "biased-reference" in out
