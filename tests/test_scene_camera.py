"""Camera choice, projection, apertures and offsets, clipping, resolution precedence, and what
a scale in the camera's transform means (nothing but position and orientation, as in usd-core)."""
from __future__ import annotations

import functools
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom

from gipipe.backends.registry import available_backends, get_backend
from gipipe.errors import BackendUnavailable, StageError
from gipipe.scene import load_stage

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "stages"))
import build as stage_build  # noqa: E402

QUAD = """
def Mesh "M"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)]
    uniform token subdivisionScheme = "none"
}
"""


def camera(name, extra="", z=10.0):
    return f"""
def Camera "{name}"
{{
    {extra}
    double3 xformOp:translate = (0, 0, {z})
    uniform token[] xformOpOrder = ["xformOp:translate"]
}}
"""


def settings(body):
    return f"""
def Scope "Render"
{{
    def RenderSettings "Settings"
    {{
        {body}
    }}
}}
"""


def test_the_only_camera_is_used(usda):
    cam = load_stage(usda(QUAD)).camera
    assert cam.path == "/World/Camera" and cam.resolution == (512, 512)


def test_several_cameras_and_none_chosen_lists_them(usda):
    path = usda(QUAD + camera("A") + camera("B"), camera=False)
    with pytest.raises(StageError, match="several cameras.*--camera.*/World/A, /World/B"):
        load_stage(path)


def test_render_settings_camera_and_the_flag_that_wins_over_it(usda):
    path = usda(QUAD + camera("A", z=5) + camera("B", z=7) +
                settings("rel camera = </World/B>"), camera=False)
    assert load_stage(path).camera.path == "/World/B"
    chosen = load_stage(path, camera="/World/A").camera
    assert chosen.path == "/World/A"
    np.testing.assert_allclose(chosen.position, (0, 0, 5))


def test_no_camera_is_an_error_unless_only_inspecting(usda):
    path = usda(QUAD, camera=False)
    with pytest.raises(StageError, match="no usable camera"):
        load_stage(path)
    scene = load_stage(path, require_camera=False)
    assert scene.camera is None and any("no camera" in w for w in scene.warnings)


def test_a_camera_flag_that_is_not_a_camera_lists_the_cameras(usda):
    with pytest.raises(StageError, match="--camera /World/M is not a camera; cameras: "
                                         "/World/Camera"):
        load_stage(usda(QUAD), camera="/World/M")


def test_perspective_window_from_focal_length_and_apertures(usda):
    path = usda(QUAD + camera("C", """float focalLength = 50
    float horizontalAperture = 36
    float verticalAperture = 24
    float2 clippingRange = (0.5, 250)"""), camera=False)
    cam = load_stage(path, resolution=(300, 200)).camera
    assert cam.projection == "perspective"
    np.testing.assert_allclose(cam.window, (-0.36, 0.36, -0.24, 0.24), rtol=1e-6)
    assert cam.fov_x_deg == pytest.approx(math.degrees(2 * math.atan(18 / 50)), rel=1e-6)
    assert (cam.near, cam.far) == (0.5, 250.0)


def test_aperture_offsets_shift_the_window(usda):
    path = usda(QUAD + camera("C", """float focalLength = 50
    float horizontalAperture = 36
    float verticalAperture = 36
    float horizontalApertureOffset = 6
    float verticalApertureOffset = -3"""), camera=False)
    cam = load_stage(path).camera
    np.testing.assert_allclose(cam.window, (-0.36 + 0.12, 0.36 + 0.12, -0.36 - 0.06,
                                            0.36 - 0.06), rtol=1e-6)


def test_orthographic_window_is_the_aperture_in_tenths_of_a_unit(usda):
    path = usda(QUAD + camera("C", """token projection = "orthographic"
    float horizontalAperture = 40
    float verticalAperture = 20"""), camera=False)
    cam = load_stage(path, resolution=(64, 32)).camera
    assert cam.projection == "orthographic"
    np.testing.assert_allclose(cam.window, (-2, 2, -1, 1), rtol=1e-6)
    origins, directions = cam.primary_rays()
    np.testing.assert_allclose(directions, np.broadcast_to((0, 0, -1), directions.shape))
    np.testing.assert_allclose(origins[0, 0], (-2 + 2 / 64, 1 - 1 / 32, 10), rtol=1e-9)


def test_resolution_flag_wins_over_render_settings_over_default(usda):
    rs = settings("rel camera = </World/Camera>\n        uniform int2 resolution = (128, 96)")
    path = usda(QUAD + rs)
    assert load_stage(path).camera.resolution == (128, 96)
    assert load_stage(path, resolution=(64, 32)).camera.resolution == (64, 32)
    assert load_stage(usda(QUAD, "plain.usda")).camera.resolution == (512, 512)


def test_square_aperture_expands_to_a_wide_image(usda):
    cam = load_stage(usda(QUAD), resolution=(200, 100)).camera
    left, right, bottom, top = cam.window
    assert (right - left) / (top - bottom) == pytest.approx(2.0)
    assert top == pytest.approx(0.36)               # the aperture's short side is kept


def test_pixel_centres_project_to_their_pixels(usda):
    """Rays through pixel centres land on the same pixel centres through projection_matrix."""
    cam = load_stage(usda(QUAD), resolution=(7, 5)).camera
    origins, directions = cam.primary_rays()
    points = origins + 3.0 * directions
    clip = np.einsum("ij,hwj->hwi", cam.projection_matrix() @ cam.view_matrix(),
                     np.concatenate([points, np.ones((5, 7, 1))], -1))
    ndc = clip[..., :2] / clip[..., 3:]
    col = (ndc[..., 0] + 1) / 2 * 7 - 0.5
    row = (1 - ndc[..., 1]) / 2 * 5 - 0.5                # row 0 = top
    np.testing.assert_allclose(col, np.broadcast_to(np.arange(7), (5, 7)), atol=1e-9)
    np.testing.assert_allclose(row, np.broadcast_to(np.arange(5)[:, None], (5, 7)), atol=1e-9)
    np.testing.assert_allclose(directions[2, 3], (0, 0, -1), atol=1e-12)  # the centre pixel


# --------------------------------------------------------------------------------------------
# A camera under a scaled parent: position and orientation from the transform, the clipping
# range and aperture not scaled by it (usd-core's GfCamera / GfFrustum)
# --------------------------------------------------------------------------------------------

SCALED_RESOLUTION = (32, 32)
CORNELL_EYE = (0.0, 0.0, 3.9)


def scaled_cornell(path: Path, scale: float) -> Path:
    """The Cornell box and its camera, both children of a root Xform whose ``xformOp:transform``
    is a uniform scale; the clipping range and the AO radius are authored in world units (so
    the exact AO image is the unscaled box's whatever the scale)."""
    stage = stage_build.new_stage(path)
    white = stage_build.material(stage, "White", stage_build.CORNELL_WHITE)
    red = stage_build.material(stage, "Red", stage_build.CORNELL_RED)
    green = stage_build.material(stage, "Green", stage_build.CORNELL_GREEN)
    light = stage_build.material(stage, "Light", (0.0, 0.0, 0.0),
                                 stage_build.CORNELL_LIGHT_RADIANCE)
    root = UsdGeom.Xform.Define(stage, "/World/Root")
    root.AddTransformOp().Set(Gf.Matrix4d().SetScale(Gf.Vec3d(scale, scale, scale)))
    stage_build.cornell_geometry(stage, "/World/Root/Geometry", white, red, green, light)
    cam = stage_build.camera(stage, "/World/Root/Camera", CORNELL_EYE, (0, 0, 0),
                             fov_deg=stage_build.CORNELL_FOV_DEG,
                             clip=(0.1 * scale, 100.0 * scale))
    stage_build.render_settings(stage, cam, SCALED_RESOLUTION, effects=["ao"],
                                ao_radius=0.5 * scale)
    stage.GetRootLayer().Save()
    return path


@pytest.fixture(scope="module")
def scaled_stages(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scaled_camera")
    return {scale: scaled_cornell(folder / f"box_{scale:g}.usda", scale)
            for scale in (1.0, 1e-4, 1e4)}


@pytest.mark.parametrize("scale", [1e-4, 1e4])
def test_a_camera_under_a_scaled_parent_keeps_world_unit_clipping(scaled_stages, scale):
    """usd-core's own frustum of the camera contains the box; gipipe's camera is that frustum:
    the scaled position, the unscaled orientation, the authored (world-unit) clipping range."""
    path = scaled_stages[scale]
    cam = load_stage(path).camera
    stage = Usd.Stage.Open(str(path))
    frustum = UsdGeom.Camera.Get(stage, "/World/Root/Camera").GetCamera(
        Usd.TimeCode.Default()).frustum
    assert frustum.Intersects(Gf.Vec3d(0, 0, 0))                    # the box centre, in view
    np.testing.assert_allclose(cam.position, np.array(CORNELL_EYE) * scale, rtol=1e-12)
    np.testing.assert_allclose(cam.position, np.array(frustum.position), rtol=1e-12)
    assert (cam.near, cam.far) == pytest.approx((0.1 * scale, 100.0 * scale), rel=1e-6)
    assert (cam.near, cam.far) == pytest.approx(
        (frustum.nearFar.min, frustum.nearFar.max), rel=1e-12)
    unit = load_stage(scaled_stages[1.0]).camera
    np.testing.assert_allclose(cam.frame[:3, :3], unit.frame[:3, :3], atol=1e-15)
    _, directions = cam.primary_rays()
    np.testing.assert_allclose(directions, unit.primary_rays()[1], atol=1e-12)
    assert not load_stage(path).warnings                             # a uniform scale is fine


def _ao_backends() -> list[str]:
    return sorted(name for name in available_backends()
                  if "ao" in get_backend(name).effects)


@functools.lru_cache(maxsize=None)
def _scaled_ao(backend: str, path: Path, seed: int):
    """(ao (h, w), variance (h, w) or None) of one backend on one stage."""
    import test_invariance as invariance

    scene = load_stage(path)
    if backend == "reference":
        return invariance.reference_ao(scene, seed=seed)
    if backend == "bake":
        return invariance.bake_ao(scene, seed=seed)
    return invariance.realtime_ao(scene, backend), None


@pytest.mark.parametrize("scale", [1e-4, 1e4])
@pytest.mark.parametrize("backend", _ao_backends())
def test_ao_under_a_scaled_parent_camera_is_the_unscaled_image(scaled_stages, backend, scale):
    """Every AO backend renders the scaled stage as the unscaled one (mean AO ~0.82), judged as
    tests/test_invariance.py does: Monte Carlo backends within 3 standard errors of their own
    variance (independent seeds), deterministic ones within the measured real-time tolerance.
    Before the camera's scale was removed as usd-core removes it, every backend read AO = 1
    (the clipping range, scaled a second time, held nothing)."""
    import test_invariance as invariance

    try:
        get_backend(backend).check_available()
    except BackendUnavailable as exc:
        pytest.skip(f"{backend} does not load here: {exc}")
    base, base_var = _scaled_ao(backend, scaled_stages[1.0], 0)
    ao, var = _scaled_ao(backend, scaled_stages[scale], 1)
    assert np.all(np.isfinite(ao)) and np.all((ao >= 0) & (ao <= 1))
    # The unscaled box is in view (AO = 1 everywhere was the failure): occlusion on a good part
    # of the image (ray-traced AO: mean ~0.82; screen-space AO at "low" sees less, 0.93-0.99).
    occluded = float(np.mean(base < 0.99))
    assert occluded > 0.1, occluded
    if base_var is not None:
        assert 0.78 < float(np.mean(base)) < 0.86, float(np.mean(base))
        z = invariance.z_score(ao, var, base, base_var)
        assert abs(z) <= invariance.Z_LIMIT, (
            f"{backend} at scale {scale:g}: mean AO {np.mean(ao):.4f} vs {np.mean(base):.4f} "
            f"unscaled ({z:+.2f} standard errors)")
    else:
        diff = np.abs(ao.astype(np.float64) - base)
        outliers = float(np.mean(diff > invariance.REALTIME_PIXEL_TOL))
        assert (diff.mean() <= invariance.REALTIME_MEAN_TOL
                and outliers <= invariance.REALTIME_OUTLIER_FRACTION), (
            f"{backend} at scale {scale:g}: mean |dAO| {diff.mean():.4f}, {outliers:.1%} "
            f"pixels over {invariance.REALTIME_PIXEL_TOL}")


def _rotation(axis, degrees) -> np.ndarray:
    return np.array(Gf.Matrix3d().SetRotate(Gf.Rotation(Gf.Vec3d(*axis), degrees))).T


@pytest.mark.parametrize("distortion, expect", [
    (np.diag([2.0, 2.0, 2.0]), None),
    (np.diag([1.0, 3.0, 1.0]), "non-uniform scale"),
    (np.array([[1.0, 0.4, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "shear"),
    (np.diag([-1.0, 1.0, 1.0]), "mirror"),
])
def test_camera_frame_is_usd_cores_frustum_and_names_what_it_drops(distortion, expect):
    """The rigid frame equals GfFrustum's position and rotation for uniform, non-uniform, sheared
    and mirrored camera matrices; only the uniform scale passes without a note."""
    from gipipe.scene.camera import camera_frame

    m = np.eye(4)
    m[:3, :3] = _rotation((1, 2, 3), 37.0) @ distortion
    m[:3, 3] = (1e5, -2.0, 3.5)
    frame, dropped = camera_frame(m)
    frustum = Gf.Frustum()
    frustum.SetPositionAndRotationFromMatrix(Gf.Matrix4d(m.T.tolist()))
    np.testing.assert_allclose(frame[:3, 3], np.array(frustum.position), rtol=0, atol=0)
    np.testing.assert_allclose(frame[:3, :3], np.array(Gf.Matrix3d(frustum.rotation)).T,
                               atol=1e-14)
    np.testing.assert_allclose(frame[:3, :3].T @ frame[:3, :3], np.eye(3), atol=1e-14)
    assert np.linalg.det(frame[:3, :3]) == pytest.approx(1.0)
    assert (dropped is None) if expect is None else (expect in dropped)


def test_a_sheared_camera_warns_naming_the_file_and_prim(usda, caplog):
    """A non-uniform scale under a rotated parent is a shear of the camera axes: rendered
    unsheared (GfFrustum's orthonormalised frame), and one warning line names file and prim."""
    body = QUAD + """
def Xform "Rig"
{
    double3 xformOp:scale = (1, 3, 1)
    float xformOp:rotateZ = 30
    uniform token[] xformOpOrder = ["xformOp:scale", "xformOp:rotateZ"]
""" + camera("Cam") + "}\n"
    path = usda(body, camera=False)
    with caplog.at_level("WARNING", logger="gipipe"):
        scene = load_stage(path)
    lines = [r.getMessage() for r in caplog.records if "camera transform" in r.getMessage()]
    assert len(lines) == 1 and str(path) in lines[0] and "/World/Rig/Cam" in lines[0], lines
    assert "shear" in lines[0] and "\n" not in lines[0]
    assert any("/World/Rig/Cam" in w and "shear" in w for w in scene.warnings)
    frame = scene.camera.frame
    np.testing.assert_allclose(frame[:3, :3].T @ frame[:3, :3], np.eye(3), atol=1e-14)
