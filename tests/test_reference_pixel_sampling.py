"""The reference's pixel sampling against a known answer: a half-plane emitter whose edge cuts
one pixel column at a known fraction (real Mitsuba and GL renders, 16x16).

``pixel_sampling="box"`` averages the pixel's square: the cut column's emission is the covered
fraction times L (judged within 3 standard errors of its own variance layer). ``"centre"``
sends every camera ray through the pixel centre: each pixel is exactly 0 or L with variance 0,
and equals the GL rasteriser's emission pixel for pixel (what `gipipe score` relies on: an edge
then holds no filter mismatch). ``gipipe score`` renders its references with "centre".
"""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (before mitsuba: points drjit at a usable LLVM)
from gipipe.errors import SettingsError
from gipipe.render import render_scene
from gipipe.scene import load_stage
from conftest import registered_backends

ROOT = Path(__file__).resolve().parents[1]
RESOLUTION = 16
CUT_COLUMN = 8           # the column the emitter's edge crosses
CUT_AT = 0.3             # where in that column, as a fraction of the pixel from its left side
DISTANCE = 10.0          # camera to emitter plane, world units
FOV_DEG = 45.0

pytest.importorskip("mitsuba")


def _build_module():
    spec = importlib.util.spec_from_file_location("gipipe_stage_build", ROOT / "stages" / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("GIPIPE_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def half_plane(tmp_path_factory):
    """A camera looking down -z at an emissive half-plane x >= x_edge in z = 0, x_edge placed
    `CUT_AT` of a pixel into column `CUT_COLUMN`; nothing else (black background)."""
    build = _build_module()
    path = tmp_path_factory.mktemp("pixel_sampling") / "half_plane.usda"
    stage = build.new_stage(path)
    half = math.tan(math.radians(FOV_DEG) / 2)          # window half-size at unit distance
    x_edge = DISTANCE * (-half + 2 * half * (CUT_COLUMN + CUT_AT) / RESOLUTION)
    glow = build.material(stage, "Glow", (0.0, 0.0, 0.0), emission=(2.0, 1.0, 0.5))
    build.quad(stage, "/World/Geometry/Emitter",
               [(x_edge, -50, 0), (50, -50, 0), (50, 50, 0), (x_edge, 50, 0)], glow)
    cam = build.camera(stage, "/World/Camera", (0, 0, DISTANCE), (0, 0, 0), fov_deg=FOV_DEG,
                       clip=(0.1, 100.0))
    build.render_settings(stage, cam, (RESOLUTION, RESOLUTION), effects=["emission"])
    stage.GetRootLayer().Save()
    scene = load_stage(path)
    # The edge position above assumes this window (the camera helper's square fov).
    np.testing.assert_allclose(scene.camera.window, (-half, half, -half, half), rtol=1e-6)
    return scene


def _emission(scene, **settings):
    aov = render_scene(scene, "reference", spp=64, **settings).aovs["emission"]
    return aov.data.astype(np.float64), aov.variance.astype(np.float64)


def test_box_sampling_gives_the_covered_fraction(half_plane):
    data, var = _emission(half_plane, pixel_sampling="box")
    radiance = data[:, CUT_COLUMN + 1:]            # fully covered columns: exactly L
    level = radiance[0, 0]
    assert np.all(level > 0) and np.all(radiance == level) and np.all(data[:, :CUT_COLUMN] == 0)
    cut, cut_var = data[:, CUT_COLUMN] / level, var[:, CUT_COLUMN] / level ** 2
    stderr = np.sqrt(cut_var.sum(axis=0)) / RESOLUTION
    assert np.all(stderr > 0)
    # The mean over the column's 16 pixels is the covered fraction 1 - CUT_AT, per channel.
    np.testing.assert_array_less(np.abs(cut.mean(axis=0) - (1 - CUT_AT)), 3 * stderr + 1e-7)


def test_centre_sampling_gives_zero_or_one_without_noise(half_plane):
    data, var = _emission(half_plane, pixel_sampling="centre")
    level = data[0, -1]
    assert np.all(level > 0)
    # The cut column's centre lies on the emitter (CUT_AT < 0.5): every pixel there is L.
    assert np.all(data[:, CUT_COLUMN:] == level) and np.all(data[:, :CUT_COLUMN] == 0)
    assert np.all(var == 0)


@pytest.mark.parametrize("backend", registered_backends(
    lambda b: "emission" in b.effects and not b.monte_carlo))
def test_centre_sampling_matches_the_rasteriser_pixel_for_pixel(half_plane, backend):
    gl = render_scene(half_plane, backend).aovs["emission"].data.astype(np.float64)
    centre, _ = _emission(half_plane, pixel_sampling="centre")
    box, _ = _emission(half_plane, pixel_sampling="box")
    np.testing.assert_allclose(gl, centre, rtol=1e-5, atol=1e-7)
    # The box-filtered reference differs from it in the cut column only: filter mismatch.
    differs = np.any(np.abs(gl - box) > 1e-5 * np.abs(gl).max(), axis=-1)
    assert differs[:, CUT_COLUMN].all() and not np.delete(differs, CUT_COLUMN, axis=1).any()


def test_unknown_pixel_sampling_is_refused(half_plane, cli, tmp_path):
    with pytest.raises(SettingsError, match="pixel_sampling='middle' is not one of box, centre"):
        render_scene(half_plane, "reference", pixel_sampling="middle")
    code, out, err = cli("render", ROOT / "stages" / "lone_plane.usda", "--backend", "reference",
                         "--resolution", "8x8", "--set", "pixel_sampling=middle",
                         "--out", tmp_path / "o")
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "pixel_sampling='middle'" in lines[0], (code, err)
    assert "Traceback" not in err


def test_score_renders_its_references_at_the_pixel_centre(half_plane, tmp_path):
    from gipipe.scoring.score import ScoreOptions, StageJobs

    stage_path = tmp_path / "half_plane.usda"     # only named: the scene is already loaded
    jobs = StageJobs(stage_path, ScoreOptions(out=tmp_path), scene=half_plane)
    assert jobs._reference_settings().pixel_sampling == "centre"
    assert jobs._reference_settings(seed_offset=1).pixel_sampling == "centre"
    boxed = StageJobs(stage_path, ScoreOptions(out=tmp_path, overrides={
        "reference": {"pixel_sampling": "box"}}), scene=half_plane)
    assert boxed._reference_settings().pixel_sampling == "box"
