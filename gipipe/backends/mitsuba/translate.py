"""`gipipe.scene.Scene` -> an in-memory Mitsuba 3 scene (no files, no per-triangle Python).

Frame: camera-relative, as engines use. Mitsuba space is ``p_m = (p_world - centre) / scale``
with ``centre`` = the scene camera's position and ``scale`` = the scene's AO radius
(``scene.ao_radius``), computed in float64 before anything is cast to float32 (`scene_frame`).
    centre   Geometry near the camera (what the image and its AO are made of) keeps float32's
             relative precision at its own distance from the eye, whatever else the scene holds:
             recentring on the bounds centre rounded the near box of stages/hard/depth_range.usda (2
             units from the camera, in a scene 4.4e6 across) by up to ~0.1 world units.
    scale    The ray offsets of `gipipe.backends.mitsuba.rays` have an absolute term near the
             origin (``FLOAT_SCALE`` = 2^-20 Mitsuba units, for components below ``ORIGIN`` =
             1/32), and near the origin is exactly where a camera-relative frame puts the
             nearest geometry. In AO radii that term is 1e-6 of the AO radius: far below the
             radius and any feature AO resolves, for every scene. Dividing by the diagonal
             instead made it 2^-20 * 4.4e6 = 4 world units on depth_range (8 AO radii), and the
             near box's front face and the floor in front of it read AO 1.000 (an independent
             ray cast: 0.53 .. 0.98). Elsewhere the offsets count ulps, which is scale-free.
    Both follow the stage (the camera moves with a translated stage, the AO radius scales with a
    scaled one), so a stage at scale 1e-4 or 1e4, or 1e5 sizes from the origin, reaches Mitsuba
    as the same scene. A stage without a camera falls back to the bounds centre. Radiance is
    unchanged by the rescale; lengths (AO radius) divide by ``scale`` and point light
    intensities by ``scale**2`` (irradiance falls off with distance squared).

What is mapped (docs/reference.md has the full table):
    geometry   `Scene.triangles()` grouped by (material, emitting mesh, doubleSided) into one
               `mi.Mesh` each: corner-expanded positions, per-corner normals, UVs (v flipped:
               Mitsuba's v = 0 is the top row of a texture, USD's is the bottom).
    materials  Lambertian ``diffuse`` (reflectance = diffuseColor or its texture); ``principled``
               when metallic > 0 or roughness < 0.5 and ``materials="auto"``; ``twosided`` when
               the mesh is doubleSided (otherwise back faces are black, as in Mitsuba).
    lights     from the `gipipe.scene.lights.Light` records only: distant -> directional
               (irradiance), point -> point (intensity), sphere -> sphere shape + area, rect ->
               rectangle + area, disk -> disk + area, dome -> constant (envmap with its lat-long
               texture), emissive mesh -> area on that mesh. A light that emits nothing
               (`Light.emits`: intensity 0) is left out, with a line in the warnings: its answer is
               the scene without it.
    camera     `Scene.camera` -> perspective / orthographic sensor with the same window (field
               of view and principal-point offset) and pixel grid, box pixel filter.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from gipipe.backends.mitsuba.normalmap import PLUGIN, register
from gipipe.errors import SettingsError

DEFAULT_VARIANT = "llvm_ad_rgb"
# UsdPreviewSurface's default roughness; below it a material is visibly glossy and gets a
# principled BSDF under materials="auto".
PRINCIPLED_BELOW_ROUGHNESS = 0.5
MATERIAL_MODELS = ("auto", "diffuse")
_WRAP = {"repeat": "repeat", "mirror": "mirror", "clamp": "clamp", "black": "clamp"}
# Mitsuba camera space looks down +Z with +X to the left; gipipe's (USD's) looks down -Z, +X right.
_USD_TO_MITSUBA_CAMERA = np.diag([-1.0, 1.0, -1.0])


def set_variant(variant: str = DEFAULT_VARIANT):
    """Import Mitsuba with ``variant`` active (idempotent); returns the ``mitsuba`` module."""
    import mitsuba as mi

    if mi.variant() != variant:
        mi.set_variant(variant)
    return mi


@dataclass(eq=False)
class TranslatedScene:
    """A Mitsuba scene and the frame it lives in.

    mi_scene: mi.Scene; sensor: its mi.Sensor (the gipipe camera); centre: (3,) float64 world;
    scale: world units per Mitsuba unit, so p_m = (p_world - centre) / scale.
    mesh_groups: one dict per mi.Mesh (material index, triangles, emitter radiance or None).
    """

    mi_scene: object
    sensor: object
    centre: np.ndarray
    scale: float
    mesh_groups: list[dict] = field(default_factory=list)
    emitters: list[str] = field(default_factory=list)   # "<type> <light path>" per emitter
    warnings: list[str] = field(default_factory=list)
    # "buffers": gipipe's work (grouping, float64 recentring, filling the mi.Mesh buffers);
    # "scene": Mitsuba building the scene (mostly its BVH), what any Mitsuba loader pays.
    timings_ms: dict[str, float] = field(default_factory=dict)

    def to_mitsuba(self, points_world) -> np.ndarray:
        """(n, 3) world points -> (n, 3) float64 Mitsuba-space points (cast them to float32)."""
        return (np.asarray(points_world, np.float64) - self.centre) / self.scale

    def to_world(self, points_mitsuba) -> np.ndarray:
        """Inverse of `to_mitsuba`: (n, 3) Mitsuba-space points -> (n, 3) float64 world."""
        return np.asarray(points_mitsuba, np.float64) * self.scale + self.centre

    def length_to_mitsuba(self, length_world: float) -> float:
        return float(length_world) / self.scale


def scene_frame(scene) -> tuple[np.ndarray, float]:
    """(centre (3,) float64, scale float): the camera's position and the scene's AO radius
    (module doc: Frame); the bounds centre without a camera, the diagonal without a radius."""
    bounds = np.asarray(scene.bounds, np.float64)
    if scene.camera is not None:
        centre = scene.camera.position
    else:
        centre = 0.5 * (bounds[0] + bounds[1])
    scale = float(scene.ao_radius)
    if not (scale > 0 and math.isfinite(scale)):
        scale = float(np.linalg.norm(bounds[1] - bounds[0]))
    return centre, scale if scale > 0 and math.isfinite(scale) else 1.0


def build_mitsuba_scene(scene, *, with_emitters: bool = True, materials: str = "auto",
                        variant: str = DEFAULT_VARIANT, resolution=None) -> TranslatedScene:
    """Translate ``scene`` (module doc). with_emitters=False leaves out every light and every
    light-only shape (AO and baking keep them: light shapes occlude like any geometry under the
    AOV contract, gipipe/backends/base.py).
    resolution: (w, h) to override the camera's pixel grid (the window is kept)."""
    if materials not in MATERIAL_MODELS:
        raise SettingsError(f"reference: materials={materials!r}; "
                            f"valid: {', '.join(MATERIAL_MODELS)}")
    mi = set_variant(variant)
    started = time.perf_counter()
    centre, scale = scene_frame(scene)
    warnings: list[str] = []
    # Embree's default mode trades watertightness for speed: a ray through the shared edge of
    # two triangles (a quad's diagonal, two walls' crease) can miss both, and which rays do
    # depends on the packet width Dr.Jit's LLVM backend calls it with (16 lanes on AVX-512, 8
    # on AVX2). Measured on stages/cornell_box.usda at 32x32, one ray per pixel centre: at 8
    # lanes the crease pixel (30, 30) saw through the box; robust mode: no pixel at any width
    # (and tests/test_reference_creases.py saw welded meshes leak as well as separate quads).
    # The cuda variants (OptiX) ignore the flag.
    objects: dict[str, object] = {"type": "scene", "embree_use_robust_intersections": True}

    dark = [l for l in scene.lights if not l.emits()] if with_emitters else []
    warnings += [f"{l.path}: emits no light (intensity or radiance 0); left out" for l in dark]
    mesh_lights = {l.mesh_index: l for l in scene.lights if l.type == "mesh" and l.emits()} \
        if with_emitters else {}
    groups = _mesh_groups(scene, mesh_lights, centre, scale, materials, warnings, mi)
    for index, (mesh, _) in enumerate(groups):
        objects[f"mesh_{index:05d}"] = mesh
    emitters = []
    if with_emitters:
        for index, light in enumerate(scene.lights):
            if not light.emits():
                continue
            if light.type == "mesh":
                if light.mesh_index is not None:
                    emitters.append(f"area {light.path}")
                continue
            desc = _light_dict(light, centre, scale, warnings)
            if desc is not None:
                objects[f"light_{index:04d}"] = desc
                kind = f"{desc['type']}+area" if "emitter" in desc else desc["type"]
                emitters.append(f"{kind} {light.path}")
    sensor = build_sensor(scene.camera, centre, scale, resolution)
    objects["sensor"] = sensor
    buffers = time.perf_counter()
    mi_scene = mi.load_dict(objects)
    done = time.perf_counter()
    return TranslatedScene(mi_scene, mi_scene.sensors()[0], centre, scale,
                           [info for _, info in groups], emitters, warnings,
                           {"buffers": 1e3 * (buffers - started), "scene": 1e3 * (done - buffers)})


# --------------------------------------------------------------------------------------------
# Geometry and materials
# --------------------------------------------------------------------------------------------

def _mesh_groups(scene, mesh_lights, centre, scale, materials, warnings, mi):
    """One mi.Mesh per (material, emitting mesh, doubleSided); vectorised gathers only."""
    import drjit as dr

    tri = scene.triangles()
    if tri.count == 0:
        return []
    emitting = np.full(len(scene.meshes), -1, np.int64)
    for mesh_index in mesh_lights:
        emitting[mesh_index] = mesh_index
    tri_emitter = emitting[tri.mesh]
    n_mat = max(len(scene.materials), 1)
    key = (tri.material.astype(np.int64) * (len(scene.meshes) + 1) + (tri_emitter + 1)) * 2 \
        + tri.double_sided.astype(np.int64)
    order = np.argsort(key, kind="stable")
    sorted_keys = key[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    ends = np.r_[starts[1:], len(order)]
    positions = ((tri.positions - centre) / scale).astype(np.float32)
    bsdfs: dict[tuple[int, bool], object] = {}
    out = []
    runs = [order[start:end] for start, end in zip(starts, ends)]
    for faces in runs:
        first = faces[0]
        material_index = int(tri.material[first])
        double_sided = bool(tri.double_sided[first])
        emitter_mesh = int(tri_emitter[first])
        corners = (faces[:, None] * 3 + np.arange(3)).ravel()
        has_uv = bool(tri.has_uv[faces].any())
        n_corners = len(corners)
        props = mi.Properties()
        bkey = (material_index, double_sided)
        if bkey not in bsdfs:
            bsdfs[bkey] = mi.load_dict(_bsdf_dict(scene.materials[material_index], double_sided,
                                                  materials, warnings))
        props["bsdf"] = bsdfs[bkey]
        radiance = None
        if emitter_mesh >= 0:
            light = mesh_lights[emitter_mesh]
            radiance = np.asarray(light.radiance, np.float64)
            mat = scene.materials[material_index]
            value = _rgb(radiance)
            textured = mat.emission_texture is not None
            if scene.meshes[emitter_mesh].light_radiance is None and textured:
                value = _texture_dict(mat.emission_texture)
                if not uv_one_to_one(tri.uv.reshape(-1, 3, 2)[faces]):
                    # Mitsuba's area emitter samples a textured radiance in uv and finds the
                    # surface point through the uv parameterisation, which must be one-to-one:
                    # faces sharing uvs would all be lit from one of them. Sampled by area
                    # instead (`area_sampled`), the emission is read at the mesh's own uvs,
                    # as its diffuse texture and normal map are.
                    from gipipe.backends.mitsuba import area_sampled  # noqa: F401 (registers)

                    value = {"type": "gipipe_area_sampled", "texture": value}
                has_uv = True
            props["emitter"] = mi.load_dict({"type": "area", "radiance": value})
        mesh = mi.Mesh(f"group_{len(out):05d}_{_safe(scene.materials[material_index].path)}",
                       n_corners, len(faces), props, has_vertex_normals=True,
                       has_vertex_texcoords=has_uv)
        params = mi.traverse(mesh)
        params["vertex_positions"] = mi.Float(positions[corners].ravel())
        params["vertex_normals"] = mi.Float(np.ascontiguousarray(tri.normals[corners]).ravel())
        params["faces"] = mi.UInt32(np.arange(n_corners, dtype=np.uint32))
        if has_uv:
            uv = tri.uv[corners].astype(np.float32)
            uv[:, 1] = 1.0 - uv[:, 1]          # USD v = 1 is the top row; Mitsuba's v = 0
            params["vertex_texcoords"] = mi.Float(uv.ravel())
        params.update()
        dr.eval()
        out.append((mesh, {"material": material_index, "triangles": int(len(faces)),
                           "double_sided": double_sided,
                           "radiance": None if radiance is None else radiance.tolist()}))
    return out


UV_COVERAGE_GRID = 128    # cells per side of the uv grid `uv_one_to_one` tests coverage on


def uv_one_to_one(uv: np.ndarray) -> bool:
    """Whether triangles' uvs (T, 3, 2) map one-to-one: no cell centre of a UV_COVERAGE_GRID^2
    grid over their uv bounds lies inside two triangles, and none has zero uv area (which the
    uv parameterisation can never reach)."""
    uv = np.asarray(uv, np.float64)
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    if np.any(np.abs(area2) <= 1e-12):
        return False
    low, high = uv.reshape(-1, 2).min(axis=0), uv.reshape(-1, 2).max(axis=0)
    cell = np.maximum(high - low, 1e-12) / UV_COVERAGE_GRID
    counts = np.zeros((UV_COVERAGE_GRID, UV_COVERAGE_GRID), np.int32)
    for t in range(len(uv)):
        lo = np.clip(((uv[t].min(axis=0) - low) / cell).astype(int), 0, UV_COVERAGE_GRID - 1)
        hi = np.clip(((uv[t].max(axis=0) - low) / cell).astype(int), 0, UV_COVERAGE_GRID - 1)
        i, j = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1),
                           indexing="ij")
        px, py = low[0] + (i + 0.5) * cell[0], low[1] + (j + 0.5) * cell[1]
        # Signed edge functions, all of the triangle's orientation: inside (edges excluded).
        sides = [((q[0] - p[0]) * (py - p[1]) - (q[1] - p[1]) * (px - p[0])) * np.sign(area2[t])
                 for p, q in ((a[t], b[t]), (b[t], c[t]), (c[t], a[t]))]
        inside = (sides[0] > 0) & (sides[1] > 0) & (sides[2] > 0)
        counts[i[inside], j[inside]] += 1
    return bool(counts.max() <= 1)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name)[-40:]


def _rgb(value) -> dict:
    return {"type": "rgb", "value": [float(v) for v in np.asarray(value, np.float64).reshape(3)]}


def _texture_dict(tex, signed: bool = False) -> dict:
    """A UsdUVTexture (already linear) as a Mitsuba bitmap; scale, bias and output baked in.
    signed: store (value + 1) / 2 unclipped (a normal map), not max(value, 0)."""
    import mitsuba as mi

    img = np.asarray(tex.image, np.float32)
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    channels = {"r": 0, "g": 1, "b": 2, "a": 3}
    if tex.output in channels and channels[tex.output] < img.shape[2]:
        c = channels[tex.output]
        value = img[..., c:c + 1] * tex.scale[c] + tex.bias[c]
        rgb = np.repeat(value, 3, axis=2)
    else:
        rgb = img[..., :3] * np.float32(tex.scale[:3]) + np.float32(tex.bias[:3])
    rgb = np.ascontiguousarray((rgb + 1.0) * 0.5 if signed else np.clip(rgb, 0.0, None),
                               dtype=np.float32)
    return {"type": "bitmap", "bitmap": mi.Bitmap(rgb), "raw": True, "filter_type": "bilinear",
            "wrap_mode": _WRAP.get(tex.wrap_s, "repeat")}


def is_principled(mat) -> bool:
    """Whether ``materials="auto"`` renders this material with the principled BSDF."""
    return mat.metallic > 0 or mat.roughness < PRINCIPLED_BELOW_ROUGHNESS


def _bsdf_dict(mat, double_sided: bool, materials: str, warnings: list[str]) -> dict:
    """Mitsuba BSDF for a `gipipe.scene.Material` (module doc: what is mapped)."""
    import mitsuba as mi

    base = _texture_dict(mat.diffuse_texture) if mat.diffuse_texture is not None \
        else _rgb(np.clip(mat.diffuse, 0.0, 1.0))
    if materials == "auto" and is_principled(mat):
        bsdf = {"type": "principled", "base_color": base,
                "roughness": float(np.clip(mat.roughness, 0.0, 1.0)),
                "metallic": float(np.clip(mat.metallic, 0.0, 1.0))}
    else:
        bsdf = {"type": "diffuse", "reflectance": base}
    bsdf = {"type": "twosided", "bsdf": bsdf} if double_sided else bsdf
    if mat.normal_texture is not None:
        # gipipe_normalmap (normalmap.py: the view never picks the normal) decodes 2 x - 1 from
        # the texture: store (value + 1) / 2 of the USD value (image * scale + bias). Its frame:
        # (dp/du made orthogonal to n, n x that, n). Around twosided, so a back face shades
        # with the mapped normal reversed.

        register()
        encoded = _texture_dict(mat.normal_texture, signed=True)
        bsdf = {"type": PLUGIN, "normalmap": encoded, "bsdf": bsdf}
    if mat.cutout:   # opacity 0 or 1 (thresholded), so the mask is present or absent
        mask = mat.cutout_mask()
        opacity = 0.0 if mask is None else {
            "type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(mask[..., None])),
            "raw": True, "filter_type": "nearest",
            "wrap_mode": _WRAP.get(mat.opacity_texture.wrap_s, "repeat")}
        bsdf = {"type": "mask", "opacity": opacity, "bsdf": bsdf}
    elif mat.partially_transparent:   # presence: rays stop with probability opacity
        from gipipe.backends.mitsuba import presence  # noqa: F401 (registers the plugin)

        image = mat.opacity_image()
        opacity = {"type": "uniform", "value": float(np.clip(mat.opacity, 0.0, 1.0))} \
            if image is None else {
            "type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(image[..., None])),
            "raw": True, "filter_type": "bilinear",
            "wrap_mode": _WRAP.get(mat.opacity_texture.wrap_s, "repeat")}
        bsdf = {"type": "gipipe_presence", "opacity": opacity, "bsdf": bsdf}
    return bsdf


# --------------------------------------------------------------------------------------------
# Lights (from the Light records only; gipipe.scene.lights owns the units)
# --------------------------------------------------------------------------------------------

_BLACK = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}


def _frame_matrix(axis_u, axis_v, normal, position, centre, scale) -> np.ndarray:
    """(4, 4) Mitsuba to_world for a rectangle/disk: local x, y -> the half-extent vectors, local
    +Z (the emitting side in Mitsuba) -> ``normal``. Columns v, u keep it right-handed when u x v
    points against the normal, as it does for UsdLux lights (they emit along local -Z)."""
    u = np.asarray(axis_u, np.float64) / scale
    v = np.asarray(axis_v, np.float64) / scale
    n = np.asarray(normal, np.float64)
    m = np.eye(4)
    if np.dot(np.cross(u, v), n) < 0:
        u, v = v, u
    m[:3, 0], m[:3, 1], m[:3, 2] = u, v, n * float(np.sqrt(np.linalg.norm(u) * np.linalg.norm(v)))
    m[:3, 3] = (np.asarray(position, np.float64) - centre) / scale
    return m


def _rect_texture(light, to_world: np.ndarray) -> dict:
    """A RectLight's texture (`gipipe.scene.lights.Light.texture`, times its mean radiance) as the
    bitmap of its Mitsuba rectangle. Mitsuba's rectangle has uv = (local x + 1, local y + 1) / 2
    and a bitmap's row j at v = (j + 0.5) / H; USD's st runs along the light's +X (axis_u) and
    +Y (axis_v) with the file's row 0 at t = 1. So the rows are flipped, and transposed where
    `_frame_matrix` put axis_v on local x (to keep the frame right-handed)."""
    import mitsuba as mi

    rgb = np.asarray(light.texture, np.float64)[::-1] * np.asarray(light.radiance, np.float64)
    u = np.asarray(light.axis_u, np.float64)
    if abs(float(np.dot(to_world[:3, 0], u))) < abs(float(np.dot(to_world[:3, 1], u))):
        rgb = rgb.transpose(1, 0, 2)          # local x is axis_v: Mitsuba's u is USD's t
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(rgb, np.float32)),
            "raw": True, "filter_type": "bilinear", "wrap_mode": "clamp"}


def _light_dict(light, centre, scale, warnings) -> dict | None:
    import mitsuba as mi

    t = light.type
    if t == "distant":
        if light.angle_deg > 0:
            warnings.append(f"{light.path}: DistantLight angle {light.angle_deg:g} deg rendered as "
                            "a delta light with the same irradiance")
        return {"type": "directional", "direction": [float(x) for x in light.normal],
                "irradiance": _rgb(light.irradiance)}
    if t == "point":
        return {"type": "point", "position": [float(x) for x in (light.position - centre) / scale],
                "intensity": _rgb(np.asarray(light.intensity) / scale ** 2)}
    if t == "dome":
        if light.texture is None:
            return {"type": "constant", "radiance": _rgb(light.radiance)}
        # UsdLux's lat-long map and Mitsuba's envmap agree in the dome's own frame
        # (gipipe.scene.lights, module doc): the dome's world rotation is the envmap's to_world.
        rgb = np.asarray(light.texture, np.float32) * np.float32(light.radiance)
        m = np.eye(4)
        m[:3, :3] = light.frame
        return {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(rgb)),
                "to_world": mi.ScalarTransform4f(m.tolist())}
    if t == "sphere":
        return {"type": "sphere", "center": [float(x) for x in (light.position - centre) / scale],
                "radius": float(light.radius / scale), "bsdf": _BLACK,
                "emitter": {"type": "area", "radiance": _rgb(light.radiance)}}
    if t in ("rect", "disk"):
        m = _frame_matrix(light.axis_u, light.axis_v, light.normal, light.position, centre, scale)
        radiance = _rgb(light.radiance)
        if t == "rect" and light.texture is not None:
            radiance = _rect_texture(light, m)
        return {"type": "rectangle" if t == "rect" else "disk",
                "to_world": mi.ScalarTransform4f(m.tolist()), "bsdf": _BLACK,
                "emitter": {"type": "area", "radiance": radiance}}
    warnings.append(f"{light.path}: light type {t} not mapped to Mitsuba; ignored")
    return None


# --------------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------------

def build_sensor(camera, centre, scale, resolution=None) -> dict:
    """The Mitsuba sensor dict for a `gipipe.scene.camera.Camera` in the (centre, scale) frame.

    Pixel (i, j) of the film is pixel (i, j) of the camera: same window, same grid, box filter.
    The sensor sits at the camera's rigid `Camera.frame` (`gipipe.scene.camera.camera_frame` owns
    what a scale in the camera transform means), with the clipping range and window as authored.
    """
    import mitsuba as mi

    w, h = resolution or camera.resolution
    left, right, bottom, top = camera.window
    width, height = right - left, top - bottom
    cx, cy = 0.5 * (left + right), 0.5 * (bottom + top)
    frame = camera.frame
    rot = frame[:3, :3]
    to_world = np.eye(4)
    to_world[:3, 3] = (frame[:3, 3] - centre) / scale
    film = {"type": "hdrfilm", "width": int(w), "height": int(h), "pixel_format": "rgb",
            "rfilter": {"type": "box"}, "sample_border": False}
    if camera.projection == "perspective":
        to_world[:3, :3] = rot @ _USD_TO_MITSUBA_CAMERA
        # Mitsuba's principal point offsets are fractions of the film, +x to the image right
        # and +y to the image bottom (measured: see tests/test_reference_translate.py).
        return {"type": "perspective", "fov_axis": "x",
                "fov": float(np.degrees(2.0 * np.arctan(0.5 * width))),
                "principal_point_offset_x": float(cx / width),
                "principal_point_offset_y": float(-cy / height),
                "near_clip": float(camera.near / scale),
                "far_clip": float(camera.far / scale),
                "to_world": mi.ScalarTransform4f(to_world.tolist()), "film": film}
    # Orthographic: Mitsuba maps x in [-1, 1] (and y in [-h/w, h/w]) through to_world.
    half = 0.5 * width / scale
    offset = rot @ np.array([cx, cy, 0.0]) / scale
    to_world[:3, 3] += offset
    to_world[:3, :3] = rot @ _USD_TO_MITSUBA_CAMERA @ np.diag([half, half, 1.0])
    return {"type": "orthographic", "near_clip": float(camera.near / scale),
            "far_clip": float(camera.far / scale),
            "to_world": mi.ScalarTransform4f(to_world.tolist()), "film": film}
