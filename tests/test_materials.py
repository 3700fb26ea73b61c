"""Materials on real meshes, in every backend: per-face materials (GeomSubsets), primvar readers,
texture alpha, texture-driven emission, opacity cutouts, normal maps.

Stages are authored here with usd-core, textures written with OpenImageIO into ``tmp_path``.
Backends come from the registry (those that produce the effect a test checks), so a backend
registered tomorrow is covered too. Monte Carlo backends run at small sample counts; each test
states its tolerance.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

import gipipe  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit loads)
from gipipe.backends.registry import available_backends, get_backend
from gipipe.scene.effects import EffectPlan
from gipipe.errors import BackendUnavailable, StageError
from gipipe.render import render_scene
from gipipe.scene import load_stage
from conftest import registered_backends

RED, GREEN = (0.8, 0.1, 0.1), (0.1, 0.7, 0.2)
# Backends' sample settings for these tiny views (Monte Carlo ones only take them).
SAMPLES = {"reference": {"spp": 32},
           "bake": {"ao_samples": 64, "light_samples": 16, "indirect_samples": 16}}


def new_stage(path: Path) -> Usd.Stage:
    """A Y-up, metre stage with /World and the conftest camera (z = 10, looking down -Z; its
    view spans [-3.6, 3.6]^2 at z = 0)."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    camera = UsdGeom.Camera.Define(stage, "/World/Camera")
    camera.CreateFocalLengthAttr(50.0)
    camera.CreateHorizontalApertureAttr(36.0)
    camera.CreateVerticalApertureAttr(36.0)
    camera.CreateClippingRangeAttr(Gf.Vec2f(0.1, 100.0))
    camera.AddTranslateOp().Set(Gf.Vec3d(0, 0, 10))
    return stage


def sun(stage, irradiance: float = np.pi) -> None:
    """A DistantLight straight down -Z with angle 0: irradiance ``irradiance`` on z = 0 planes,
    so a Lambertian surface's direct radiance is albedo * irradiance / pi."""
    light = UsdLux.DistantLight.Define(stage, "/World/Sun")
    light.CreateAngleAttr(0.0)
    light.CreateIntensityAttr(float(irradiance))


def preview_material(stage, name: str, diffuse=(0.18, 0.18, 0.18), emission=None):
    """A UsdPreviewSurface material; returns (material, surface shader)."""
    material = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
    shader = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    if diffuse is not None:
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*diffuse))
    if emission is not None:
        shader.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*emission))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material, shader


def grid_mesh(stage, path: str, columns: int, rows: int, half=(3.6, 3.6), z: float = 0.0):
    """A columns x rows grid of quads covering [-half x, half x] x [-half y, half y] at height
    z, facing +Z, with per-vertex st in [0, 1]^2. Face f is column f % columns, row
    f // columns (row 0 at -y)."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    xs = np.linspace(-half[0], half[0], columns + 1)
    ys = np.linspace(-half[1], half[1], rows + 1)
    points = [Gf.Vec3f(float(x), float(y), z) for y in ys for x in xs]
    indices = []
    for r in range(rows):
        for c in range(columns):
            a = r * (columns + 1) + c
            indices += [a, a + 1, a + columns + 2, a + columns + 1]
    mesh.CreatePointsAttr(points)
    mesh.CreateFaceVertexCountsAttr([4] * (columns * rows))
    mesh.CreateFaceVertexIndicesAttr(indices)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                 UsdGeom.Tokens.vertex)
    st.Set([Gf.Vec2f(float(u), float(v)) for v in np.linspace(0, 1, rows + 1)
            for u in np.linspace(0, 1, columns + 1)])
    return mesh


def bind(prim_or_schema, material) -> None:
    prim = prim_or_schema.GetPrim() if hasattr(prim_or_schema, "GetPrim") else prim_or_schema
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)


def backends_producing(effect: str):
    """Names of registered backends that produce ``effect``, skipping ones unavailable here."""
    names = []
    for name in sorted(available_backends()):
        backend = get_backend(name)
        if effect in backend.effects:
            names.append(name)
    return names


def render(scene, name: str, effects: set[str]):
    backend = get_backend(name)
    try:
        backend.check_available()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))
    scene.effects = EffectPlan(frozenset(effects), "authored")
    return render_scene(scene, name, "default", **SAMPLES.get(name, {}))


# --------------------------------------------------------------------------------------------
# Per-face materials (GeomSubset, family materialBind)
# --------------------------------------------------------------------------------------------

def two_subset_stage(path: Path) -> Path:
    """One mesh of 2 x 1 quads filling the view: a materialBind GeomSubset binds red to the left
    face, another green to the right; the mesh itself is bound to grey. Lit by the sun."""
    stage = new_stage(path)
    red, _ = preview_material(stage, "Red", RED)
    green, _ = preview_material(stage, "Green", GREEN)
    grey, _ = preview_material(stage, "Grey")
    mesh = grid_mesh(stage, "/World/Panel", 2, 1)
    bind(mesh, grey)
    binding = UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    for name, faces, material in (("left", [0], red), ("right", [1], green)):
        subset = binding.CreateMaterialBindSubset(name, faces, UsdGeom.Tokens.face)
        bind(subset, material)
    sun(stage)
    stage.Save()
    return path


def test_geom_subsets_give_each_face_its_material(tmp_path):
    scene = load_stage(two_subset_stage(tmp_path / "subsets.usda"))
    paths = {m.path: scene.materials[m.material].path for m in scene.meshes}
    assert paths == {"/World/Panel/left": "/World/Looks/Red",
                     "/World/Panel/right": "/World/Looks/Green"}
    tri = scene.triangles()
    centre_x = tri.positions.reshape(-1, 3, 3)[:, :, 0].mean(axis=1)
    colours = np.array([scene.materials[m].diffuse for m in tri.material])
    np.testing.assert_allclose(colours[centre_x < 0], np.broadcast_to(RED, (2, 3)), rtol=1e-6)
    np.testing.assert_allclose(colours[centre_x > 0], np.broadcast_to(GREEN, (2, 3)), rtol=1e-6)


def test_geom_subset_face_outside_the_mesh_is_refused(tmp_path):
    path = two_subset_stage(tmp_path / "subsets.usda")
    stage = Usd.Stage.Open(str(path))
    UsdGeom.Subset(stage.GetPrimAtPath("/World/Panel/right")).GetIndicesAttr().Set([7])
    stage.Save()
    with pytest.raises(StageError, match=r"/World/Panel/right.*face index 7"):
        load_stage(path)


@pytest.mark.parametrize("name", backends_producing("direct"))
def test_every_backend_shades_each_subset_with_its_material(tmp_path, name):
    """Direct radiance under a sun of irradiance pi is the albedo: the left half of the view is
    red, the right half green, within 5% of each half's mean (2-pixel margin at the seam)."""
    scene = load_stage(two_subset_stage(tmp_path / "subsets.usda"), resolution=(16, 16))
    direct = render(scene, name, {"direct"}).aovs["direct"].data
    left, right = direct[:, :7].reshape(-1, 3).mean(0), direct[:, 9:].reshape(-1, 3).mean(0)
    print(f"{name}: left {left.round(4)} right {right.round(4)}")
    np.testing.assert_allclose(left, RED, rtol=0.05)
    np.testing.assert_allclose(right, GREEN, rtol=0.05)


# --------------------------------------------------------------------------------------------
# UsdPrimvarReader inputs
# --------------------------------------------------------------------------------------------

LIME = (0.45, 0.8, 0.1)


def primvar_reader_stage(path: Path) -> Path:
    """Two quads bound to one material whose diffuseColor reads primvars:displayColor: the left
    one has a constant lime displayColor, the right one none (the reader's fallback, blue), and
    roughness reads a float primvar "rough" varying per vertex on the left one."""
    stage = new_stage(path)
    material, surface = preview_material(stage, "ByPrimvar", diffuse=None)
    for name, kind, varname, fallback in (
            ("diffuseColor", Sdf.ValueTypeNames.Float3, "displayColor", Gf.Vec3f(0.1, 0.2, 0.9)),
            ("roughness", Sdf.ValueTypeNames.Float, "rough", 0.9)):
        reader = UsdShade.Shader.Define(stage, f"/World/Looks/ByPrimvar/{name}Reader")
        reader.CreateIdAttr("UsdPrimvarReader_float3" if kind == Sdf.ValueTypeNames.Float3
                            else "UsdPrimvarReader_float")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set(varname)
        reader.CreateInput("fallback", kind).Set(fallback)
        output = reader.CreateOutput("result", kind)
        surface.CreateInput(name, Sdf.ValueTypeNames.Color3f if name == "diffuseColor"
                            else Sdf.ValueTypeNames.Float).ConnectToSource(output)
    left = grid_mesh(stage, "/World/Left", 1, 1, half=(1.8, 3.6))
    left.AddTranslateOp().Set(Gf.Vec3d(-1.8, 0, 0))
    left.CreateDisplayColorAttr([Gf.Vec3f(*LIME)])
    UsdGeom.PrimvarsAPI(left).CreatePrimvar("rough", Sdf.ValueTypeNames.FloatArray,
                                            UsdGeom.Tokens.vertex).Set([0.2, 0.4, 0.6, 0.8])
    right = grid_mesh(stage, "/World/Right", 1, 1, half=(1.8, 3.6))
    right.AddTranslateOp().Set(Gf.Vec3d(1.8, 0, 0))
    for mesh in (left, right):
        bind(mesh, material)
    sun(stage)
    stage.Save()
    return path


def test_primvar_readers_feed_every_input_per_mesh(tmp_path):
    scene = load_stage(primvar_reader_stage(tmp_path / "primvars.usda"))
    by_mesh = {m.path: scene.materials[m.material] for m in scene.meshes}
    np.testing.assert_allclose(by_mesh["/World/Left"].diffuse, LIME, rtol=1e-6)
    assert by_mesh["/World/Left"].roughness == pytest.approx(0.5)      # the average
    np.testing.assert_allclose(by_mesh["/World/Right"].diffuse, (0.1, 0.2, 0.9), rtol=1e-6)
    assert by_mesh["/World/Right"].roughness == pytest.approx(0.9)     # the fallback
    assert any("/World/Left: varying primvars:rough averaged" in w for w in scene.warnings)


@pytest.mark.parametrize("name", backends_producing("direct"))
def test_every_backend_shades_the_primvar_colour(tmp_path, name):
    """Direct radiance = albedo under the sun: lime on the left half, the fallback blue on the
    right, within 5% of each half's mean."""
    scene = load_stage(primvar_reader_stage(tmp_path / "primvars.usda"), resolution=(16, 16))
    direct = render(scene, name, {"direct"}).aovs["direct"].data
    left, right = direct[:, :7].reshape(-1, 3).mean(0), direct[:, 9:].reshape(-1, 3).mean(0)
    print(f"{name}: left {left.round(4)} right {right.round(4)}")
    np.testing.assert_allclose(left, LIME, rtol=0.05)
    np.testing.assert_allclose(right, (0.1, 0.2, 0.9), rtol=0.05)


def external_real() -> Path:
    from conftest import external_root

    root = external_root()
    if root is None or not (root / "real").is_dir():
        pytest.skip("no external real/ assets: set GIPIPE_EXTERNAL_SCENES or put them in "
                    "../shared/external")
    return root / "real"


def test_external_teapot_ceramic_reads_its_display_colour():
    """The Teapot's Ceramic material takes diffuseColor from primvars:displayColor."""
    scene = load_stage(external_real() / "Teapot" / "Teapot.usd", require_camera=False)
    colours = [scene.materials[m.material].diffuse for m in scene.meshes]
    print("teapot diffuse colours:", [c.round(3).tolist() for c in colours])
    assert all(not np.allclose(c, 0.18) for c in colours)


# --------------------------------------------------------------------------------------------
# Texture-driven emission
# --------------------------------------------------------------------------------------------

def write_image(path: Path, pixels: np.ndarray, fmt: str = "float") -> Path:
    """Write ``pixels`` (h, w, c) with OpenImageIO, colour unassociated (as stored)."""
    import OpenImageIO as oiio

    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(w, h, c, fmt)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    assert out.open(str(path), spec)
    assert out.write_image(np.ascontiguousarray(pixels))
    out.close()
    return path


def texture_shader(stage, material_path: str, name: str, file: str, output: str = "rgb",
                   kind=Sdf.ValueTypeNames.Float3):
    """A UsdUVTexture reading ``file`` through primvars:st; returns its ``output``."""
    reader = UsdShade.Shader.Define(stage, f"{material_path}/{name}St")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    texture = UsdShade.Shader.Define(stage, f"{material_path}/{name}")
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(file)
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
    return texture.CreateOutput(output, kind)


def rect_irradiance_corner(a, b, d):
    """Irradiance / L under a corner of an a x b Lambertian rectangle parallel to the receiver at
    height d (the form factor of a rectangle to a parallel differential area)."""
    A, B = a / d, b / d
    sa, sb = np.sqrt(1 + A * A), np.sqrt(1 + B * B)
    return 0.5 * (A / sa * np.arctan(B / sa) + B / sb * np.arctan(A / sb))


def shared_uv_lamps_stage(path: Path, radiance: float = 2.0) -> Path:
    """A floor (z = 0) under one emitting mesh of two 0.5 x 0.5 quads at height 1, centred at
    x = -1 and x = +1, facing down; both quads have st = [0, 1]^2 (shared uvs) and their
    emissiveColor is a constant texture of ``radiance``."""
    stage = new_stage(path)
    floor_look, _ = preview_material(stage, "Floor", (0.5, 0.5, 0.5))
    lamp_look, surface = preview_material(stage, "Lamp", (0, 0, 0))
    write_image(path.parent / "glow.exr", np.full((4, 4, 3), radiance, np.float32))
    surface.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        texture_shader(stage, "/World/Looks/Lamp", "Glow", "./glow.exr"))
    bind(grid_mesh(stage, "/World/Floor", 1, 1), floor_look)
    lamps = UsdGeom.Mesh.Define(stage, "/World/Lamps")
    points = []
    for cx in (-1.0, 1.0):
        points += [Gf.Vec3f(cx - 0.25, -0.25, 1), Gf.Vec3f(cx - 0.25, 0.25, 1),
                   Gf.Vec3f(cx + 0.25, 0.25, 1), Gf.Vec3f(cx + 0.25, -0.25, 1)]
    lamps.CreatePointsAttr(points)                         # wound to face -Z
    lamps.CreateFaceVertexCountsAttr([4, 4])
    lamps.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 4, 5, 6, 7])
    lamps.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    st = UsdGeom.PrimvarsAPI(lamps).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                  UsdGeom.Tokens.faceVarying)
    st.Set([Gf.Vec2f(0, 0), Gf.Vec2f(0, 1), Gf.Vec2f(1, 1), Gf.Vec2f(1, 0)] * 2)
    bind(lamps, lamp_look)
    stage.Save()
    return path


def test_textured_emission_is_a_light_with_the_texture_mean(tmp_path):
    scene = load_stage(shared_uv_lamps_stage(tmp_path / "lamps.usda"))
    (light,) = [l for l in scene.lights if l.type == "mesh"]
    np.testing.assert_allclose(light.radiance, 2.0, rtol=1e-6)
    assert {"direct", "emission"} <= set(scene.effects.requested)


def test_textured_emitter_with_shared_uvs_lights_from_every_face(tmp_path):
    """Baked direct irradiance under each lamp's centre matches the form factor of a 0.5 x 0.5
    square at height 1 (4 corners of 0.25 x 0.25) times its radiance 2, within 4 standard
    errors per texel and 3 pooled, under both lamps (through the uvs alone, the lamp the uv
    parameterisation does not find got no samples: 0 under it)."""
    from gipipe.backends.mitsuba.bake import BakeSettings, bake_lightmaps
    from gipipe.backends.mitsuba.translate import uv_one_to_one

    scene = load_stage(shared_uv_lamps_stage(tmp_path / "lamps.usda"))
    lamp_uv = scene.triangles().uv.reshape(-1, 3, 2)[scene.triangles().mesh == 1]
    assert not uv_one_to_one(lamp_uv) and uv_one_to_one(lamp_uv[:2])
    lightmaps = bake_lightmaps(scene, BakeSettings(texels_per_unit=16.0, light_samples=128,
                                                   bounces=0), ["irradiance_direct"])
    atlas, lm = lightmaps.atlas, lightmaps.channels["irradiance_direct"]
    p, values = atlas.texel_position[atlas.filled], lm.values[atlas.filled][:, 0]
    se = np.sqrt(lm.variance[atlas.filled][:, 0])
    for cx in (-1.0, 1.0):
        near = (np.abs(p[:, 2]) < 1e-9) & (np.abs(p[:, 0] - cx) < 0.1) & (np.abs(p[:, 1]) < 0.1)
        x, y = p[near, 0] - cx, p[near, 1]
        own = 2.0 * sum(rect_irradiance_corner(0.25 + sx * x, 0.25 + sy * y, 1.0)
                        for sx in (-1, 1) for sy in (-1, 1))
        # The other lamp, 2 units away: the difference of two rectangles' corner factors.
        dx = 2.0 + np.sign(cx) * x
        other = 2.0 * sum(rect_irradiance_corner(dx + 0.25, 0.25 + sy * y, 1.0)
                          - rect_irradiance_corner(dx - 0.25, 0.25 + sy * y, 1.0)
                          for sy in (-1, 1))
        error = values[near] - (own + other)
        print(f"lamp at x={cx}: {near.sum()} texels, mean {values[near].mean():.4f} expected "
              f"{(own + other).mean():.4f}, pooled SE {np.sqrt((se[near] ** 2).sum()) / near.sum():.4f}")
        assert near.sum() >= 4
        assert np.all(np.abs(error) <= 4 * se[near])
        assert abs(error.mean()) <= 3 * np.sqrt((se[near] ** 2).sum()) / near.sum()


# st quadrants (s < 0.5 or not, t < 0.5 or not) of the emitting panels' textures.
PANEL_ALBEDO = {(0, 0): (0.8, 0.2, 0.1), (1, 0): (0.1, 0.7, 0.2), (0, 1): (0.2, 0.3, 0.9),
                (1, 1): (0.9, 0.8, 0.3)}
PANEL_GLOW = {(0, 0): 0.05, (1, 0): 0.1, (0, 1): 0.2, (1, 1): 0.4}
PANEL_CENTRES = (-1.6, 1.6)      # x of the two panels' centres; each is 2.8 x 2.8


def quadrant_image(values: dict) -> np.ndarray:
    """(16, 16, 3) float32: each st quadrant of ``values`` 8 x 8 texels (file row 0 = t 1), so
    a bilinear lookup within 0.5 / 16 of no quadrant edge reads exactly its value."""
    pixels = np.empty((16, 16, 3), np.float32)
    for (qs, qt), value in values.items():
        rows = slice(8, 16) if qt == 0 else slice(0, 8)
        pixels[rows, slice(0, 8) if qs == 0 else slice(8, 16)] = value
    return pixels


def emitting_panels_stage(path: Path) -> Path:
    """One emitting mesh of two 2.8 x 2.8 quads at z = 0 facing the camera and the sun
    (irradiance pi), both with st = [0, 1]^2 (shared uvs, as Minecraft-style exports have):
    its diffuseColor and emissiveColor are textures with a colour per st quadrant
    (PANEL_ALBEDO, PANEL_GLOW), so its direct radiance is the albedo texture itself."""
    stage = new_stage(path)
    look, surface = preview_material(stage, "Lava", diffuse=None)
    write_image(path.parent / "albedo.exr", quadrant_image(PANEL_ALBEDO))
    write_image(path.parent / "glow.exr", quadrant_image(
        {q: (v, v, v) for q, v in PANEL_GLOW.items()}))
    for name, file in (("diffuseColor", "albedo"), ("emissiveColor", "glow")):
        surface.CreateInput(name, Sdf.ValueTypeNames.Color3f).ConnectToSource(
            texture_shader(stage, "/World/Looks/Lava", file.title(), f"./{file}.exr"))
    panels = UsdGeom.Mesh.Define(stage, "/World/Panels")
    points = []
    for cx in PANEL_CENTRES:
        points += [Gf.Vec3f(cx - 1.4, -1.4, 0), Gf.Vec3f(cx + 1.4, -1.4, 0),
                   Gf.Vec3f(cx + 1.4, 1.4, 0), Gf.Vec3f(cx - 1.4, 1.4, 0)]
    panels.CreatePointsAttr(points)                        # wound to face +Z
    panels.CreateFaceVertexCountsAttr([4, 4])
    panels.CreateFaceVertexIndicesAttr(list(range(8)))
    panels.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    st = UsdGeom.PrimvarsAPI(panels).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                   UsdGeom.Tokens.faceVarying)
    st.Set([Gf.Vec2f(0, 0), Gf.Vec2f(1, 0), Gf.Vec2f(1, 1), Gf.Vec2f(0, 1)] * 2)
    bind(panels, look)
    sun(stage)
    stage.Save()
    return path


@pytest.mark.parametrize("name", registered_backends(lambda backend: "direct" in backend.effects))
def test_emitting_mesh_reflects_with_its_own_textures(tmp_path, name):
    """An emitting mesh whose faces share st reflects the sun with its albedo texture at its
    own st and emits its emission texture there: per st quadrant of each panel (the pixels
    whose footprint reads one texel value, 36 x 36 px), direct / (E albedo / pi) is 1 and
    emission the texture's value, within 2% for the deterministic backends and 5 standard
    errors (the variance layer; else the pixels' spread) plus 1% for Monte Carlo ones. The
    reference read the albedo at the uvs of the resampled emission (each triangle its own
    cell): direct / expected 0.11 to 7.7 per quadrant and channel."""
    backend = get_backend(name)
    scene = load_stage(emitting_panels_stage(tmp_path / "panels.usda"), resolution=(36, 36))
    samples = {"reference": {"spp": 64}}.get(name, SAMPLES.get(name, {}))
    try:
        backend.check_available()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))
    scene.effects = EffectPlan(frozenset({"direct", "emission"}), "authored")
    result = render_scene(scene, name, "default", **samples)
    centres = -3.6 + 0.2 * (np.arange(36) + 0.5)
    x, y = np.meshgrid(centres, centres[::-1])          # row 0 = top = +y (camera looks down -Z)
    for cx in PANEL_CENTRES:
        s, t = (x - cx + 1.4) / 2.8, (y + 1.4) / 2.8
        # A pixel is 0.2 / 2.8 = 0.071 of st wide: its footprint stays inside one quadrant's
        # constant part (texel centres 0.5 / 16 from its edges).
        inner = lambda v: ((v % 0.5) >= 0.5 / 16 + 0.036) & ((v % 0.5) <= 0.5 - 0.5 / 16 - 0.036)
        for (qs, qt), albedo in PANEL_ALBEDO.items():
            region = inner(s) & inner(t) & ((s >= 0.5) == qs) & ((t >= 0.5) == qt) \
                & (s > 0) & (s < 1) & (t > 0) & (t < 1)
            for aov, expected in (("direct", np.array(albedo)),
                                  ("emission", np.full(3, PANEL_GLOW[(qs, qt)]))):
                values = result.aovs[aov].data[region][:, :3]
                mean = values.mean(axis=0)
                if backend.monte_carlo:
                    variance = result.aovs[aov].variance
                    se = (np.sqrt(variance[region][:, :3].sum(axis=0)) / len(values)
                          if variance is not None
                          else values.std(axis=0, ddof=1) / np.sqrt(len(values)))
                    tolerance = 5 * se + 0.01 * expected
                else:
                    tolerance = 0.02 * expected
                print(f"{name}: panel x={cx} quadrant {(qs, qt)} {aov}: {region.sum()} px, "
                      f"{mean.round(4)} expected {expected} (ratio {(mean / expected).round(3)})")
                assert region.sum() >= 9
                assert np.all(np.abs(mean - expected) <= tolerance), (cx, (qs, qt), aov)


def split_texture_lamps_stage(path: Path, left: float = 4.0, right: float = 0.5) -> Path:
    """The two lamps of `shared_uv_lamps_stage` as one mesh with one-to-one uvs: the lamp at
    x = -1 reads the left half of its emission texture (radiance ``left``), the one at x = +1
    the right half (``right``); the texture's mean is their average. Their u stays within
    [0.1, 0.4] and [0.6, 0.9], between texel centres of one half (8 texels wide), so a bilinear
    lookup reads exactly that half's radiance."""
    path = shared_uv_lamps_stage(path)
    stage = Usd.Stage.Open(str(path))
    pixels = np.empty((4, 8, 3), np.float32)
    pixels[:, :4], pixels[:, 4:] = left, right
    write_image(path.parent / "glow.exr", pixels)
    lamps = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Lamps")).GetPrimvar("st")
    lamps.Set([Gf.Vec2f(0.1, 0), Gf.Vec2f(0.1, 1), Gf.Vec2f(0.4, 1), Gf.Vec2f(0.4, 0),
               Gf.Vec2f(0.6, 0), Gf.Vec2f(0.6, 1), Gf.Vec2f(0.9, 1), Gf.Vec2f(0.9, 0)])
    stage.Save()
    return path


def rect_irradiance(x0, y0, x1, x2, y1, y2, d):
    """Irradiance / L at (x0, y0) on the floor from the rectangle [x1, x2] x [y1, y2] parallel
    to it at height d: the corner factor is odd in each side, so signed corners add up."""
    return (rect_irradiance_corner(x2 - x0, y2 - y0, d) - rect_irradiance_corner(x1 - x0, y2 - y0, d)
            - rect_irradiance_corner(x2 - x0, y1 - y0, d) + rect_irradiance_corner(x1 - x0, y1 - y0, d))


@pytest.mark.parametrize("name", registered_backends(
    lambda backend: "direct" in backend.effects and not backend.monte_carlo))
def test_textured_emitter_lights_with_each_face_its_own_radiance(tmp_path, name):
    """Floor direct radiance from two lamps of one textured emitter (radiance 4 and 0.5, the
    texture mean 2.25) matches Lambert's exact form factors per pixel within 0.5% (the floor
    seen past the lamps, 36 x 36 px; measured 1e-4). Lit with the texture's mean, as before
    each emitting polygon took its own texture mean, they read 0.58x (beside the bright lamp)
    to 3.7x (beside the dim one) the answer."""
    scene = load_stage(split_texture_lamps_stage(tmp_path / "split.usda"), resolution=(36, 36))
    direct = render(scene, name, {"direct"}).aovs["direct"].data[..., 0]
    centres = -3.6 + 0.2 * (np.arange(36) + 0.5)
    x, y = np.meshgrid(centres, centres[::-1])          # row 0 = top = +y (camera looks down -Z)
    expected = 0.5 / np.pi * (4.0 * rect_irradiance(x, y, -1.25, -0.75, -0.25, 0.25, 1.0)
                              + 0.5 * rect_irradiance(x, y, 0.75, 1.25, -0.25, 0.25, 1.0))
    # Pixels whose ray from the camera (z = 10) passes through a lamp at z = 1 see its back.
    hx, hy = 0.9 * x, 0.9 * y
    seen = ~((np.abs(np.abs(hx) - 1.0) <= 0.3) & (np.abs(hy) <= 0.3))
    near = seen & (np.hypot(np.abs(x) - 1.0, y) < 1.5)
    relative = np.abs(direct[near] / expected[near] - 1)
    print(f"{name}: {near.sum()} floor pixels near the lamps, max relative error "
          f"{relative.max():.4f}")
    assert near.sum() > 100 and relative.max() <= 0.005


# RectLight texture quadrants (file rows top to bottom = the light's +Y to -Y; columns -X to
# +X) and the rectangle: 1 along x, 0.5 along y, at height 1 facing down.
RECT_QUADRANTS = {(-1, 1): 4.0, (1, 1): 1.0, (-1, -1): 0.5, (1, -1): 2.0}


def textured_rect_light_stage(path: Path) -> Path:
    stage = new_stage(path)
    floor_look, _ = preview_material(stage, "Floor", (0.5, 0.5, 0.5))
    bind(grid_mesh(stage, "/World/Floor", 1, 1), floor_look)
    pixels = np.empty((64, 64, 3), np.float32)
    for (sx, sy), value in RECT_QUADRANTS.items():
        rows = slice(0, 32) if sy > 0 else slice(32, 64)
        cols = slice(0, 32) if sx < 0 else slice(32, 64)
        pixels[rows, cols] = value
    write_image(path.parent / "panel.exr", pixels)
    light = UsdLux.RectLight.Define(stage, "/World/Panel")
    light.CreateWidthAttr(1.0)
    light.CreateHeightAttr(0.5)
    light.CreateIntensityAttr(1.0)
    light.CreateTextureFileAttr("./panel.exr")
    light.AddTranslateOp().Set(Gf.Vec3d(0, 0, 1))
    stage.Save()
    return path


@pytest.mark.parametrize("name", registered_backends(lambda backend: "direct" in backend.effects))
def test_rect_light_texture_is_emitted_or_its_mean(tmp_path, name):
    """A RectLight whose texture has four quadrants (radiance 4, 1, 0.5, 2; mean 1.875) over a
    floor of albedo 0.5, 36 x 36 px. Monte Carlo backends (the reference, the bake) emit the
    texture: floor direct radiance beside each quadrant matches the four rectangles' form
    factors within 3% (pooled over the pixels within 0.8 of the quadrant's outer corner; 64
    spp and the bake's texels). The others light with the texture's mean over the rectangle
    (docs/realtime.md): within 0.5% of the form factor at radiance 1.875 per pixel. The
    texture was ignored (radiance 1) before."""
    scene = load_stage(textured_rect_light_stage(tmp_path / "panel.usda"), resolution=(36, 36))
    (light,) = [l for l in scene.lights if l.type == "rect"]
    np.testing.assert_allclose(light.radiance, 1.875, rtol=1e-6)
    backend = get_backend(name)
    samples = {"reference": {"spp": 64}}.get(name, SAMPLES.get(name, {}))
    scene.effects = EffectPlan(frozenset({"direct"}), "authored")
    direct = render_scene(scene, name, "default", **samples).aovs["direct"].data[..., 0]
    centres = -3.6 + 0.2 * (np.arange(36) + 0.5)
    x, y = np.meshgrid(centres, centres[::-1])          # row 0 = top = +y (camera looks down -Z)
    parts = {q: rect_irradiance(x, y, *((-0.5, 0.0) if q[0] < 0 else (0.0, 0.5)),
                                *((0.0, 0.25) if q[1] > 0 else (-0.25, 0.0)), 1.0)
             for q in RECT_QUADRANTS}
    # Pixels whose ray from the camera (z = 10) passes through the light see its black back.
    seen = ~((np.abs(0.9 * x) <= 0.6) & (np.abs(0.9 * y) <= 0.35))
    if backend.monte_carlo:
        expected = 0.5 / np.pi * sum(v * parts[q] for q, v in RECT_QUADRANTS.items())
        for (sx, sy), value in RECT_QUADRANTS.items():
            near = seen & (np.hypot(x - 0.5 * sx, y - 0.25 * sy) < 0.8)
            ratio = direct[near].mean() / expected[near].mean()
            print(f"{name}: quadrant {(sx, sy)} (radiance {value}): {near.sum()} px, "
                  f"direct / form factor {ratio:.4f}")
            assert near.sum() >= 20 and abs(ratio - 1) <= 0.03
    else:
        expected = 0.5 / np.pi * 1.875 * sum(parts.values())
        near = seen & (np.hypot(x, y) < 2.0)
        relative = np.abs(direct[near] / expected[near] - 1)
        print(f"{name}: lit with the mean, max relative error {relative.max():.4f}")
        assert relative.max() <= 0.005


# --------------------------------------------------------------------------------------------
# Features not read: each named in a warning with its prim
# --------------------------------------------------------------------------------------------

def test_unread_features_are_named_with_their_prim(tmp_path):
    """Roughness / metallic textures (their mean is used), a texture tagged ACEScg, an unread
    input authored away from its default, UsdSkel skinning and subdivision creases each give a
    warning naming the feature and the prim."""
    stage = new_stage(tmp_path / "unread.usda")
    write_image(tmp_path / "rough.exr", np.full((2, 2, 3), 0.25, np.float32))
    write_image(tmp_path / "albedo.exr", np.full((2, 2, 3), 0.5, np.float32))
    material, surface = preview_material(stage, "Mat", diffuse=None)
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).ConnectToSource(
        texture_shader(stage, "/World/Looks/Mat", "Rough", "./rough.exr", "r",
                       Sdf.ValueTypeNames.Float))
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).ConnectToSource(
        texture_shader(stage, "/World/Looks/Mat", "Metal", "./rough.exr", "g",
                       Sdf.ValueTypeNames.Float))
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        texture_shader(stage, "/World/Looks/Mat", "Albedo", "./albedo.exr"))
    stage.GetPrimAtPath("/World/Looks/Mat/Albedo").GetAttribute("inputs:file") \
        .SetColorSpace("ACEScg")
    surface.CreateInput("ior", Sdf.ValueTypeNames.Float).Set(1.33)
    surface.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(0)   # the default
    mesh = grid_mesh(stage, "/World/Skinned", 1, 1)
    bind(mesh, material)
    mesh.GetPrim().CreateAttribute("primvars:skel:jointIndices", Sdf.ValueTypeNames.IntArray) \
        .Set([0, 0, 0, 0])
    creased = grid_mesh(stage, "/World/Creased", 1, 1, z=-1.0)
    creased.CreateCreaseIndicesAttr([0, 1])
    creased.CreateCreaseLengthsAttr([2])
    creased.CreateCreaseSharpnessesAttr([5.0])
    stage.Save()
    scene = load_stage(tmp_path / "unread.usda")
    text = "\n".join(scene.warnings)
    print(text)
    assert "/World/Looks/Mat/Surface: roughness texture not sampled; roughness is its mean 0.25" \
        in text
    assert "/World/Looks/Mat/Surface: metallic texture not sampled" in text
    assert "/World/Looks/Mat/Albedo: texture colour space ACEScg" in text
    assert "/World/Looks/Mat/Surface: UsdPreviewSurface ior is not read" in text
    assert "useSpecularWorkflow" not in text
    assert "UsdSkel skinning (the rest pose is drawn) not read on 1 mesh(es): /World/Skinned" \
        in text
    assert "subdivision creases, corners or holes not read on 1 mesh(es): /World/Creased" in text
    assert scene.materials[scene.meshes[0].material].roughness == pytest.approx(0.25)


# --------------------------------------------------------------------------------------------
# Opacity cutouts (opacity from a texture's alpha, opacityThreshold)
# --------------------------------------------------------------------------------------------

def card_stage(path: Path, card: str) -> Path:
    """A floor filling the view and, 0.5 above it, a brighter 2.4 x 2.4 card; a sun 30 degrees off the
    vertical throws the card's shadow onto the visible floor, and the AO radius (2) lets the
    card occlude it. card: "none" (no card), "opaque" (a plain card), "open" / "closed" (a
    cutout, opacityThreshold 0.5, whose opacity is an RGBA texture's alpha: 0 / 1 everywhere)."""
    stage = new_stage(path)
    from pxr import UsdRender

    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.GetPrim().CreateAttribute("gipipe:ao:radius", Sdf.ValueTypeNames.Float).Set(2.0)
    floor_look, _ = preview_material(stage, "Floor", (0.5, 0.5, 0.5))
    bind(grid_mesh(stage, "/World/Floor", 1, 1), floor_look)
    if card != "none":
        look, surface = preview_material(stage, "Card", (0.9, 0.9, 0.9))
        if card in ("open", "closed"):
            alpha = 0.0 if card == "open" else 1.0
            pixels = np.zeros((4, 4, 4), np.uint8)
            pixels[..., :3], pixels[..., 3] = 200, int(alpha * 255)
            write_image(path.parent / f"{card}.png", pixels, "uint8")
            surface.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(
                texture_shader(stage, "/World/Looks/Card", "Alpha", f"./{card}.png", "a",
                               Sdf.ValueTypeNames.Float))
            surface.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(0.5)
        bind(grid_mesh(stage, "/World/Card", 1, 1, half=(1.2, 1.2), z=0.5), look)
    light = UsdLux.DistantLight.Define(stage, "/World/Sun")
    light.CreateAngleAttr(0.0)
    light.CreateIntensityAttr(float(np.pi))
    light.AddRotateYOp().Set(30.0)
    stage.Save()
    return path


CUTOUT_CASES = [("open", "none"), ("closed", "opaque")]


@pytest.mark.parametrize("name", sorted(set(backends_producing("ao"))
                                        | set(backends_producing("direct"))))
@pytest.mark.parametrize("card,same_as", CUTOUT_CASES, ids=["open-is-no-card",
                                                            "closed-is-opaque"])
def test_cutout_card_matches_the_fully_open_or_closed_case(tmp_path, name, card, same_as):
    """A card cut out everywhere renders as no card at all (AO, shadows, visibility); one
    present everywhere as a plain opaque card. Same backend, same samples: AO and direct agree
    within 0.004 on the image mean and 0.02 per pixel for 99% of pixels (Monte Carlo backends
    see other random numbers only where the stages differ). A card that is not cut out differs
    from no card by 0.005 (SSAO's AO) to 0.04 (direct: the card is brighter) on the mean."""
    effects = get_backend(name).effects & {"ao", "direct"}
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    cut = load_stage(card_stage(tmp_path / "a" / "cut.usda", card), resolution=(24, 24))
    plain = load_stage(card_stage(tmp_path / "b" / "plain.usda", same_as), resolution=(24, 24))
    assert cut.materials[cut.meshes[-1].material].cutout
    mine, theirs = render(cut, name, effects), render(plain, name, effects)
    for aov in sorted(effects):
        a, b = mine.aovs[aov].data, theirs.aovs[aov].data
        close = np.mean(np.abs(a - b) <= 0.02)
        print(f"{name} {card} {aov}: mean {a.mean():.4f} vs {b.mean():.4f}, "
              f"{close:.1%} of pixels within 0.02")
        assert abs(a.mean() - b.mean()) <= 0.004 and close >= 0.99, aov


# Partial opacity: opacityThreshold 0, opacity from an RGBA texture's alpha, four columns.
GRADIENT_ALPHA = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
GLASS_ALBEDO, FLOOR_ALBEDO, GLASS_Z, GLASS_HALF = 0.9, 0.5, 0.5, 2.4


def glass_stage(path: Path) -> Path:
    """A floor (albedo 0.5) filling the view under the sun (irradiance pi, straight down) and,
    0.5 above it, a 4.8 x 4.8 card (albedo 0.9) whose opacity is its RGBA texture's alpha with
    opacityThreshold 0: four columns along s of alpha GRADIENT_ALPHA, 8 texels each."""
    stage = new_stage(path)
    floor_look, _ = preview_material(stage, "Floor", (FLOOR_ALBEDO,) * 3)
    bind(grid_mesh(stage, "/World/Floor", 1, 1), floor_look)
    look, surface = preview_material(stage, "Glass", (GLASS_ALBEDO,) * 3)
    pixels = np.zeros((4, 32, 4), np.float32)
    pixels[..., :3] = 1.0
    pixels[..., 3] = np.repeat(np.float32(GRADIENT_ALPHA), 8)
    write_image(path.parent / "glass.exr", pixels)
    surface.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(
        texture_shader(stage, "/World/Looks/Glass", "Alpha", "./glass.exr", "a",
                       Sdf.ValueTypeNames.Float))
    bind(grid_mesh(stage, "/World/Glass", 1, 1, half=(GLASS_HALF, GLASS_HALF), z=GLASS_Z), look)
    sun(stage)
    stage.Save()
    return path


def glass_columns(x_card: np.ndarray, x_floor: np.ndarray) -> np.ndarray:
    """Column index (0..3) where both x (the camera ray's crossing of the card, and the floor
    point below, whose shadow comes from the card straight above) lie in one column's constant
    part (texel centres 0.5 / 8 of a column from its edges, plus 0.08 for the pixel), else -1."""
    width = 2 * GLASS_HALF / 4
    out = np.full(x_card.shape, -1)
    for k in range(4):
        low = -GLASS_HALF + k * width + width * 0.5 / 8 + 0.08
        high = -GLASS_HALF + (k + 1) * width - width * 0.5 / 8 - 0.08
        inside = (x_card >= low) & (x_card <= high) & (x_floor >= low) & (x_floor <= high)
        out[inside] = k
    return out


@pytest.mark.parametrize("name", registered_backends(lambda backend: "direct" in backend.effects))
def test_partial_opacity_lets_light_and_view_through(tmp_path, name):
    """A card of partial opacity alpha (per column) seen from above over its own shadow: a
    pixel is alpha of the card's radiance (0.9) plus 1 - alpha of the floor's, which the card
    lets 1 - alpha of the sun through to: alpha 0.9 + (1 - alpha)^2 0.5 per column (0.5, 0.522,
    0.656, 0.9), pooled over each column's pixels (48 x 48): Monte Carlo backends within 5
    standard errors (the variance layer; else the pixels' spread) plus 1%, the others (an
    8 x 8 ordered dither: steps of 1/64 and blocks cut by the columns' edges; measured 1.0%)
    within 3%. Rendered opaque, as before, every column read 0.9."""
    backend = get_backend(name)
    try:
        backend.check_available()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))
    scene = load_stage(glass_stage(tmp_path / "glass.usda"), resolution=(48, 48))
    glass = scene.materials[scene.meshes[-1].material]
    assert glass.partially_transparent and not glass.cutout
    samples = {"reference": {"spp": 64}}.get(name, SAMPLES.get(name, {}))
    scene.effects = EffectPlan(frozenset({"direct"}), "authored")
    result = render_scene(scene, name, "default", **samples)
    direct = result.aovs["direct"].data[..., 0]
    centres = -3.6 + 0.15 * (np.arange(48) + 0.5)
    x, y = np.meshgrid(centres, centres[::-1])          # floor point seen past everything
    x_card, y_card = x * (10 - GLASS_Z) / 10, y * (10 - GLASS_Z) / 10
    column = glass_columns(x_card, x)
    column[(np.abs(y_card) > GLASS_HALF - 0.1) | (np.abs(y) > GLASS_HALF - 0.1)] = -1
    for k, alpha in enumerate(GRADIENT_ALPHA):
        region = column == k
        expected = alpha * GLASS_ALBEDO + (1 - alpha) ** 2 * FLOOR_ALBEDO
        values = direct[region]
        if backend.monte_carlo:
            variance = result.aovs["direct"].variance
            se = (np.sqrt(variance[..., 0][region].sum()) / region.sum() if variance is not None
                  else values.std(ddof=1) / np.sqrt(region.sum()))
            tolerance = 5 * se + 0.01 * expected
        else:
            tolerance = 0.03 * expected
        print(f"{name}: column {k} (alpha {alpha:.3f}): {region.sum()} px, direct "
              f"{values.mean():.4f}, expected {expected:.4f}")
        assert region.sum() >= 20
        assert abs(values.mean() - expected) <= tolerance, k


# --------------------------------------------------------------------------------------------
# Normal maps (UsdPreviewSurface normal, tangent space, scale and bias)
# --------------------------------------------------------------------------------------------

TILT = np.radians(40.0)


def normal_mapped_stage(path: Path) -> Path:
    """The floor under the sun (irradiance pi, straight down), albedo 0.5, with a constant
    tangent-space normal map (sin 40deg, 0, cos 40deg) stored as (n + 1) / 2 and decoded with
    scale (2, 2, 2, 1), bias (-1, -1, -1, 0), as NormalsTextureBiasAndScale does: the mapped
    normal is tilted 40 degrees towards +x (u grows with x), where the sun, rotated 40 degrees
    about y, comes from: the mapped normal faces it (direct 0.5), the mesh normal does not (0.5
    cos 40deg = 0.383), and a tangent of the wrong sign would give 0.5 cos 80deg = 0.087."""
    stage = new_stage(path)
    look, surface = preview_material(stage, "Bumpy", (0.5, 0.5, 0.5))
    value = np.array([np.sin(TILT), 0.0, np.cos(TILT)])
    write_image(path.parent / "normal.exr", np.broadcast_to((value + 1) / 2, (4, 4, 3))
                .astype(np.float32))
    output = texture_shader(stage, "/World/Looks/Bumpy", "Normal", "./normal.exr")
    texture = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/Bumpy/Normal"))
    texture.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(2, 2, 2, 1))
    texture.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(-1, -1, -1, 0))
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
    surface.CreateInput("normal", Sdf.ValueTypeNames.Normal3f).ConnectToSource(output)
    bind(grid_mesh(stage, "/World/Floor", 1, 1), look)
    sun(stage)
    UsdGeom.Xformable(stage.GetPrimAtPath("/World/Sun")).AddRotateYOp().Set(40.0)
    stage.Save()
    return path


@pytest.mark.parametrize("name", backends_producing("direct"))
def test_normal_map_tilts_the_shading_normal_in_every_backend(tmp_path, name):
    """Direct radiance 0.5 (the mapped normal faces the sun) within 2% (image mean and 95% of
    pixels). The bake's lightmaps hold irradiance about the mesh normal (0.5 cos 40deg = 0.383
    if drawn as is) and where it comes from, with which its view re-shades the mapped normal
    (docs/bake.md)."""
    scene = load_stage(normal_mapped_stage(tmp_path / "bumpy.usda"), resolution=(16, 16))
    assert scene.materials[scene.meshes[0].material].normal_texture is not None
    direct = render(scene, name, {"direct"}).aovs["direct"].data[..., 0]
    expected = 0.5
    print(f"{name}: direct mean {direct.mean():.4f}, expected {expected:.4f}")
    assert abs(direct.mean() / expected - 1) <= 0.02
    assert np.mean(np.abs(direct / expected - 1) <= 0.02) >= 0.95


@pytest.mark.parametrize("name", registered_backends(lambda backend: "ao" in backend.effects))
def test_ao_ignores_normal_maps_in_every_backend(tmp_path, name):
    """AO is taken about the mesh's shading normal, before any normal map (AO_DEFINITION): the
    lone floor with a 40-degree normal map has AO 1 everywhere (nothing occludes it) in every
    backend. Screen-space AO taken about the mapped normal read less, its tilted hemisphere
    dipping under the floor (mean 0.84 GTAO, 0.92 SSAO, 0.93 SSDO)."""
    scene = load_stage(normal_mapped_stage(tmp_path / "bumpy.usda"), resolution=(16, 16))
    ao = render(scene, name, {"ao"}).aovs["ao"].data
    print(f"{name}: AO on the normal-mapped lone floor min {ao.min():.4f} mean {ao.mean():.4f}")
    assert ao.min() >= 1.0 - 1e-3


def test_broken_primvar_inputs_are_refused_or_named(tmp_path):
    """A primvar reader's NaN fallback is refused in one line naming the reader; a primvar of
    strings falls back with a warning naming the mesh; a NaN opacityThreshold is
    refused like any NaN input."""
    path = primvar_reader_stage(tmp_path / "primvars.usda")
    stage = Usd.Stage.Open(str(path))
    UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Left")).GetPrimvar("displayColor") \
        .Set([Gf.Vec3f(0.1, 0.2, 0.3)])
    left = stage.GetPrimAtPath("/World/Left")
    left.RemoveProperty("primvars:rough")
    left.CreateAttribute("primvars:rough", Sdf.ValueTypeNames.StringArray).Set(["rough"])
    stage.Save()
    scene = load_stage(path)
    assert any("/World/Left: primvars:rough is not a finite float" in w for w in scene.warnings)
    reader = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/ByPrimvar/roughnessReader"))
    reader.GetInput("fallback").Set(float("nan"))
    stage.Save()
    with pytest.raises(StageError, match="roughnessReader"):
        load_stage(path)
    reader.GetInput("fallback").Set(0.9)
    UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/ByPrimvar/Surface")).CreateInput(
        "opacityThreshold", Sdf.ValueTypeNames.Float).Set(float("nan"))
    stage.Save()
    with pytest.raises(StageError, match="NaN or Inf"):
        load_stage(path)
