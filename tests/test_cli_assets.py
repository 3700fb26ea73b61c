"""The CLI around assets as they come: no camera, flags a backend does not take, no effect a
backend produces, failed configures, same-named stages, previews compared by eye."""
from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from gipipe.backends.registry import available_backends, get_backend
from gipipe.scene import load_stage

GROUND = """
def Mesh "Ground"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-40, 0, 30), (60, 0, 30), (60, 0, -10), (-40, 0, -10)]
    uniform token subdivisionScheme = "none"
}
def Mesh "Tower"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(0, 0, 0), (4, 0, 0), (4, 80, 0), (0, 80, 0)]
    uniform token subdivisionScheme = "none"
}
"""


@pytest.mark.parametrize("up", ["Y", "Z"])
def test_configure_frame_writes_a_camera_that_frames_the_bounds(usda, cli, tmp_path, up):
    stage = usda(GROUND, camera=False,
                 meta=f'defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "{up}"')
    layer = tmp_path / "framed.usda"
    code, out, err = cli("configure", stage, "--frame", "--into", layer, "--resolution", "64x48")
    assert code == 0, err
    scene = load_stage(layer)
    cam = scene.camera
    assert cam.path == "/GipipeFrame/Camera" and cam.resolution == (64, 48)
    # Every corner of the geometry is in front of the camera, inside the clipping range and the
    # window (x / -z within [left, right], y / -z within [bottom, top]).
    p = scene.triangles().positions @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]
    depth = -p[:, 2]
    assert np.all(depth > cam.near) and np.all(depth < cam.far)
    left, right, bottom, top = cam.window
    assert np.all((p[:, 0] / depth > left) & (p[:, 0] / depth < right))
    assert np.all((p[:, 1] / depth > bottom) & (p[:, 1] / depth < top))
    # A 3/4 view from above: the view direction has a component along every axis, downwards.
    view = -cam.camera_to_world[:3, 2] / np.linalg.norm(cam.camera_to_world[:3, 2])
    assert np.all(np.abs(view) > 0.2)
    assert view[1 if up == "Y" else 2] < 0
    # The stage itself is untouched and the framed layer renders.
    assert "GipipeFrame" not in stage.read_text()
    code, _, err = cli("render", layer, "--backend", "reference", "--spp", "1", "--cache", "off",
                       "--resolution", "8x6", "--out", tmp_path / "out")
    assert code == 0, err


def test_configure_frame_of_a_stage_without_geometry_is_one_line_and_leaves_no_file(
        usda, cli, tmp_path):
    stage = usda('def Xform "Nothing"\n{\n}', camera=False)
    layer = tmp_path / "framed.usda"
    code, _, err = cli("configure", stage, "--frame", "--into", layer)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(stage) in lines[0] and "--frame" in lines[0]
    assert not layer.exists()


def test_a_failed_configure_leaves_no_file_behind(usda, cli, tmp_path):
    stage = usda(GROUND)
    before = stage.read_bytes()
    layer = tmp_path / "sub" / "layer.usda"
    code, _, err = cli("configure", stage, "--camera", "/World/NoSuchCamera", "--into", layer)
    assert code == 2 and "NoSuchCamera" in err
    assert not layer.exists()
    assert not [p for p in tmp_path.rglob(".layer.usda*")]   # no temporary either
    code, _, err = cli("configure", stage, "--camera", "/World/NoSuchCamera", "--effects", "ao",
                       "--in-place")
    assert code == 2
    assert stage.read_bytes() == before                       # in place: the file unchanged
    # A configure that succeeds, then one that fails, keeps the first layer as written.
    assert cli("configure", stage, "--effects", "ao", "--into", layer)[0] == 0
    written = layer.read_bytes()
    assert cli("configure", stage, "--camera", "/Nope", "--into", layer)[0] == 2
    assert layer.read_bytes() == written


def _without(setting: str) -> list[str]:
    return [name for name in sorted(available_backends())
            if setting not in {f.name for f in fields(get_backend(name).Settings)}]


@pytest.mark.parametrize("flag, setting, value", [("--spp", "spp", "16"),
                                                  ("--target-error", "target_error", "0.1"),
                                                  ("--time-budget", "time_budget_s", "5")])
def test_a_flag_a_backend_does_not_take_is_refused_naming_both(usda, cli, tmp_path, flag,
                                                                setting, value):
    stage = usda(GROUND)
    names = _without(setting)
    if not names:
        pytest.skip(f"every backend takes {setting}")
    for name in names:
        code, _, err = cli("render", stage, "--backend", name, flag, value,
                           "--out", tmp_path / "out")
        assert code == 2, (name, err)
        line = err.strip()
        assert len(line.splitlines()) == 1
        assert flag in line and f"backend {name}" in line and "unknown setting" not in line


def test_no_effect_a_backend_produces_says_how_to_ask_for_one(usda, cli, tmp_path):
    body = GROUND + """
def Scope "Render"
{
    def RenderSettings "Settings"
    {
        rel camera = </World/Camera>
        uniform token[] gipipe:effects = ["emission"]
    }
}
"""
    stage = usda(body, meta='defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "Y"\n'
                            '    renderSettingsPrimPath = "/World/Render/Settings"')
    names = [n for n in sorted(available_backends()) if "emission" not in get_backend(n).effects]
    if not names:
        pytest.skip("every backend produces emission")
    name = names[0]
    code, _, err = cli("render", stage, "--backend", name, "--resolution", "8x8",
                       "--out", tmp_path / "out")
    assert code == 2
    made = ",".join(sorted(get_backend(name).effects))
    assert f"gipipe configure {stage} --effects {made}" in err and "--into" in err


def test_render_refuses_a_second_stage_with_the_same_file_name(usda, cli, tmp_path):
    first = usda(GROUND, name="a/scene.usda")
    second = usda(GROUND.replace("80", "40"), name="b/scene.usda")
    out = tmp_path / "out"
    args = ("--backend", "reference", "--spp", "1", "--cache", "off", "--resolution", "4x4",
            "--out", out)
    assert cli("render", first, *args)[0] == 0
    assert cli("render", first, *args)[0] == 0           # the same stage again: fine
    code, _, err = cli("render", second, *args)
    assert code == 2
    assert str(second) in err and str(Path(first).resolve()) in err
    assert json.loads((out / "scene" / "source.json").read_text())["stage"] == \
        str(Path(first).resolve())


FAR_CAMERA = """
def Camera "Camera"
{
    float focalLength = 50
    float horizontalAperture = 36
    float verticalAperture = 24
    float2 clippingRange = (0.1, 1000)
    double3 xformOp:translate = (300, 20, 400)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
"""


def test_preview_frames_the_geometry_and_the_frustum_both(usda, cli, tmp_path):
    """A camera 500 units from 100-unit geometry, looking past it: the overview's pinhole
    (30 degrees vertical, 4:3) holds every corner of the bounds and every frustum line end."""
    from gipipe.cli import preview
    from gipipe.cli.preview import framed_points

    path = usda(GROUND + FAR_CAMERA, camera=False)
    scene = load_stage(path)
    eye, focus, up = preview._view(scene, scene.diagonal, 4 / 3)
    forward = (focus - eye) / np.linalg.norm(focus - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    rel = framed_points(scene, scene.diagonal) - eye
    depth = rel @ forward
    assert np.all(depth > 0)
    tan_v = np.tan(np.radians(15.0))
    assert np.all(np.abs(rel @ right) / depth <= tan_v * 4 / 3 + 1e-9)
    assert np.all(np.abs(rel @ true_up) / depth <= tan_v + 1e-9)
    assert len(rel) > 8                                          # the frustum is in it too
    # The picture: the frustum's white lines and the grey geometry are both in it.
    out = tmp_path / "far.png"
    code, _, err = cli("preview", path, "--out", out, "--size", "160x120")
    assert code == 0, err
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(out))
    image = np.asarray(buf.get_pixels(oiio.UINT8)).reshape(120, 160, -1)[..., :3].astype(int)
    white = np.all(image > 235, axis=2)
    grey = (np.ptp(image, axis=2) < 12) & (image.mean(axis=2) > 60) & ~white
    assert white.sum() > 20 and grey.sum() > 20
    code, _, err = cli("preview", tmp_path / "missing.usda", "--out", tmp_path / "x.png")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "missing.usda" in err


LIT = GROUND + """
def SphereLight "Bulb"
{
    float inputs:radius = 2
    float inputs:intensity = 5000
    double3 xformOp:translate = (10, 20, 10)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
"""


def _png_metadata(path) -> dict:
    import OpenImageIO as oiio

    spec = oiio.ImageInput.open(str(path)).spec()
    return {key: spec.getattribute(key) for key in ("gipipe:exposure", "gipipe:exposure_source")}


def test_previews_of_one_stage_share_the_reference_exposure(usda, cli, tmp_path):
    stage = usda(LIT)
    out = tmp_path / "out"
    others = [n for n in sorted(available_backends()) if n != "reference"
              and get_backend(n).effects & {"direct", "emission"}]
    if not others:
        pytest.skip("no other backend renders radiance")
    common = ("--resolution", "16x12", "--out", out)
    # Before any reference: a backend uses its own exposure and says so.
    assert cli("render", stage, "--backend", others[0], *common)[0] == 0
    first = _png_metadata(out / "stage" / others[0] / "default" / "beauty.png")
    assert first["gipipe:exposure_source"].startswith("own")
    assert cli("render", stage, "--backend", "reference", "--spp", "4", "--cache", "off",
               *common)[0] == 0
    chosen = json.loads((out / "stage" / "exposure.json").read_text())
    assert chosen["source"] == "reference/default" and chosen["exposure"]["beauty"] < 1.0
    for name in others:
        assert cli("render", stage, "--backend", name, *common)[0] == 0
    for folder in (out / "stage").glob("*/default"):
        for png in folder.glob("*.png"):
            meta = _png_metadata(png)
            assert float(meta["gipipe:exposure"]) == chosen["exposure"][png.stem], png
            assert meta["gipipe:exposure_source"] == "shared, chosen from reference/default"
    # A broken exposure file is not trusted: a backend falls back to its own exposure.
    (out / "stage" / "exposure.json").write_text("{not json")
    assert cli("render", stage, "--backend", others[0], *common)[0] == 0
    meta = _png_metadata(out / "stage" / others[0] / "default" / "beauty.png")
    assert meta["gipipe:exposure_source"].startswith("own")


def test_configure_in_place_keeps_relative_sublayers_and_frames_through_them(usda, cli,
                                                                              tmp_path):
    base = usda(GROUND, name="parts/base.usda", camera=False)
    top = tmp_path / "parts" / "top.usda"
    top.write_text('#usda 1.0\n(\n    defaultPrim = "World"\n    upAxis = "Y"\n'
                   '    subLayers = [@./base.usda@]\n)\n')
    code, _, err = cli("configure", top, "--frame", "--effects", "ao", "--in-place")
    assert code == 0, err
    text = top.read_text()
    assert "@./base.usda@" in text and str(base.parent) not in text
    scene = load_stage(top)
    assert scene.camera.path == "/GipipeFrame/Camera" and scene.effects.requested == {"ao"}
