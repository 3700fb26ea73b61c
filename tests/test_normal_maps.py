"""Normal-mapped direct light against a numerical integration, seen from several angles.

A Lambertian quad (albedo 0.5) with a tangent-space normal map (UsdPreviewSurface ``normal``,
an 8-bit PNG written here with OpenImageIO, decoded with scale 2 and bias -1) under a sun of
irradiance pi: the direct radiance at a point is albedo * max(n_map . l, 0), whatever the view.
The truth is computed here in numpy from what this file authored (the camera's pixel-centre
rays, the quad's plane, the PNG's bytes with bilinear filtering) and shares no code with
gipipe: its value at every pixel centre whose ray meets the quad, compared through the ratio
of the image sums over those pixels.

The view must not enter: Mitsuba's ``normalmap`` flips a mapped normal that turns away from the
viewer (Schüssler et al. 2017's "flip") and adds a terminator term, which made the reference
read 0.993 / 1.147 / 1.448 x the truth from 0 / 60 / 75 degrees here, and 1.680 / 0.418 on the
ridged map seen from +60 / -60 degrees (docs/reference.md, "Normal maps").
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

import gipipe  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit loads)
from gipipe.backends.registry import get_backend
from gipipe.scene.effects import EffectPlan
from gipipe.errors import BackendUnavailable
from gipipe.render import render_scene
from gipipe.scene import load_stage
from conftest import registered_backends
from test_materials import bind, grid_mesh, new_stage, preview_material, texture_shader, \
    write_image

ALBEDO = 0.5
HALF = 1.5                 # the quad spans [-HALF, HALF]^2 at z = 0, facing +Z
DISTANCE = 6.0             # camera distance from the quad's centre
FOCAL, APERTURE = 50.0, 36.0
RESOLUTION = 96
TEXELS = 32
SUN_TILT = 30.0            # degrees between the sun and the quad's normal
# Reference samples per pixel: a sun is a delta light, and with every camera ray through the
# pixel centre ("centre") each sample of direct light is the same number, so the variance layer
# is 0 up to float rounding and 4 samples give the converged value (checked below).
SPP = 4
# Allowed |ratio - 1|. The reference: its per-pixel estimator has no spread here (variance layer
# 0 up to rounding, asserted), so what is left is float32 texture filtering: measured 1.00000 on
# all five views; 0.005 is far above that and far below the 7-68 % the view used to move it.
# The other backends sample a mipmapped normal map (Toksvig's length in the albedo), which
# averages the texels under a pixel: measured 0.9985 / 0.9985 / 1.0001 (smooth map, 0 / 60 / 75
# degrees) and 0.9878 / 0.9907 (ridged, +60 / -60) in raster, ssao, ssdo and the bake alike,
# so 0.02.
TOLERANCE = {"reference": 0.005}
GL_TOLERANCE = 0.02
# Backends' sample settings (Monte Carlo ones only take them).
SAMPLES = {"reference": {"spp": SPP, "pixel_sampling": "centre"},
           "bake": {"ao_samples": 16, "light_samples": 16, "indirect_samples": 4}}


def smooth_map(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Tangent-space normals tilting up to 40 degrees along each of u and v (one period)."""
    a = math.tan(math.radians(40.0))
    n = np.stack([a * np.sin(2 * np.pi * s), a * np.sin(2 * np.pi * t), np.ones_like(s)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def ridged_map(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Ridges along v: normals tilting up to 63 degrees towards -u and +u (two periods)."""
    a = math.tan(math.radians(63.0))
    n = np.stack([a * np.sin(4 * np.pi * s), np.zeros_like(s), np.ones_like(s)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def normal_png(path: Path, pattern) -> np.ndarray:
    """Write ``pattern`` at texel centres as an 8-bit PNG of (n + 1) / 2 (row 0 = the top of
    the image = t near 1); returns the decoded texels (rows, cols, 3), 2 byte / 255 - 1."""
    centres = (np.arange(TEXELS) + 0.5) / TEXELS
    s, t = np.meshgrid(centres, 1.0 - centres)
    encoded = np.round((pattern(s, t) + 1.0) * 0.5 * 255.0).astype(np.uint8)
    write_image(path, encoded, fmt="uint8")
    return encoded.astype(np.float64) / 255.0 * 2.0 - 1.0


def normal_mapped_quad(path: Path, pattern, axis: str, view: float,
                       below: bool = False) -> tuple[Path, np.ndarray]:
    """The stage: the quad with the normal map, the sun ``SUN_TILT`` degrees off its normal
    turned about ``axis`` ("x" or "y"), the camera ``view`` degrees off it about the same axis
    (the same side as the sun for positive angles), looking at the quad's centre. ``below``:
    the quad double-sided, and the sun and camera turned half a turn about x (its back seen)."""
    stage = new_stage(path)
    look, surface = preview_material(stage, "Mapped", (ALBEDO,) * 3)
    texels = normal_png(path.parent / "normal.png", pattern)
    output = texture_shader(stage, "/World/Looks/Mapped", "Normal", "./normal.png")
    texture = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/Mapped/Normal"))
    texture.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(2, 2, 2, 1))
    texture.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(-1, -1, -1, 0))
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
    surface.CreateInput("normal", Sdf.ValueTypeNames.Normal3f).ConnectToSource(output)
    quad = grid_mesh(stage, "/World/Quad", 1, 1, half=(HALF, HALF))
    quad.CreateDoubleSidedAttr(below)
    bind(quad, look)
    light = UsdLux.DistantLight.Define(stage, "/World/Sun")
    light.CreateAngleAttr(0.0)
    light.CreateIntensityAttr(float(np.pi))
    camera = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Camera"))
    camera.ClearXformOpOrder()
    for xformable, angle in ((UsdGeom.Xformable(light), SUN_TILT), (camera, view)):
        if below:
            xformable.AddRotateXOp(opSuffix="below").Set(180.0)
        op = xformable.AddRotateXOp() if axis == "x" else xformable.AddRotateYOp()
        op.Set(float(angle))
    camera.AddTranslateOp().Set(Gf.Vec3d(0, 0, DISTANCE))
    camera_prim = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    camera_prim.GetFocalLengthAttr().Set(FOCAL)
    camera_prim.GetHorizontalApertureAttr().Set(APERTURE)
    camera_prim.GetVerticalApertureAttr().Set(APERTURE)
    stage.Save()
    return path, texels


def rotation(axis: str, degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def bilinear_repeat(texels: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Bilinear lookup at texture coordinates (s, t) (t up, row 0 at the top), texel centres at
    (i + 0.5) / n, wrapping."""
    rows, cols = texels.shape[:2]
    x = s * cols - 0.5
    y = (1.0 - t) * rows - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    at = lambda r, c: texels[r % rows, c % cols]   # noqa: E731
    return ((1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x0 + 1))
            + fy * ((1 - fx) * at(y0 + 1, x0) + fx * at(y0 + 1, x0 + 1)))


def lambert_truth(texels: np.ndarray, axis: str, view: float,
                  below: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(direct radiance (H, W), mask of pixels whose centre ray meets the quad): numpy only.
    ``below``: the back is seen and lit, and shades with the mapped normal reversed."""
    half_turn = rotation("x", 180.0 if below else 0.0)
    turn = half_turn @ rotation(axis, view)
    eye = turn @ np.array([0.0, 0.0, DISTANCE])
    centres = (np.arange(RESOLUTION) + 0.5) / RESOLUTION
    px, py = np.meshgrid(centres, centres)
    half_width = 0.5 * APERTURE / FOCAL
    local = np.stack([(2 * px - 1) * half_width, (1 - 2 * py) * half_width,
                      -np.ones_like(px)], -1)
    d = local @ turn.T
    distance = -eye[2] / d[..., 2]
    hit = eye + distance[..., None] * d
    inside = (distance > 0) & (np.abs(hit[..., 0]) < HALF) & (np.abs(hit[..., 1]) < HALF)
    s = (hit[..., 0] + HALF) / (2 * HALF)
    t = (hit[..., 1] + HALF) / (2 * HALF)
    n = bilinear_repeat(texels, s, t)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    to_sun = half_turn @ rotation(axis, SUN_TILT) @ np.array([0.0, 0.0, 1.0])
    # Tangent +x (u grows with x), bitangent +y (v with y), normal +z: n is already in world.
    radiance = ALBEDO * np.maximum((-n if below else n) @ to_sun, 0.0)
    return np.where(inside, radiance, 0.0), inside


def render_direct(path: Path, name: str) -> tuple[np.ndarray, object]:
    backend = get_backend(name)
    try:
        backend.check_available()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))
    scene = load_stage(path, resolution=(RESOLUTION, RESOLUTION))
    scene.effects = EffectPlan(frozenset({"direct"}), "authored")
    result = render_scene(scene, name, "default", **SAMPLES.get(name, {}))
    return result.aovs["direct"].data[..., 0].astype(np.float64), result


def direct_ratio(tmp_path: Path, name: str, pattern, axis: str, view: float,
                 below: bool = False) -> float:
    """gipipe's direct light over the truth, summed over the pixels that see the quad (a
    one-pixel rim of the quad's outline left out: the rasteriser's coverage rule and float
    rounding may differ there)."""
    from scipy.ndimage import binary_erosion

    folder = tmp_path / f"{name}_{axis}_{view:g}{'_below' if below else ''}"
    folder.mkdir()
    path, texels = normal_mapped_quad(folder / "quad.usda", pattern, axis, view, below)
    truth, inside = lambert_truth(texels, axis, view, below)
    direct, result = render_direct(path, name)
    if name == "reference":
        # What the variance layer holds is float rounding of S2 - S1^2 / N (measured 2.5e-9).
        spread = np.sqrt(float(np.max(result.aovs["direct"].variance)))
        assert spread <= 1e-3 * direct.max(), \
            f"a sun seen through pixel centres has no Monte Carlo spread (sd {spread:.2g})"
    core = binary_erosion(inside)
    ratio = direct[core].sum() / truth[core].sum()
    print(f"{name} map {pattern.__name__} view {view:+g} deg about {axis}"
          f"{' (back face)' if below else ''}: gipipe / truth "
          f"{ratio:.5f} over {core.sum()} pixels")
    return ratio


VIEWS = (0.0, 60.0, 75.0)


@pytest.mark.parametrize("view", VIEWS)
def test_reference_normal_map_does_not_depend_on_the_view(tmp_path, view):
    """The smooth map seen from 0, 60 and 75 degrees: gipipe / truth is 1 within
    TOLERANCE (it read 0.993 / 1.147 / 1.448 with Mitsuba's normalmap)."""
    ratio = direct_ratio(tmp_path, "reference", smooth_map, "x", view)
    assert abs(ratio - 1.0) <= TOLERANCE["reference"]


@pytest.mark.parametrize("view", (60.0, -60.0))
def test_reference_ridged_normal_map_from_either_side(tmp_path, view):
    """Ridges tilting up to 63 degrees, the sun 30 degrees off the normal across them, seen from
    +60 and -60 degrees: gipipe / truth is 1 within TOLERANCE (1.680 / 0.418 with Mitsuba's
    normalmap)."""
    ratio = direct_ratio(tmp_path, "reference", ridged_map, "y", view)
    assert abs(ratio - 1.0) <= TOLERANCE["reference"]


@pytest.mark.parametrize("view", (60.0, -60.0))
def test_reference_double_sided_back_shades_with_the_reversed_mapped_normal(tmp_path, view):
    """The ridged quad, double-sided, seen and lit from its back: the back shades with -n (the
    G-buffer's convention; Mitsuba's twosided around its normalmap shades the mirror image
    (n_x, n_y, -n_z), which swaps the lit and the dark ridges)."""
    ratio = direct_ratio(tmp_path, "reference", ridged_map, "y", view, below=True)
    assert abs(ratio - 1.0) <= TOLERANCE["reference"]


# Every other backend producing direct light (the GL ones and the bake's view of its lightmaps).
OTHER_DIRECT = [name for name in registered_backends(lambda backend: "direct" in backend.effects)
                if name != "reference"]


@pytest.mark.parametrize("name", OTHER_DIRECT)
@pytest.mark.parametrize("case", [("smooth", "x", v) for v in VIEWS]
                         + [(kind, "y", v) for kind in ("ridged", "back") for v in (60.0, -60.0)],
                         ids=lambda c: f"{c[0]}-{c[2]:+g}")
def test_normal_mapped_direct_light_matches_the_integration_in_every_backend(tmp_path, name,
                                                                           case):
    """The same views in every other backend that draws direct light, within GL_TOLERANCE, and
    the ridged quad's double-sided back seen and lit from behind (it shades with -n; the
    G-buffer's screen-space tangent used to flip there, shading the mirror image: 0.80 / 1.22)."""
    if case[0] == "back" and name == "bake":
        pytest.skip("the bake's texels hold one side's irradiance (docs/bake.md, Limitations): "
                    "a double-sided back lit from behind reads its front's light")
    pattern = {"smooth": smooth_map, "ridged": ridged_map, "back": ridged_map}[case[0]]
    ratio = direct_ratio(tmp_path, name, pattern, case[1], case[2], case[0] == "back")
    assert abs(ratio - 1.0) <= GL_TOLERANCE


@pytest.mark.parametrize("name", registered_backends(lambda backend: "direct" in backend.effects))
def test_normal_map_decoding_to_zero_shades_with_the_mesh_normal(tmp_path, name):
    """A map whose scale and bias make every normal (0, 0, 0) has no direction to shade with:
    every backend falls back to the mesh normal (direct = albedo cos 30deg), with no NaN. The
    G-buffer kept such texels at length 0, whose Toksvig length then made the quad black."""
    path, _ = normal_mapped_quad(tmp_path / "zero.usda", smooth_map, "x", 0.0)
    stage = Usd.Stage.Open(str(path))
    texture = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/Mapped/Normal"))
    texture.GetInput("scale").Set(Gf.Vec4f(0, 0, 0, 1))
    texture.GetInput("bias").Set(Gf.Vec4f(0, 0, 0, 0))
    stage.Save()
    direct, _ = render_direct(path, name)
    quad = direct[direct > 0]
    expected = ALBEDO * math.cos(math.radians(SUN_TILT))
    print(f"{name}: zero normal map, direct {quad.mean():.4f} (mesh normal {expected:.4f})")
    assert np.isfinite(direct).all()
    assert abs(quad.mean() / expected - 1) <= 0.005


@pytest.mark.parametrize("view", (0.0, 80.0, -80.0))
def test_gipipe_normalmap_samples_by_its_own_pdf(view):
    """The plugin's ``sample`` draws directions by its ``pdf`` (Mitsuba's chi^2 test over the
    sphere, a mapped normal tilted 50 degrees, viewed from above and from 80 degrees on either
    side, once beyond the mapped hemisphere), and its weight is eval / pdf (the albedo). The
    three views give the same histogram: the view does not enter."""
    import drjit as dr

    from gipipe.backends.mitsuba.normalmap import PLUGIN, register
    from gipipe.backends.mitsuba.translate import set_variant

    mi = set_variant("llvm_ad_rgb")
    from mitsuba.chi2 import ChiSquareTest, SphericalDomain

    register()
    tilt = math.radians(50.0)
    encoded = (np.array([math.sin(tilt), 0.0, math.cos(tilt)]) + 1.0) / 2.0
    bsdf = mi.load_dict({
        "type": PLUGIN,
        "normalmap": {"type": "bitmap", "raw": True,
                      "bitmap": mi.Bitmap(np.broadcast_to(encoded, (2, 2, 3)).astype(np.float32))},
        "bsdf": {"type": "twosided", "bsdf": {"type": "diffuse",
                                             "reflectance": {"type": "rgb", "value": ALBEDO}}}})
    a = math.radians(view)
    wi = mi.Vector3f(math.sin(a), 0.0, math.cos(a))
    ctx = mi.BSDFContext()

    def interaction(n):
        si = dr.zeros(mi.SurfaceInteraction3f, n)
        si.n = mi.Normal3f(0.0, 0.0, 1.0)
        si.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
        si.uv = mi.Point2f(0.5, 0.5)
        si.wi = wi
        return si

    def sample(u, *args):
        bs, weight = bsdf.sample(ctx, interaction(dr.width(u)), u[0], mi.Point2f(u[1], u[2]))
        return bs.wo, dr.select(weight[0] > 0, 1.0, 0.0)

    def pdf(wo, *args):
        return bsdf.pdf(ctx, interaction(dr.width(wo)), wo)

    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf,
                         sample_dim=3)
    assert chi2.run(), chi2.messages
    u = np.random.default_rng(3).random((3, 4096))
    si = interaction(4096)
    bs, weight = bsdf.sample(ctx, si, mi.Float(u[0]), mi.Point2f(u[1], u[2]))
    value, density = bsdf.eval_pdf(ctx, si, bs.wo)
    w, v, p = (np.asarray(x, np.float64) for x in (weight[0], value[0], density))
    kept = p > 0
    assert kept.mean() > 0.5
    np.testing.assert_allclose(w[kept], v[kept] / p[kept], rtol=1e-4)
    np.testing.assert_allclose(w[kept], ALBEDO, rtol=1e-4)
