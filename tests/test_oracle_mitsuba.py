"""Mitsuba's own loader as the oracle of gipipe's translation.

Each built-in stage with light is written here directly as a Mitsuba scene dict from what
usd-core reads (``UsdGeom.Mesh`` points and faces under ``ComputeLocalToWorldTransform``,
PointInstancer instances from ``ComputeInstanceTransformsAtTime``, ``UsdShade`` bound
materials, ``UsdLux`` inputs, ``UsdGeom.Camera.GetCamera()``), in world
units, with none of gipipe (not `gipipe.backends.mitsuba.translate`, not `gipipe.scene.lights`), and
rendered with Mitsuba's stock ``path`` integrator inside ``moment`` (per-sample variance, CIE
XYZ). gipipe's reference ``beauty`` of the same stage must pass Mitsuba's image test: a per-pixel
two-sided z-test, Sidak-corrected to alpha 0.01 over the image, at least 99.75% of pixel-channels
consistent (`gipipe.scoring.metrics.mitsuba_gate`, each image with its own variance), and the image
mean within 3 standard errors.

Normal-mapped materials: generated stages (a floor with a random tangent-space normal map,
turned about its normal, under a sun and a sphere light) read the same way, the map by
Mitsuba's own ``normalmap`` from the PNG, with its flip of normals turned away from the viewer
and its terminator term off. That is Lambert with the mapped normal only where every mapped
normal faces the camera, so those stages are seen from near their normal and gipipe's
``direct`` must pass the same image test: it checks the translation (decoding, v flip, tangent
frame, wrap). Seen at grazing, where mapped normals turn away, Mitsuba's normalmap depends on
the view (mirrored with its flip, black without) and gipipe's is judged against a numpy
integration of Lambert with the mapped normal (a ray caster over the stage's triangles read
with usd-core, the PNG with OpenImageIO), the oracle that caught the view-dependent reference.

A stage authored here with partial opacity (opacity from an RGBA texture's alpha,
opacityThreshold 0) is read the same way, its material as Mitsuba's ``mask`` BSDF around the
diffuse one (the alpha as Mitsuba's Bitmap reads the file), and rendered with ``volpath``
instead, whose shadow rays pass null surfaces weighted by their transmission.

``make test`` runs the first examples (small images); ``GIPIPE_ORACLE_EXAMPLES=N`` runs N of
`EXAMPLES` (more stages, larger images, other seeds) and of each normal-map list: ``make
oracles``.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401
from gipipe.backends.registry import get_backend
from gipipe.scoring.metrics import mitsuba_gate
from gipipe.render import render_scene
from gipipe.scene import load_stage

mi = pytest.importorskip("mitsuba")
from pxr import Gf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade  # noqa: E402

STAGES = Path(__file__).resolve().parents[1] / "stages"
GIPIPE_SPP = 256
NATIVE_SPP = 1024
# Linear sRGB (Rec. 709, D65) -> CIE XYZ, the matrix of Mitsuba's srgb_to_xyz (moment's space).
SRGB_TO_XYZ = np.array([[0.412453, 0.357580, 0.180423],
                        [0.212671, 0.715160, 0.072169],
                        [0.019334, 0.119193, 0.950227]])
# (stage, width, seed): the first DEFAULT_EXAMPLES run in make test.
EXAMPLES = [("cornell_box", 24, 1), ("hallway", 24, 2), ("window_interior", 24, 3),
            ("forest", 24, 10),
            ("cornell_box", 64, 4), ("hallway", 64, 5), ("window_interior", 64, 6),
            ("forest", 64, 11),
            ("cornell_box", 128, 7), ("hallway", 128, 8), ("window_interior", 128, 9),
            ("forest", 128, 12)]
DEFAULT_EXAMPLES = 4
COUNT = int(os.environ.get("GIPIPE_ORACLE_EXAMPLES", DEFAULT_EXAMPLES))


# --------------------------------------------------------------------------------------------
# The stage as usd-core reads it, written as a Mitsuba dict
# --------------------------------------------------------------------------------------------

def _matrix(gf_matrix) -> np.ndarray:
    """Gf.Matrix4d (row vectors) -> (4, 4) column-vector matrix."""
    return np.array(gf_matrix, np.float64).T


def _rgb(value) -> dict:
    return {"type": "rgb", "value": [float(v) for v in value]}


BLACK = {"type": "diffuse", "reflectance": _rgb((0, 0, 0))}


def _surface_inputs(prim) -> tuple[tuple, tuple]:
    """(diffuseColor, emissiveColor) of the UsdPreviewSurface bound to ``prim``."""
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    diffuse, emission = (0.18, 0.18, 0.18), (0.0, 0.0, 0.0)
    if material:
        shader = material.ComputeSurfaceSource()[0]
        for name, default in (("diffuseColor", diffuse), ("emissiveColor", emission)):
            value = shader.GetInput(name).Get() if shader.GetInput(name) else None
            if name == "diffuseColor":
                diffuse = tuple(value) if value is not None else default
            else:
                emission = tuple(value) if value is not None else default
    return diffuse, emission


def _normal_map(prim) -> str | None:
    """The file of the UsdUVTexture feeding the bound UsdPreviewSurface's ``normal`` (None
    without one). The oracle reads the usual encoding only: scale (2, 2, 2), bias (-1, -1, -1),
    raw, repeat-wrapped, through a vertex primvar ``st``."""
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if not material:
        return None
    shader = material.ComputeSurfaceSource()[0]
    normal = shader.GetInput("normal")
    if not normal or not normal.HasConnectedSource():
        return None
    texture = UsdShade.Shader(normal.GetConnectedSource()[0].GetPrim())
    assert texture.GetIdAttr().Get() == "UsdUVTexture"
    for name, expected in (("scale", (2, 2, 2)), ("bias", (-1, -1, -1))):
        assert tuple(texture.GetInput(name).Get())[:3] == expected, \
            f"the oracle does not read a normal map {name} other than {expected}"
    assert texture.GetInput("sourceColorSpace").Get() == "raw"
    for wrap in ("wrapS", "wrapT"):
        authored = texture.GetInput(wrap)
        assert not authored or authored.Get() == "repeat", "the oracle wraps with repeat only"
    return texture.GetInput("file").Get().resolvedPath


def _opacity_texture(prim):
    """(the UsdUVTexture's resolved file path, its output channel) feeding the bound
    UsdPreviewSurface's ``opacity``, which must be partial (opacityThreshold 0); None when
    opacity is not connected (a constant opacity below 1 is not read here)."""
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if not material:
        return None
    shader = material.ComputeSurfaceSource()[0]
    opacity = shader.GetInput("opacity")
    if not opacity or not opacity.HasConnectedSource():
        assert not opacity or opacity.Get() in (None, 1.0), "the oracle reads opacity textures only"
        return None
    threshold = shader.GetInput("opacityThreshold")
    assert not threshold or not threshold.Get(), "the oracle reads partial opacity only"
    sources, _ = opacity.GetConnectedSources()
    texture = UsdShade.Shader(sources[0].source.GetPrim())
    assert texture.GetIdAttr().Get() == "UsdUVTexture"
    return texture.GetInput("file").Get().resolvedPath, sources[0].sourceName


def _opacity_dict(file: str, output: str) -> dict:
    """The channel ``output`` of ``file``, as Mitsuba's own Bitmap reads it, as a bitmap
    texture (bilinear, repeat: UsdUVTexture's defaults)."""
    bitmap = mi.Bitmap(file)
    names = [bitmap.struct_()[k].name for k in range(bitmap.channel_count())]
    channel = np.array(bitmap, np.float32)[..., names.index(output.upper())]
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(channel[..., None])),
            "raw": True, "filter_type": "bilinear"}


def _mesh_dict(prim, time, to_worlds=None) -> dict:
    """One mi.Mesh of ``prim`` placed by each (4, 4) column-vector matrix of ``to_worlds``
    (default: its own local-to-world transform)."""
    mesh = UsdGeom.Mesh(prim)
    if to_worlds is None:
        to_worlds = [_matrix(mesh.ComputeLocalToWorldTransform(time))]
    local = np.array(mesh.GetPointsAttr().Get(time), np.float64)
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get(time))
    indices = np.array(mesh.GetFaceVertexIndicesAttr().Get(time))
    fan, start = [], 0
    for count in counts:                       # fan triangulation of each polygon
        face = indices[start:start + count]
        fan += [(face[0], face[i], face[i + 1]) for i in range(1, count - 1)]
        start += count
    fan = np.array(fan, np.int64)
    left = mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded
    points, triangles = [], []
    for k, to_world in enumerate(to_worlds):
        points.append(local @ to_world[:3, :3].T + to_world[:3, 3])
        flip = left != (np.linalg.det(to_world[:3, :3]) < 0)
        triangles.append((fan[:, ::-1] if flip else fan) + k * len(local))
    points = np.concatenate(points)
    triangles = np.concatenate(triangles).astype(np.uint32)
    # Authored per-point normals shade (smooth trunks); uniform ones are the faces' own.
    normals = None
    authored = mesh.GetNormalsAttr().Get(time)
    if authored is not None and mesh.GetNormalsInterpolation() in (UsdGeom.Tokens.vertex,
                                                                   UsdGeom.Tokens.varying):
        authored = np.array(authored, np.float64)
        assert len(authored) == len(local), f"{prim.GetPath()}: normals per point expected"
        normals = np.concatenate([authored @ np.linalg.inv(m[:3, :3]) for m in to_worlds])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    else:
        assert authored is None or mesh.GetNormalsInterpolation() == UsdGeom.Tokens.uniform, \
            f"the oracle does not read {mesh.GetNormalsInterpolation()} normals"
    diffuse, emission = _surface_inputs(prim)
    bsdf = {"type": "diffuse", "reflectance": _rgb(diffuse)}
    normal_file = _normal_map(prim)
    texcoords = None
    if normal_file is not None:
        # Mitsuba's own normalmap reading the file itself (raw, bilinear), without its flip of
        # normals turned away from the viewer and its terminator term: Lambert with the mapped
        # normal wherever every mapped normal faces the camera (the normal-mapped examples are
        # built so; where one turns away tests/test_normal_maps.py's integration is the truth).
        bsdf = {"type": "normalmap", "flip_invalid_normals": False,
                "use_shadowing_function": False, "bsdf": bsdf,
                "normalmap": {"type": "bitmap", "filename": normal_file, "raw": True,
                              "filter_type": "bilinear", "wrap_mode": "repeat"}}
        st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
        assert st.GetInterpolation() == UsdGeom.Tokens.vertex, "the oracle reads vertex st only"
        st = np.array(st.Get(time), np.float64)
        # Mitsuba's uv (0, 0) is the image's first (top) row; USD's st (0, 0) its bottom.
        texcoords = np.concatenate([np.stack([st[:, 0], 1.0 - st[:, 1]], 1)] * len(to_worlds))
    if mesh.GetDoubleSidedAttr().Get(time):
        bsdf = {"type": "twosided", "bsdf": bsdf}
    # Partial opacity: Mitsuba's mask BSDF, whose null component its path tracer follows.
    opacity = _opacity_texture(prim)
    if opacity is not None:
        bsdf = {"type": "mask", "opacity": _opacity_dict(*opacity), "bsdf": bsdf}
        if texcoords is None:
            st = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
            assert st.GetInterpolation() == UsdGeom.Tokens.vertex, "the oracle reads vertex st"
            st = np.array(st.Get(time), np.float64)
            # Mitsuba's v = 0 is a texture's top row, USD's bottom.
            texcoords = np.concatenate([np.stack([st[:, 0], 1.0 - st[:, 1]], 1)] * len(to_worlds))
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if any(e > 0 for e in emission):
        props["emitter"] = mi.load_dict({"type": "area", "radiance": _rgb(emission)})
    out = mi.Mesh(str(prim.GetPath()), len(points), len(triangles), props,
                  has_vertex_normals=normals is not None,
                  has_vertex_texcoords=texcoords is not None)
    params = mi.traverse(out)
    params["vertex_positions"] = mi.Float(points.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(triangles.ravel())
    if normals is not None:
        params["vertex_normals"] = mi.Float(normals.astype(np.float32).ravel())
    if texcoords is not None:
        params["vertex_texcoords"] = mi.Float(texcoords.astype(np.float32).ravel())
    params.update()
    return out


def _scaled_emission(light, time) -> np.ndarray:
    """UsdLux: intensity * 2^exposure * color."""
    api = UsdLux.LightAPI(light)
    color = np.array(api.GetColorAttr().Get(time) or (1, 1, 1), np.float64)
    intensity = api.GetIntensityAttr().Get(time)
    exposure = api.GetExposureAttr().Get(time) or 0.0
    assert not api.GetEnableColorTemperatureAttr().Get(time)
    return (1.0 if intensity is None else intensity) * 2.0 ** exposure * color


def _light_dict(prim, time) -> dict:
    to_world = _matrix(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))
    s = _scaled_emission(prim, time)
    normalize = bool(UsdLux.LightAPI(prim).GetNormalizeAttr().Get(time))
    T = mi.ScalarTransform4f
    if prim.IsA(UsdLux.SphereLight):
        light = UsdLux.SphereLight(prim)
        assert not light.GetTreatAsPointAttr().Get(time)
        scale = abs(np.linalg.det(to_world[:3, :3])) ** (1 / 3)
        radius = light.GetRadiusAttr().Get(time) * scale
        radiance = s / (4 * math.pi * radius ** 2) if normalize else s
        return {"type": "sphere", "center": to_world[:3, 3].tolist(), "radius": float(radius),
                "bsdf": BLACK, "emitter": {"type": "area", "radiance": _rgb(radiance)}}
    if prim.IsA(UsdLux.RectLight):
        light = UsdLux.RectLight(prim)
        w, h = light.GetWidthAttr().Get(time), light.GetHeightAttr().Get(time)
        # Mitsuba's rectangle spans [-1, 1]^2 and emits along +Z; UsdLux's along -Z: turn it
        # half a turn about X.
        local = to_world @ np.diag([w / 2, h / 2, 1.0, 1.0]) @ np.diag([1.0, -1.0, -1.0, 1.0])
        area = w * h * np.linalg.norm(np.cross(to_world[:3, 0], to_world[:3, 1]))
        radiance = s / area if normalize else s
        return {"type": "rectangle", "to_world": T(local.tolist()), "bsdf": BLACK,
                "emitter": {"type": "area", "radiance": _rgb(radiance)}}
    if prim.IsA(UsdLux.DistantLight):
        angle = UsdLux.DistantLight(prim).GetAngleAttr().Get(time) or 0.0
        # Irradiance on a surface facing the light: s when normalised (or a point-like sun),
        # else the radiance s over the sun's solid angle projected: s pi sin^2(angle / 2).
        irradiance = s if normalize or angle <= 0 else s * math.pi * math.sin(
            math.radians(angle) / 2) ** 2
        direction = to_world[:3, :3] @ np.array([0.0, 0.0, -1.0])
        return {"type": "directional",
                "direction": (direction / np.linalg.norm(direction)).tolist(),
                "irradiance": _rgb(irradiance)}
    if prim.IsA(UsdLux.DomeLight):
        assert not UsdLux.DomeLight(prim).GetTextureFileAttr().Get(time)
        return {"type": "constant", "radiance": _rgb(s)}
    raise AssertionError(f"the oracle does not read {prim.GetTypeName()} ({prim.GetPath()})")


def _sensor_dict(stage, width: int, time) -> tuple[dict, int, int]:
    """The RenderSettings camera, its resolution scaled to ``width`` pixels wide."""
    settings = UsdRender.Settings(stage.GetPrimAtPath(stage.GetMetadata("renderSettingsPrimPath")))
    camera_prim = stage.GetPrimAtPath(settings.GetCameraRel().GetTargets()[0])
    res = settings.GetResolutionAttr().Get()
    height = round(width * res[1] / res[0])
    camera = UsdGeom.Camera(camera_prim).GetCamera(time)
    h_ap, v_ap = camera.horizontalAperture, camera.verticalAperture
    if width / height > h_ap / v_ap:          # expandAperture: the image's aspect wins
        h_ap = v_ap * width / height
    assert camera.projection == Gf.Camera.Perspective
    assert camera.horizontalApertureOffset == 0 and camera.verticalApertureOffset == 0
    fov_x = math.degrees(2 * math.atan(0.5 * h_ap / camera.focalLength))
    c2w = _matrix(camera.transform)
    eye = c2w[:3, 3]
    forward = c2w[:3, :3] @ np.array([0.0, 0.0, -1.0])
    up = c2w[:3, :3] @ np.array([0.0, 1.0, 0.0])
    clip = camera.clippingRange
    return ({"type": "perspective", "fov": fov_x, "fov_axis": "x",
             "near_clip": float(clip.min), "far_clip": float(clip.max),
             "to_world": mi.ScalarTransform4f().look_at(origin=eye.tolist(),
                                                        target=(eye + forward).tolist(),
                                                        up=up.tolist()),
             "sampler": {"type": "independent"},
             "film": {"type": "hdrfilm", "width": width, "height": height,
                      "rfilter": {"type": "box"}, "pixel_format": "rgb"}},
            width, height)


def _instanced_meshes(prim, time) -> list:
    """One mi.Mesh per Mesh under each prototype of a PointInstancer, holding every instance:
    world = mesh-in-prototype-root x instance transform (prototype root's own transform
    included, usd-core's default) x the instancer's local-to-world (Gf row-vector order)."""
    instancer = UsdGeom.PointInstancer(prim)
    transforms = instancer.ComputeInstanceTransformsAtTime(time, time)
    proto_indices = np.array(instancer.GetProtoIndicesAttr().Get(time))
    instancer_to_world = instancer.ComputeLocalToWorldTransform(time)
    stage = prim.GetStage()
    out = []
    for k, root_path in enumerate(instancer.GetPrototypesRel().GetTargets()):
        root = stage.GetPrimAtPath(root_path)
        root_to_world = UsdGeom.Xformable(root).ComputeLocalToWorldTransform(time)
        for mesh_prim in Usd.PrimRange(root):
            if not mesh_prim.IsA(UsdGeom.Mesh):
                continue
            mesh_to_root = UsdGeom.Xformable(mesh_prim).ComputeLocalToWorldTransform(time) \
                * root_to_world.GetInverse()
            to_worlds = [_matrix(mesh_to_root * transforms[int(i)] * instancer_to_world)
                         for i in np.flatnonzero(proto_indices == k)]
            if to_worlds:
                out.append(_mesh_dict(mesh_prim, time, to_worlds))
    return out


def native_scene(path: Path, width: int, max_depth: int,
                 integrator: str = "path") -> tuple[dict, int, int]:
    """``path`` as a Mitsuba scene dict (see the module doc), and its (width, height);
    integrator: Mitsuba's ``path``, or ``volpath`` where shadow rays must pass through
    partially opaque surfaces (``path``'s visibility test stops at any surface)."""
    stage = Usd.Stage.Open(str(path))
    time = Usd.TimeCode.Default()
    scene = {"type": "scene",
             "integrator": {"type": "moment",
                            "nested": {"type": integrator, "max_depth": max_depth,
                                       "rr_depth": 5}}}
    it = iter(Usd.PrimRange(stage.GetPseudoRoot()))
    for prim in it:
        if prim.IsPseudoRoot():
            continue
        if UsdGeom.Imageable(prim).ComputeVisibility(time) != UsdGeom.Tokens.inherited:
            it.PruneChildren()
            continue
        if prim.IsA(UsdGeom.PointInstancer):
            it.PruneChildren()      # prototypes are drawn only through their instances
            for mesh in _instanced_meshes(prim, time):
                scene[f"instanced_{len(scene)}"] = mesh
        elif prim.IsA(UsdGeom.Mesh):
            scene[f"mesh_{len(scene)}"] = _mesh_dict(prim, time)
        elif prim.HasAPI(UsdLux.LightAPI):
            scene[f"light_{len(scene)}"] = _light_dict(prim, time)
        else:
            assert not prim.IsA(UsdGeom.Gprim), \
                f"the oracle does not read {prim.GetTypeName()} ({prim.GetPath()})"
    scene["sensor"], w, h = _sensor_dict(stage, width, time)
    return scene, w, h


# --------------------------------------------------------------------------------------------
# The test
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("stage_name, width, seed", EXAMPLES[:COUNT],
                         ids=[f"{s}-{w}px-seed{k}" for s, w, k in EXAMPLES[:COUNT]])
def test_reference_beauty_matches_mitsuba_reading_the_stage_itself(stage_name, width, seed,
                                                                  tmp_path, monkeypatch):
    monkeypatch.setenv("GIPIPE_CACHE", str(tmp_path / "cache"))
    check_against_native(STAGES / f"{stage_name}.usda", stage_name, width, seed, tmp_path)


def check_against_native(path: Path, stage_name: str, width: int, seed: int, tmp_path,
                         integrator: str = "path") -> None:
    """gipipe's reference beauty of ``path`` against the native render (module doc) by
    Mitsuba's ``integrator``."""
    from gipipe.backends.mitsuba.translate import set_variant

    set_variant("llvm_ad_rgb")
    bounces = get_backend("reference").Settings().bounces
    native, w, h = native_scene(path, width, max_depth=bounces + 2, integrator=integrator)
    scene = load_stage(path, resolution=(w, h))
    assert "indirect" in scene.effects.aovs, "the native path tracer renders every bounce"
    result = render_scene(scene, "reference", spp=GIPIPE_SPP, seed=seed, cache_dir="off")
    assert result.metadata["non_finite"]["beauty"] == 0
    beauty = result.aovs["beauty"].data.astype(np.float64) @ SRGB_TO_XYZ.T
    img = np.array(mi.render(mi.load_dict(native), spp=NATIVE_SPP, seed=1000 + seed), np.float64)
    m1, m2 = img[..., 3:6], img[..., 6:9]     # moment: the nested image's moments, in XYZ
    per_sample = np.maximum(m2 - m1 * m1, 0.0) * NATIVE_SPP / (NATIVE_SPP - 1)
    # Each image's own variance of its mean: the native one from its moments; gipipe's from its
    # per-pixel variance layer (RGB), taken to XYZ as if the three channels were fully
    # correlated (one path carries all three): sd_X = sum_j M_Xj sd_j, an upper bound. Using
    # the native variance for both misses the fireflies of small lights in gipipe's samples
    # (hallway: 2x brighter pixels at z 10 with a native variance that saw none there).
    own_sd = np.sqrt(np.maximum(result.aovs["beauty"].variance.astype(np.float64), 0.0))
    test_var = np.square(own_sd @ SRGB_TO_XYZ.T)
    judge(f"{stage_name} {w}x{h}", beauty, test_var, m1, per_sample / NATIVE_SPP, tmp_path)


def judge(label: str, ours, ours_var, native, native_var, tmp_path) -> None:
    """Mitsuba's image test (module doc) of gipipe's XYZ image ``ours`` against ``native``,
    each (h, w, 3) with the variance of its mean; fails with an evidence EXR."""
    gate = mitsuba_gate(ours, native, ours_var, native_var)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(ours_var + native_var > 0,
                     np.abs(ours - native) / np.sqrt(ours_var + native_var),
                     np.where(np.abs(ours - native) <= 1e-6, 0.0, np.inf))
    print(f"{label}: worst |z| {z.max():.3f}; {gate.detail}")
    n = ours.shape[0] * ours.shape[1]
    stderr = np.sqrt((ours_var + native_var).sum(axis=(0, 1))) / n
    mean_diff = np.abs(ours.mean(axis=(0, 1)) - native.mean(axis=(0, 1)))
    if not gate.passed or np.any(mean_diff > 3 * stderr):
        from gipipe.io.exr import write_layers

        evidence = write_layers(tmp_path / f"{label.split()[0]}_oracle.exr",
                                {"gipipe": ours, "mitsuba": native, "z": np.minimum(z, 1e3)})
        pytest.fail(f"{label}: {gate.detail}; image mean off by {mean_diff} "
                    f"(3 SE = {3 * stderr}); XYZ images and z map: {evidence}")


def partial_glass_stage(path: Path) -> Path:
    """A floor (albedo 0.5) under a tilted sun and a dim dome, and 0.6 above it a 3 x 3 card
    (albedo 0.8) whose opacity is its RGBA texture's alpha with opacityThreshold 0: alpha
    rises along s from 0.1 to 1 (four texels, bilinear), so the camera (z = 6) sees the card
    over its own partly lit shadow."""
    import OpenImageIO as oiio
    from pxr import Sdf

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    camera = UsdGeom.Camera.Define(stage, "/World/Camera")
    camera.CreateFocalLengthAttr(30.0)
    camera.CreateHorizontalApertureAttr(36.0)
    camera.CreateVerticalApertureAttr(36.0)
    camera.CreateClippingRangeAttr(Gf.Vec2f(0.1, 100.0))
    camera.AddTranslateOp().Set(Gf.Vec3d(0, 0, 6))
    settings = UsdRender.Settings.Define(stage, "/World/Render/Settings")
    settings.CreateCameraRel().SetTargets([camera.GetPath()])
    settings.CreateResolutionAttr(Gf.Vec2i(24, 24))
    stage.SetMetadata("renderSettingsPrimPath", "/World/Render/Settings")
    pixels = np.ones((2, 4, 4), np.float32)
    pixels[..., 3] = (0.1, 0.4, 0.7, 1.0)
    out = oiio.ImageOutput.create(str(path.parent / "glass.exr"))
    spec = oiio.ImageSpec(4, 2, 4, "float")
    assert out.open(str(path.parent / "glass.exr"), spec) and out.write_image(pixels)
    out.close()
    for name, half, z, albedo in (("Floor", 3.0, 0.0, 0.5), ("Glass", 1.5, 0.6, 0.8)):
        material = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
        shader = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/Surface")
        shader.CreateIdAttr("UsdPreviewSurface")
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(albedo))
        shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
        material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        mesh = UsdGeom.Mesh.Define(stage, f"/World/{name}")
        mesh.CreatePointsAttr([Gf.Vec3f(-half, -half, z), Gf.Vec3f(half, -half, z),
                               Gf.Vec3f(half, half, z), Gf.Vec3f(-half, half, z)])
        mesh.CreateFaceVertexCountsAttr([4])
        mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
        if name != "Glass":
            continue
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
            [Gf.Vec2f(0, 0), Gf.Vec2f(1, 0), Gf.Vec2f(1, 1), Gf.Vec2f(0, 1)])
        reader = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/St")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        texture = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/Alpha")
        texture.CreateIdAttr("UsdUVTexture")
        texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set("./glass.exr")
        texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
            reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
        shader.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(
            texture.CreateOutput("a", Sdf.ValueTypeNames.Float))
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateAngleAttr(0.0)
    sun.CreateIntensityAttr(3.0)
    sun.AddRotateYOp().Set(25.0)
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateIntensityAttr(0.3)
    stage.Save()
    return path


@pytest.mark.parametrize("width, seed", [(24, 21)])
def test_reference_partial_opacity_matches_mitsuba_mask(width, seed, tmp_path, monkeypatch):
    """Partial opacity (a texture's alpha, opacityThreshold 0) in gipipe's reference, whose
    rays stop with probability opacity, against Mitsuba's own ``mask`` BSDF rendered by its
    ``volpath`` (shadow rays through null surfaces, weighted by their transmission). Drawn
    opaque, as before, 87.5% of pixel channels were consistent and the image mean 0.05 off
    (3 SE: 0.004)."""
    monkeypatch.setenv("GIPIPE_CACHE", str(tmp_path / "cache"))
    check_against_native(partial_glass_stage(tmp_path / "glass.usda"), "partial_glass", width,
                         seed, tmp_path, integrator="volpath")


# --------------------------------------------------------------------------------------------
# Normal-mapped materials, on stages generated here
# --------------------------------------------------------------------------------------------

# (seed, width): the first DEFAULT_NORMAL_MAP_EXAMPLES run in make test.
NORMAL_MAP_EXAMPLES = [(21, 24), (22, 24), (23, 48), (24, 48), (25, 64), (26, 64)]
DEFAULT_NORMAL_MAP_EXAMPLES = 2
MAX_MAP_TILT = 40.0        # degrees: mapped normals tilt at most this far from the mesh normal
MAX_VIEW_TILT = 10.0       # degrees: the camera's axis off the floor's normal; with the 19.8
                           # degree half field of view no mapped normal turns from the camera


def normal_mapped_stage(path: Path, seed: int, width: int, view_tilt=(0.0, MAX_VIEW_TILT),
                        lamp: bool = True) -> Path:
    """A floor of 2 x 2 quads (st repeating the map 1 or 2 times, turned a random angle about
    its normal and shifted) with a random sinusoidal tangent-space normal map (an 8-bit PNG
    written with OpenImageIO, scale 2, bias -1), a sun within 40 degrees of the normal (on the
    camera's side) and (with
    ``lamp``) a sphere light beside the view, seen from a random azimuth ``view_tilt`` (range,
    degrees) off the floor's normal."""
    import OpenImageIO as oiio
    from pxr import Sdf

    rng = np.random.default_rng(seed)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    texels = 32
    centres = (np.arange(texels) + 0.5) / texels
    s, t = np.meshgrid(centres, 1.0 - centres)
    a, b = np.tan(np.radians(MAX_MAP_TILT)) * rng.uniform(0.6, 1.0, 2) / np.sqrt(2)
    f, g = rng.integers(1, 3, 2)
    phase = rng.uniform(0, 1, 2)
    n = np.stack([a * np.sin(2 * np.pi * (f * s + phase[0])),
                  b * np.sin(2 * np.pi * (g * t + phase[1])), np.ones_like(s)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    png = path.parent / f"normal_{seed}.png"
    out = oiio.ImageOutput.create(str(png))
    assert out.open(str(png), oiio.ImageSpec(texels, texels, 3, "uint8"))
    assert out.write_image(np.round((n + 1) * 127.5).astype(np.uint8))
    out.close()

    material = UsdShade.Material.Define(stage, "/World/Looks/Mapped")
    surface = UsdShade.Shader.Define(stage, "/World/Looks/Mapped/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(
        Gf.Vec3f(*rng.uniform(0.3, 0.8, 3).tolist()))
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    reader = UsdShade.Shader.Define(stage, "/World/Looks/Mapped/St")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    texture = UsdShade.Shader.Define(stage, "/World/Looks/Mapped/Normal")
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(f"./{png.name}")
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
    texture.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(2, 2, 2, 1))
    texture.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(-1, -1, -1, 0))
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
    for wrap in ("wrapS", "wrapT"):
        texture.CreateInput(wrap, Sdf.ValueTypeNames.Token).Set("repeat")
    surface.CreateInput("normal", Sdf.ValueTypeNames.Normal3f).ConnectToSource(
        texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))

    floor = UsdGeom.Mesh.Define(stage, "/World/Floor")
    xs = np.linspace(-4.0, 4.0, 3)
    floor.CreatePointsAttr([Gf.Vec3f(float(x), float(y), 0.0) for y in xs for x in xs])
    floor.CreateFaceVertexCountsAttr([4] * 4)
    floor.CreateFaceVertexIndicesAttr([r * 3 + c + k for r in range(2) for c in range(2)
                                       for k in (0, 1, 4, 3)])
    floor.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    repeat = float(rng.integers(1, 3))
    UsdGeom.PrimvarsAPI(floor).CreatePrimvar(
        "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
        [Gf.Vec2f(float(u), float(v)) for v in np.linspace(0, repeat, 3)
         for u in np.linspace(0, repeat, 3)])
    floor.AddTranslateOp().Set(Gf.Vec3d(*rng.uniform(-0.5, 0.5, 2).tolist(), 0.0))
    floor.AddRotateZOp().Set(float(rng.uniform(0, 360)))
    UsdShade.MaterialBindingAPI.Apply(floor.GetPrim()).Bind(material)

    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateAngleAttr(0.0)
    sun.CreateIntensityAttr(float(rng.uniform(1.0, 3.0)))
    # The sun on the camera's side (azimuth within 60 degrees): mapped normals that turn from
    # the camera then turn from the sun too, and mirroring them (Mitsuba's flip) brightens.
    view_azimuth = float(rng.uniform(0, 360))
    sun.AddRotateZOp().Set(view_azimuth + float(rng.uniform(-60, 60)))
    sun.AddRotateXOp().Set(float(rng.uniform(0, 40)))
    lamp_intensity, lamp_y = rng.uniform(5.0, 20.0), rng.uniform(-1, 1)
    if lamp:
        sphere = UsdLux.SphereLight.Define(stage, "/World/Lamp")
        sphere.CreateRadiusAttr(0.3)
        sphere.CreateIntensityAttr(float(lamp_intensity))
        sphere.AddTranslateOp().Set(Gf.Vec3d(3.5, float(lamp_y), 2.0))

    camera = UsdGeom.Camera.Define(stage, "/World/Camera")
    camera.CreateFocalLengthAttr(50.0)
    camera.CreateHorizontalApertureAttr(36.0)
    camera.CreateVerticalApertureAttr(36.0)
    camera.CreateClippingRangeAttr(Gf.Vec2f(0.1, 100.0))
    camera.AddRotateZOp().Set(view_azimuth)
    camera.AddRotateXOp().Set(float(rng.uniform(*view_tilt)))
    camera.AddTranslateOp().Set(Gf.Vec3d(0, 0, 8))
    settings = UsdRender.Settings.Define(stage, "/World/Render/Settings")
    settings.CreateCameraRel().SetTargets([camera.GetPath()])
    settings.CreateResolutionAttr(Gf.Vec2i(width, width))
    stage.SetMetadata("renderSettingsPrimPath", "/World/Render/Settings")
    stage.Save()
    return path


NORMAL_MAP_COUNT = int(os.environ.get("GIPIPE_ORACLE_EXAMPLES", DEFAULT_NORMAL_MAP_EXAMPLES))


@pytest.mark.parametrize("seed, width", NORMAL_MAP_EXAMPLES[:NORMAL_MAP_COUNT],
                         ids=[f"normalmap-{w}px-seed{k}" for k, w in
                              NORMAL_MAP_EXAMPLES[:NORMAL_MAP_COUNT]])
def test_reference_normal_map_matches_mitsuba_reading_the_stage_itself(seed, width, tmp_path,
                                                                      monkeypatch):
    """Direct light on a generated normal-mapped floor: gipipe's translation (the map's
    decoding, scale and bias, its v flip, the tangent frame, the texture's wrap) against
    Mitsuba's own normalmap reading the PNG, by the image test of the module doc."""
    from gipipe.backends.mitsuba.translate import set_variant
    from gipipe.scene.effects import EffectPlan

    monkeypatch.setenv("GIPIPE_CACHE", str(tmp_path / "cache"))
    set_variant("llvm_ad_rgb")
    path = normal_mapped_stage(tmp_path / f"normal_mapped_{seed}.usda", seed, width)
    native, w, h = native_scene(path, width, max_depth=2)    # emission + direct
    scene = load_stage(path, resolution=(w, h))
    scene.effects = EffectPlan(frozenset({"direct"}), "authored")
    result = render_scene(scene, "reference", spp=GIPIPE_SPP, seed=seed, cache_dir="off")
    assert result.metadata["non_finite"]["direct"] == 0
    direct = result.aovs["direct"].data.astype(np.float64) @ SRGB_TO_XYZ.T
    own_sd = np.sqrt(np.maximum(result.aovs["direct"].variance.astype(np.float64), 0.0))
    img = np.array(mi.render(mi.load_dict(native), spp=NATIVE_SPP, seed=1000 + seed), np.float64)
    m1, m2 = img[..., 3:6], img[..., 6:9]
    per_sample = np.maximum(m2 - m1 * m1, 0.0) * NATIVE_SPP / (NATIVE_SPP - 1)
    assert direct.mean() > 0.05 * np.abs(direct).max(), "the floor must be lit in view"
    judge(f"normal_mapped_{seed} {w}x{h}", direct, np.square(own_sd @ SRGB_TO_XYZ.T), m1,
          per_sample / NATIVE_SPP, tmp_path)


# Where mapped normals turn away from the camera Mitsuba's own normalmap is no oracle: with its
# flip of such normals (the default) it shades them mirrored, without it black; either way the
# light depends on the view. These views are judged against a numpy integration instead.
GRAZING_EXAMPLES = [(31, 32), (32, 32), (33, 48), (34, 48), (35, 64), (36, 64)]
GRAZING_VIEW = (55.0, 70.0)     # degrees off the floor's normal: mapped normals face away
# |gipipe / truth - 1| over the image, and per pixel for 99 % of the floor's pixels. With a
# sun and camera rays through pixel centres the reference's direct light has no Monte Carlo
# spread; what is left is float32 filtering of the map (the image ratio measured 1.00000 on
# all six examples, every pixel channel within 2 %; the old reference failed all six).
GRAZING_TOLERANCE, GRAZING_PIXEL_TOLERANCE = 0.003, 0.02


def lambert_direct_truth(path: Path, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(direct radiance (h, w, 3) at each pixel centre, mask of pixels whose centre ray meets
    the mesh away from its outline) of a stage of `normal_mapped_stage` without the lamp:
    albedo / pi * E_sun * max(n_mapped . l, 0) where the sun is above the surface, read with
    usd-core and OpenImageIO alone (the map bilinear with texel centres at (i + 0.5) / n,
    repeat-wrapped; tangent dp/du made orthogonal to the normal, bitangent n x tangent)."""
    import OpenImageIO as oiio

    stage = Usd.Stage.Open(str(path))
    time = Usd.TimeCode.Default()
    prim = stage.GetPrimAtPath("/World/Floor")
    mesh = UsdGeom.Mesh(prim)
    to_world = _matrix(mesh.ComputeLocalToWorldTransform(time))
    local = np.array(mesh.GetPointsAttr().Get(time), np.float64)
    points = local @ to_world[:3, :3].T + to_world[:3, 3]
    st = np.array(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").Get(time), np.float64)
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get(time))
    indices = np.array(mesh.GetFaceVertexIndicesAttr().Get(time))
    fan, start = [], 0
    for count in counts:
        face = indices[start:start + count]
        fan += [(face[0], face[i], face[i + 1]) for i in range(1, count - 1)]
        start += count
    image = oiio.ImageInput.open(_normal_map(prim))
    texels = image.read_image("uint8").astype(np.float64) / 255.0 * 2.0 - 1.0
    image.close()
    albedo = np.array(_surface_inputs(prim)[0], np.float64)
    sun = stage.GetPrimAtPath("/World/Sun")
    sun_to_world = _matrix(UsdGeom.Xformable(sun).ComputeLocalToWorldTransform(time))
    to_sun = sun_to_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    to_sun /= np.linalg.norm(to_sun)
    irradiance = _scaled_emission(sun, time)

    camera = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera")).GetCamera(time)
    c2w = _matrix(camera.transform)
    centres = (np.arange(width) + 0.5) / width
    px, py = np.meshgrid(centres, centres)
    rays = np.stack([(px - 0.5) * camera.horizontalAperture,
                     (0.5 - py) * camera.verticalAperture,
                     -np.full_like(px, camera.focalLength)], -1) @ c2w[:3, :3].T
    eye = c2w[:3, 3]
    radiance = np.zeros((width, width, 3))
    inside = np.zeros((width, width), bool)
    rows, cols = texels.shape[:2]
    for a, b, c in fan:                          # Moeller-Trumbore against each triangle
        e1, e2 = points[b] - points[a], points[c] - points[a]
        p = np.cross(rays, e2)
        det = p @ e1
        q = np.cross(eye - points[a], e1)
        u = ((eye - points[a]) * p).sum(-1) / det
        v = (rays * q).sum(-1) / det
        hit = (u > 1e-4) & (v > 1e-4) & (u + v < 1 - 1e-4) & ((q @ e2) / det > 0)
        uv = (1 - u - v)[..., None] * st[a] + u[..., None] * st[b] + v[..., None] * st[c]
        x = uv[..., 0] * cols - 0.5
        y = (1.0 - uv[..., 1]) * rows - 0.5
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = (x - x0)[..., None], (y - y0)[..., None]
        at = lambda r, k: texels[r % rows, k % cols]   # noqa: E731
        n_t = ((1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x0 + 1))
               + fy * ((1 - fx) * at(y0 + 1, x0) + fx * at(y0 + 1, x0 + 1)))
        n_t /= np.linalg.norm(n_t, axis=-1, keepdims=True)
        normal = np.cross(e1, e2)
        normal /= np.linalg.norm(normal)
        # dp/du of the triangle (u = s): solve [e1 e2] = dp/d(s, t) [dst1 dst2].
        dst = np.array([st[b] - st[a], st[c] - st[a]]).T
        dp_du = np.array([e1, e2]).T @ np.linalg.inv(dst)[:, 0]
        tangent = dp_du - normal * (normal @ dp_du)
        tangent /= np.linalg.norm(tangent)
        bitangent = np.cross(normal, tangent)
        mapped = n_t[..., :1] * tangent + n_t[..., 1:2] * bitangent + n_t[..., 2:] * normal
        lit = max(normal @ to_sun, 0.0) > 0
        value = albedo / np.pi * irradiance * np.maximum(mapped @ to_sun, 0.0)[..., None] * lit
        radiance[hit] = value[hit]
        inside |= hit
    return radiance, inside


@pytest.mark.parametrize("seed, width", GRAZING_EXAMPLES[:NORMAL_MAP_COUNT],
                         ids=[f"grazing-{w}px-seed{k}" for k, w in
                              GRAZING_EXAMPLES[:NORMAL_MAP_COUNT]])
def test_reference_normal_map_seen_at_grazing_matches_the_lambert_integral(seed, width,
                                                                         tmp_path, monkeypatch):
    """The generated normal-mapped floor under the sun alone, seen 55-70 degrees off its normal
    (mapped normals turn away from the camera): gipipe's direct light is the numpy integral of
    Lambert with the mapped normal within GRAZING_TOLERANCE (Mitsuba's normalmap, which gipipe
    used before, read 1.1-1.5 x here)."""
    from gipipe.backends.mitsuba.translate import set_variant
    from gipipe.scene.effects import EffectPlan

    monkeypatch.setenv("GIPIPE_CACHE", str(tmp_path / "cache"))
    set_variant("llvm_ad_rgb")
    path = normal_mapped_stage(tmp_path / f"grazing_{seed}.usda", seed, width,
                               view_tilt=GRAZING_VIEW, lamp=False)
    truth, inside = lambert_direct_truth(path, width)
    scene = load_stage(path, resolution=(width, width))
    scene.effects = EffectPlan(frozenset({"direct"}), "authored")
    result = render_scene(scene, "reference", spp=2, seed=seed, cache_dir="off",
                          pixel_sampling="centre")
    direct = result.aovs["direct"].data.astype(np.float64)
    ratio = direct[inside].sum() / truth[inside].sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.abs(direct[inside] / truth[inside] - 1.0)
    close = np.mean((off <= GRAZING_PIXEL_TOLERANCE) | (np.abs(direct[inside] - truth[inside])
                                                         <= 1e-3 * truth.max()))
    print(f"grazing_{seed} {width}px: gipipe / truth {ratio:.5f} over {inside.sum()} pixels, "
          f"{close:.2%} of pixel channels within {GRAZING_PIXEL_TOLERANCE:.0%}")
    if abs(ratio - 1.0) > GRAZING_TOLERANCE or close < 0.99:
        from gipipe.io.exr import write_layers

        evidence = write_layers(tmp_path / f"grazing_{seed}_oracle.exr",
                                {"gipipe": direct, "truth": truth})
        pytest.fail(f"grazing_{seed}: gipipe / truth {ratio:.5f}, {close:.2%} of pixel "
                    f"channels within {GRAZING_PIXEL_TOLERANCE:.0%}; images: {evidence}")
