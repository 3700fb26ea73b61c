"""Scene -> Mitsuba translation: the frame, the meshes, the lights, and a sensor that lines up
pixel for pixel with `gipipe.scene.camera.Camera` (tolerances: float32 ray directions, 1e-5)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (before mitsuba: points drjit at a usable LLVM)
from gipipe.scene.camera import Camera
from gipipe.scene import load_stage

ROOT = Path(__file__).resolve().parents[1]
STAGES = ROOT / "stages"

mi = pytest.importorskip("mitsuba")


@pytest.fixture(scope="module")
def translate():
    from gipipe.backends.mitsuba import translate as t

    t.set_variant("llvm_ad_rgb")
    return t


def _sensor_rays(sensor_dict, w, h):
    """Mitsuba sensor rays through every pixel centre: (origins, directions), each (h, w, 3)."""
    sensor = mi.load_dict(sensor_dict)
    j, i = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pos = mi.Point2f(((i + 0.5) / w).ravel().astype(np.float32),
                     ((j + 0.5) / h).ravel().astype(np.float32))
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    o = np.broadcast_to(np.array(ray.o, np.float64).T, (w * h, 3)).reshape(h, w, 3)
    d = np.broadcast_to(np.array(ray.d, np.float64).T, (w * h, 3)).reshape(h, w, 3)
    return o, d


def _rotation(ax, ay, az):
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


@pytest.mark.parametrize("window, resolution, scale", [
    ((-0.4, 0.4, -0.3, 0.3), (40, 30), 1.0),          # centred
    ((-0.1, 0.5, -0.45, 0.05), (36, 30), 1.0),       # aperture offsets in x and y
    ((-0.25, 0.35, -0.2, 0.4), (20, 20), 3.5),       # offsets, camera matrix with a scale
])
def test_perspective_sensor_rays_match_the_camera(translate, window, resolution, scale):
    c2w = np.eye(4)
    c2w[:3, :3] = _rotation(0.3, -1.1, 0.4) * scale
    c2w[:3, 3] = [1e5 + 3.0, -2.0, 7.5]
    cam = Camera("/cam", "perspective", c2w, window, 0.1, 100.0, resolution)
    centre, frame_scale = np.array([1e5, 0.0, 5.0]), 40.0
    o_m, d_m = _sensor_rays(translate.build_sensor(cam, centre, frame_scale), *resolution)
    o_ref, d_ref = cam.primary_rays()
    np.testing.assert_allclose(d_m, d_ref, atol=2e-6)
    # Mitsuba starts camera rays on the near plane: the origin lies on the reference ray.
    o_world = o_m * frame_scale + centre
    along = np.einsum("hwc,hwc->hw", o_world - o_ref, d_ref)
    np.testing.assert_allclose(o_world, o_ref + along[..., None] * d_ref, atol=1e-5 * frame_scale)
    assert np.all(along > 0)


def test_orthographic_sensor_rays_match_the_camera(translate):
    c2w = np.eye(4)
    c2w[:3, :3] = _rotation(-0.7, 0.2, 1.3)
    c2w[:3, 3] = [-4.0, 2.0, 9.0]
    window = (-3.0, 5.0, -1.0, 5.0)               # offset, 8 x 6 world units
    cam = Camera("/cam", "orthographic", c2w, window, 0.5, 100.0, (32, 24))
    centre, frame_scale = np.array([1.0, 2.0, 3.0]), 10.0
    o_m, d_m = _sensor_rays(translate.build_sensor(cam, centre, frame_scale), 32, 24)
    o_ref, d_ref = cam.primary_rays()
    np.testing.assert_allclose(d_m, d_ref, atol=2e-6)
    o_world = o_m * frame_scale + centre
    along = np.einsum("hwc,hwc->hw", o_world - o_ref, d_ref)
    np.testing.assert_allclose(o_world, o_ref + along[..., None] * d_ref, atol=1e-5 * frame_scale)


def test_frame_recentres_on_the_camera_and_rescales_by_the_ao_radius(translate):
    """The camera-relative frame (translate's module doc): centre = the camera's position,
    scale = the AO radius, so the Mitsuba scene's box is the world box moved and divided so."""
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(8, 8))
    ts = translate.build_mitsuba_scene(scene)
    eye = scene.camera.camera_to_world[:3, 3]
    np.testing.assert_array_equal(ts.centre, eye)
    assert ts.scale == scene.ao_radius and ts.scale < scene.diagonal / 4
    p = np.array([[1e5, -3.0, 2.0]])
    np.testing.assert_allclose(ts.to_world(ts.to_mitsuba(p)), p, rtol=1e-15)
    bbox = ts.mi_scene.bbox()
    expected = (np.asarray(scene.bounds, np.float64) - eye) / scene.ao_radius
    np.testing.assert_allclose(np.array(bbox.min), expected[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.array(bbox.max), expected[1], rtol=1e-5, atol=1e-5)


def test_meshes_come_from_the_numpy_buffers(translate):
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(8, 8))
    ts = translate.build_mitsuba_scene(scene)
    tri = scene.triangles()
    assert sum(g["triangles"] for g in ts.mesh_groups) == tri.count
    shapes = [s for s in ts.mi_scene.shapes() if s.is_mesh()]
    assert sum(s.face_count() for s in shapes) == tri.count
    # One group per material here; the light quad is the one area emitter, at its radiance.
    emitting = [g for g in ts.mesh_groups if g["radiance"] is not None]
    assert len(emitting) == 1
    light = next(l for l in scene.lights if l.type == "mesh")
    np.testing.assert_allclose(emitting[0]["radiance"], light.radiance)
    assert ts.emitters == [f"area {light.path}"]
    # Positions survive the trip: Mitsuba's vertices map back to the world corners.
    verts = np.concatenate([np.array(mi.traverse(s)["vertex_positions"]).reshape(-1, 3)
                            for s in shapes])
    world = np.sort(ts.to_world(verts), axis=0)
    np.testing.assert_allclose(world, np.sort(tri.positions, axis=0), atol=1e-6 * ts.scale)


def test_without_emitters_keeps_geometry_and_drops_lights(translate):
    scene = load_stage(STAGES / "hallway.usda", resolution=(8, 8))
    lit = translate.build_mitsuba_scene(scene)
    dark = translate.build_mitsuba_scene(scene, with_emitters=False)
    kinds = sorted(e.split()[0] for e in lit.emitters)
    assert kinds == ["rectangle+area"] + ["sphere+area"] * 3
    assert len(lit.mi_scene.emitters()) == 4 and len(dark.mi_scene.emitters()) == 0
    assert sum(s.is_mesh() for s in dark.mi_scene.shapes()) == len(dark.mesh_groups)
    assert len(dark.mi_scene.shapes()) == len(dark.mesh_groups)   # no light shapes left


def test_offset_ray_origin_moves_every_point_off_its_plane(translate):
    """Wächter & Binder: the offset point lies strictly on the normal's side, at every scale."""
    import drjit as dr

    from gipipe.backends.mitsuba.rays import offset_ray_origin

    rng = np.random.default_rng(3)
    n = rng.normal(size=(4096, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    mags = 10.0 ** rng.uniform(-8, 4, size=(4096, 1))
    p = (rng.normal(size=(4096, 3)) * mags).astype(np.float32)
    nf = n.astype(np.float32)
    out = offset_ray_origin(mi.Point3f(p.T), mi.Vector3f(nf.T))
    dr.eval(out)
    q = np.array(out, np.float64).T
    moved = np.einsum("ij,ij->i", q - p.astype(np.float64), nf.astype(np.float64))
    assert np.all(moved > 0)
    # ... and by little: at most INT_SCALE ulps (or FLOAT_SCALE near the origin) per component.
    from gipipe.backends.mitsuba.rays import FLOAT_SCALE, INT_SCALE
    bound = np.maximum(np.abs(p) * INT_SCALE * 2.0 ** -23 * 1.01, FLOAT_SCALE * 1.01)
    assert np.all(np.abs(q - p) <= bound)


TEXTURED_PLANE = """#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
)
def Xform "World"
{
    def Mesh "Plane" (prepend apiSchemas = ["MaterialBindingAPI"])
    {
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [(-1, 0, 1), (1, 0, 1), (1, 0, -1), (-1, 0, -1)]
        texCoord2f[] primvars:st = [(0, 0), (1, 0), (1, 1), (0, 1)] (interpolation = "vertex")
        uniform token subdivisionScheme = "none"
        rel material:binding = </World/Looks/Tex>
    }
    def "Looks"
    {
        def Material "Tex"
        {
            token outputs:surface.connect = </World/Looks/Tex/Surface.outputs:surface>
            def Shader "Surface"
            {
                uniform token info:id = "UsdPreviewSurface"
                color3f inputs:diffuseColor.connect = </World/Looks/Tex/Image.outputs:rgb>
                float inputs:roughness = 1
                token outputs:surface
            }
            def Shader "Image"
            {
                uniform token info:id = "UsdUVTexture"
                asset inputs:file = @./quadrants.exr@
                float2 inputs:st.connect = </World/Looks/Tex/St.outputs:result>
                float3 outputs:rgb
            }
            def Shader "St"
            {
                uniform token info:id = "UsdPrimvarReader_float2"
                string inputs:varname = "st"
                float2 outputs:result
            }
        }
    }
    def DomeLight "Sky"
    {
        float inputs:intensity = 2
    }
    def Camera "Camera"
    {
        float focalLength = 50
        float horizontalAperture = 50
        float verticalAperture = 50
        float2 clippingRange = (0.01, 100)
        matrix4d xformOp:transform = ((1, 0, 0, 0), (0, 0, -1, 0), (0, 1, 0, 0), (0, 2, 0, 1))
        uniform token[] xformOpOrder = ["xformOp:transform"]
    }
}
"""


def test_textures_keep_their_orientation(tmp_path):
    """A texture of 2x2 blocks (file row 0 = v = 1 = far edge, seen at the image top): each
    quadrant of the image shows its texel, times the dome radiance (an open plane under a uniform dome
    reflects rho * L)."""
    from gipipe.render import render_scene

    texels = np.array([[[0.8, 0.1, 0.1], [0.1, 0.8, 0.1]],      # top row: red | green
                       [[0.1, 0.1, 0.8], [0.6, 0.6, 0.6]]], np.float32)
    import OpenImageIO as oiio

    image = np.ascontiguousarray(np.repeat(np.repeat(texels, 8, axis=0), 8, axis=1))
    out = oiio.ImageOutput.create(str(tmp_path / "quadrants.exr"))
    out.open(str(tmp_path / "quadrants.exr"), oiio.ImageSpec(16, 16, 3, oiio.FLOAT))
    out.write_image(image)       # 16x16: quadrant centres are far from bilinear blending
    out.close()
    (tmp_path / "plane.usda").write_text(TEXTURED_PLANE)
    scene = load_stage(tmp_path / "plane.usda", resolution=(32, 32))
    assert scene.materials[0].diffuse_texture is not None
    result = render_scene(scene, "reference", spp=64, cache_dir="off")
    beauty = result.aovs["beauty"].data
    # The plane spans the window exactly ([-1, 1]^2 at distance 2 with a 53.1 deg field).
    quadrant = {(0, 0): beauty[6:10, 6:10], (0, 1): beauty[6:10, 22:26],
                (1, 0): beauty[22:26, 6:10], (1, 1): beauty[22:26, 22:26]}
    for (row, col), pixels in quadrant.items():
        np.testing.assert_allclose(pixels.reshape(-1, 3).mean(axis=0), 2.0 * texels[row, col],
                                   rtol=0.03, err_msg=f"quadrant {row, col}")
