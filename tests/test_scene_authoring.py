"""``gipipe configure`` (in place and --into a sublayering layer) and ``gipipe preview``."""
from __future__ import annotations

import numpy as np
import pytest

from gipipe.configure import FRAME_FILL
from gipipe.scene import load_stage

SCENE = """
def Mesh "Floor"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-5, 0, 5), (5, 0, 5), (5, 0, -5), (-5, 0, -5)]
    uniform token subdivisionScheme = "none"
}
def Mesh "Wall"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 3, 2, 1]
    point3f[] points = [(-5, 0, -5), (5, 0, -5), (5, 5, -5), (-5, 5, -5)]
    uniform token subdivisionScheme = "none"
}
def Camera "Other"
{
    double3 xformOp:translate = (0, 2, 20)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def SphereLight "Bulb"
{
    float inputs:radius = 0.3
    double3 xformOp:translate = (0, 3, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def RectLight "Panel"
{
    double3 xformOp:translate = (2, 4, 0)
    float3 xformOp:rotateXYZ = (-90, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
}
"""


def test_configure_in_place_creates_render_settings(usda, cli):
    path = usda(SCENE, meta='defaultPrim = "World"\n    metersPerUnit = 0.01\n    upAxis = "Z"')
    before = load_stage(path, camera="/World/Camera")
    assert before.effects.source == "inferred"
    code, out, err = cli("configure", path, "--effects", "ao,direct", "--ao-radius", "0.75",
                         "--camera", "/World/Other", "--resolution", "64x32", "--in-place")
    assert code == 0, err
    assert out.strip() == str(path)
    scene = load_stage(path)                     # no --camera needed any more
    assert scene.camera.path == "/World/Other" and scene.camera.resolution == (64, 32)
    assert scene.effects.source == "authored" and scene.effects.requested == {"ao", "direct"}
    assert scene.ao_radius == 0.75 and scene.settings.prim == "/Render/Settings"
    assert scene.up_axis == "Z" and scene.meters_per_unit == 0.01
    # Running it again edits the same prim.
    assert cli("configure", path, "--effects", "", "--in-place")[0] == 0
    again = load_stage(path)
    assert again.effects.requested == frozenset() and again.ao_radius == 0.75


def test_configure_into_a_new_layer_leaves_the_stage_untouched(usda, cli, tmp_path):
    path = usda(SCENE, meta='defaultPrim = "World"\n    metersPerUnit = 0.01\n    upAxis = "Z"')
    original = path.read_text()
    layer = tmp_path / "shots" / "gipipe.usda"
    code, out, err = cli("configure", path, "--effects", "ao", "--ao-radius", "2",
                         "--camera", "/World/Other", "--into", layer)
    assert code == 0, err
    assert path.read_text() == original
    text = layer.read_text()
    assert "../stage.usda" in text and "gipipe:effects" in text
    scene = load_stage(layer)
    assert scene.effects.requested == {"ao"} and scene.ao_radius == 2.0
    assert scene.camera.path == "/World/Other"
    assert scene.up_axis == "Z" and scene.meters_per_unit == 0.01    # metadata carried over
    assert scene.triangle_count == load_stage(path, camera="/World/Camera").triangle_count
    assert str(path) in scene.dependencies and str(layer) in scene.dependencies
    # A second layer over the first only overrides what it authors.
    top = tmp_path / "top.usda"
    assert cli("configure", layer, "--resolution", "32x16", "--into", top)[0] == 0
    stacked = load_stage(top)
    assert stacked.camera.resolution == (32, 16) and stacked.ao_radius == 2.0


def test_configure_into_overrides_an_existing_render_settings_prim(usda, cli, tmp_path):
    path = usda(SCENE + """
    def RenderSettings "RS"
    {
        rel camera = </World/Camera>
        uniform float gipipe:ao:radius = 0.5
    }
    """)
    layer = tmp_path / "over.usda"
    assert cli("configure", path, "--ao-radius", "1.5", "--into", layer)[0] == 0
    assert "over " in layer.read_text()                # an opinion, not a new prim
    scene = load_stage(layer)
    assert scene.settings.prim == "/World/RS" and scene.ao_radius == 1.5
    assert load_stage(path).ao_radius == 0.5


@pytest.mark.parametrize("args, message", [
    (["--effects", "ao,bounce"], "unknown effect(s) bounce"),
    (["--ao-radius", "-1"], "must be positive"),
    (["--camera", "/World/Floor"], "cameras: /World/Camera, /World/Other"),
    (["--resolution", "0x5"], "outside 1.."),
])
def test_configure_refuses_bad_values_in_one_line(usda, cli, args, message):
    path = usda(SCENE)
    original = path.read_text()
    code, _, err = cli("configure", path, *args, "--in-place")
    assert code == 2 and len(err.strip().splitlines()) == 1 and message in err
    assert path.read_text() == original


def test_configure_into_the_stage_itself_is_refused(usda, cli):
    path = usda(SCENE)
    code, _, err = cli("configure", path, "--into", path)
    assert code == 2 and "must differ" in err


def _read_png(path):
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    spec = buf.spec()
    return np.asarray(buf.get_pixels(oiio.UINT8)).reshape(spec.height, spec.width,
                                                           spec.nchannels)[..., :3]


def test_preview_draws_geometry_frustum_lights_and_highlights(usda, cli, tmp_path):
    from gipipe.cli.preview import BACK_FACING_RGB, classify_triangles

    path = usda(SCENE)
    out = tmp_path / "preview.png"
    code, stdout, err = cli("preview", path, "--out", out, "--camera", "/World/Camera",
                            "--size", "240x180")
    assert code == 0, err
    image = _read_png(out)
    assert image.shape == (180, 240, 3)
    colours = {tuple(c) for c in image.reshape(-1, 3)[::7]}
    assert len(colours) > 20 and image.std() > 10         # not a blank or flat picture
    # The wall is wound away from the camera: back-facing, drawn orange.
    back, flipped = classify_triangles(load_stage(path, camera="/World/Camera"))
    assert back.tolist() == [False, False, True, True] and not flipped.any()
    # Orange under any shading: red well above green well above blue (rgb 1, 0.55, 0).
    r, g, b = (image[..., i].astype(float) for i in range(3))
    assert BACK_FACING_RGB[0] > BACK_FACING_RGB[1] > BACK_FACING_RGB[2]
    orange = (r > g + 40) & (g > b + 40)
    assert orange.sum() > 0.05 * orange.size


def test_flipped_normals_are_detected():
    from types import SimpleNamespace

    from gipipe.cli.preview import classify_triangles

    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]] * 2, float)
    normals = np.array([[0, 0, 1]] * 3 + [[0, 0, -1]] * 3, np.float32)
    tri = SimpleNamespace(positions=positions, normals=normals,
                          double_sided=np.array([False, False]))
    scene = SimpleNamespace(triangles=lambda: tri, camera=None)
    back, flipped = classify_triangles(scene)
    assert flipped.tolist() == [False, True] and not back.any()


def test_preview_of_a_stage_without_camera(usda, cli, tmp_path):
    path = usda(SCENE.replace('def Camera "Other"', 'def Xform "Other"'), camera=False)
    out = tmp_path / "p.png"
    code, _, err = cli("preview", path, "--out", out, "--size", "160x120")
    assert code == 0, err
    assert _read_png(out).std() > 5
    code, _, err = cli("preview", path, "--out", tmp_path / "p.jpg")
    assert code == 2 and "expected a .png" in err


def test_configure_writes_the_stage_only_when_asked_in_place(usda, cli, tmp_path):
    path = usda(SCENE)
    original = path.read_text()
    for args in (["--effects", "ao"], ["--frame"], ["--effects", "ao", "--in-place", "--into",
                                                    tmp_path / "layer.usda"]):
        code, out, err = cli("configure", path, *args)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and str(path) in lines[0], (args, err)
        assert "--into" in lines[0] and "--in-place" in lines[0] and out == ""
        assert path.read_text() == original and not (tmp_path / "layer.usda").exists()
    code, out, err = cli("configure", path, "--effects", "ao", "--in-place")
    assert code == 0 and out.strip() == str(path) and "gipipe:effects" in path.read_text()


# A small box far from the origin and, beside it, a floor and a wall: compact geometry whose
# bounding sphere is much larger than its silhouette from a 3/4 view (the sphere fit left the
# Utah teapot 11 of 27 rows tall).
BOX = """
def Mesh "Box"
{
    int[] faceVertexCounts = [4, 4, 4, 4, 4, 4]
    int[] faceVertexIndices = [0, 1, 3, 2, 4, 6, 7, 5, 0, 4, 5, 1, 2, 3, 7, 6, 0, 2, 6, 4,
                               1, 5, 7, 3]
    point3f[] points = [(10, 0, 3), (10, 0, 3.4), (10, 0.6, 3), (10, 0.6, 3.4), (11.5, 0, 3),
                        (11.5, 0, 3.4), (11.5, 0.6, 3), (11.5, 0.6, 3.4)]
    uniform token subdivisionScheme = "none"
}
"""
FRAMED = {"box": BOX, "floor and wall": SCENE.split('def Camera "Other"')[0]}


def _coverage(layer, resolution):
    """(h, w) bool: the pixels that see geometry, from the GL geometry pass (real render)."""
    from gipipe.scoring.regions import geometry_regions

    found = geometry_regions(load_stage(layer, resolution=resolution))
    if found is None:
        pytest.skip("no backend renders geometry AOVs here")
    return np.isfinite(found[0])


def _span(mask, axis):
    hit = np.flatnonzero(mask.any(axis=axis))
    return hit.max() - hit.min() + 1, hit.min(), hit.max()


@pytest.mark.parametrize("name", sorted(FRAMED))
@pytest.mark.parametrize("resolution", [(48, 27), (24, 40)])
def test_frame_fills_at_least_half_the_shorter_side_and_prints_its_camera(
        usda, cli, tmp_path, name, resolution):
    path = usda(FRAMED[name], camera=False)
    layer = tmp_path / "framed.usda"
    w, h = resolution
    code, out, err = cli("configure", path, "--frame", "--into", layer, "--resolution",
                         f"{w}x{h}")
    assert code == 0, err
    written, described = out.strip().splitlines()
    assert written == str(layer) and described.startswith("camera /GipipeFrame/Camera: eye (")
    cam = load_stage(layer).camera
    eye = described.split("eye (")[1].split(")")[0]
    assert np.allclose([float(v) for v in eye.split(",")], cam.camera_to_world[:3, 3],
                       rtol=1e-3, atol=1e-6 * load_stage(layer).diagonal)
    covered = _coverage(layer, (w, h))
    rows, top, bottom = _span(covered, 1)
    cols, left, right = _span(covered, 0)
    # At least half the shorter side, in both directions where the shape allows it (both
    # shapes here are compact); the side that binds the fit filled to FRAME_FILL (0.9) less a
    # pixel at each end (pixel-centre sampling); nothing cut off at the border. The bounding
    # sphere's fit filled the binding side to 0.59 at most on these stages.
    assert min(rows, cols) >= min(w, h) / 2, (rows, cols)
    assert max(rows / h, cols / w) >= FRAME_FILL - 2 / min(w, h), (rows, cols)
    assert top > 0 and left > 0 and bottom < h - 1 and right < w - 1


def test_frame_fits_the_real_teapot(cli, tmp_path):
    from conftest import external_root

    root = external_root()
    teapot = root / "real" / "Teapot" / "Teapot.usd" if root else None
    if teapot is None or not teapot.is_file():
        pytest.skip("no external real/Teapot: set GIPIPE_EXTERNAL_SCENES")
    layer = tmp_path / "teapot.usda"
    code, out, err = cli("configure", teapot, "--frame", "--into", layer, "--resolution", "48x27")
    assert code == 0, err
    covered = _coverage(layer, (48, 27))
    assert _span(covered, 1)[0] >= 27 / 2 and covered.sum() > 0.25 * covered.size
