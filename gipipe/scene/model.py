"""The scene model: the records `load_stage` produces and every backend reads (docs/scene-model.md).

Geometry is *corner-expanded*: triangle ``t`` of a mesh is corners ``3t, 3t+1, 3t+2`` of its
per-corner arrays, so faceVarying primvars, per-corner normals and UV seams need no special case
and every backend can draw or trace the arrays as they are. ``point_ids`` keeps the welded
connectivity (the source point of each corner) for tools that need it (UV unwrapping, seams).

Mesh geometry is stored in the mesh's own space with one local-to-world transform per instance
(instanceable prims and PointInstancers share one copy); `Scene.triangles()` flattens everything
to world space once and caches it. World positions are float64: backends recentre (and rescale)
before casting to float32, so a scene 1e5 sizes from the origin keeps its precision.

Matrix convention: numpy float64, column vectors (``p' = M @ [p, 1]``); Gf matrices, which are
row-vector, are transposed on read.

Nothing here reads USD: the loader (`gipipe.scene.loader`) fills these records.
"""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from gipipe.scene.camera import Camera
from gipipe.scene.effects import EffectPlan
from gipipe.scene.lights import Light
from gipipe.scene.world import Triangles, flatten_meshes  # noqa: F401  (Triangles: re-exported)


@dataclass(frozen=True, eq=False)
class Texture:
    """A UsdUVTexture read with OpenImageIO.

    image: (h, w, c) float32, linear (sRGB-decoded when the source is sRGB), row 0 = top of the
    file, which is v = 1 in USD's st convention. value = image * scale + bias, channel-wise.
    """

    path: str
    image: np.ndarray
    scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    bias: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    wrap_s: str = "repeat"           # "repeat" | "mirror" | "clamp" | "black"
    wrap_t: str = "repeat"
    uv_primvar: str = "st"
    output: str = "rgb"              # which output of the texture is connected: rgb, r, g, b, a

    @cached_property
    def mean_rgb(self) -> np.ndarray:
        """(3,) mean value, for backends that cannot sample textures."""
        img = self.image
        rgb = img[..., :3] if img.shape[2] >= 3 else np.repeat(img[..., :1], 3, axis=2)
        mean = rgb.reshape(-1, 3).mean(axis=0) * np.array(self.scale[:3]) + np.array(self.bias[:3])
        if self.output in ("r", "g", "b"):
            mean = np.full(3, mean["rgb".index(self.output)])
        return mean


@dataclass(frozen=True, eq=False)
class Material:
    """UsdPreviewSurface parameters (constant values; textures where connected).

    diffuse, emission: (3,) linear RGB; emission is radiance [W / (sr unit^2)].
    """

    path: str
    diffuse: np.ndarray = field(default_factory=lambda: np.full(3, 0.18))
    emission: np.ndarray = field(default_factory=lambda: np.zeros(3))
    roughness: float = 0.5
    metallic: float = 0.0
    opacity: float = 1.0
    diffuse_texture: Texture | None = None
    emission_texture: Texture | None = None
    opacity_texture: Texture | None = None   # usually a texture's alpha ("a" output)
    opacity_threshold: float = 0.0           # > 0: a cutout, see `cutout`
    # A tangent-space normal map (UsdPreviewSurface ``normal``): value = image * scale + bias,
    # (x, y, z) along (dp/du, n x dp/du, n); every shading backend perturbs the normal with it.
    normal_texture: Texture | None = None
    # ((input name, primvar name), ...) of inputs a UsdPrimvarReader feeds: the loader resolves
    # them per bound mesh into a copy of this material (empty on every material a mesh uses).
    primvar_inputs: tuple = ()

    @property
    def cutout(self) -> bool:
        """UsdPreviewSurface's opacityThreshold > 0: the surface is present where opacity >=
        the threshold and absent (rays and pixels pass through) elsewhere; threshold 0 is
        partial transparency instead (`partially_transparent`). Every backend honours it
        (discard in GL, a mask BSDF and pass-through ray casts in Mitsuba)."""
        return self.opacity_threshold > 0 and (self.opacity_texture is not None
                                               or self.opacity < self.opacity_threshold)

    @cached_property
    def partially_transparent(self) -> bool:
        """opacityThreshold 0 and an opacity below 1 somewhere (a constant, or a texture, often
        an RGBA texture's alpha): UsdPreviewSurface's partial transparency. Rendered as
        presence (stochastic transparency): a ray meeting the surface stops there with
        probability ``opacity`` and passes on otherwise, whatever it is (camera, AO, shadow,
        bounce), so the expected result is the opacity-weighted blend; docs/reference.md.
        Cached: it reads every texel of the opacity texture."""
        if self.opacity_threshold > 0:
            return False
        if self.opacity_texture is None:
            return self.opacity < 1.0
        return bool(np.any(self.opacity_image() < 1.0))

    def opacity_image(self) -> np.ndarray | None:
        """(h, w) float32 opacity of the opacity texture (its connected channel, scale and bias
        applied), clipped to [0, 1]; row 0 = top of the file (as `Texture.image`); None without
        an opacity texture. A texture without the alpha it is read through reads 1."""
        tex = self.opacity_texture
        if tex is None:
            return None
        img = np.asarray(tex.image, np.float64)
        channel = {"r": 0, "g": 1, "b": 2, "a": 3}.get(tex.output, 0)
        if channel >= img.shape[2]:
            channel = img.shape[2] - 1 if tex.output == "a" and img.shape[2] in (2, 4) else 0
        if tex.output == "a" and img.shape[2] not in (2, 4):
            value = np.ones(img.shape[:2])        # no alpha channel: alpha reads 1
        else:
            value = img[..., channel]
        value = value * tex.scale[min(channel, 3)] + tex.bias[min(channel, 3)]
        return np.clip(value, 0.0, 1.0).astype(np.float32)

    def cutout_mask(self) -> np.ndarray | None:
        """(h, w) float32 1 where the opacity texture passes the threshold, else 0; row 0 =
        top of the file (as `Texture.image`); None without an opacity texture."""
        value = self.opacity_image()
        if value is None:
            return None
        return (value >= self.opacity_threshold).astype(np.float32)

    @property
    def emits(self) -> bool:
        return bool(np.any(self.emission > 0) or self.emission_texture is not None)


@dataclass(frozen=True, eq=False)
class Mesh:
    """One mesh (or tessellated gprim) and its instances. T triangles, K instances.

    points: (P, 3) float64 points in the mesh's own space, which the corners index
    (``point_ids``); positions: (3T, 3) float64 corner positions, ``points[point_ids]``;
    normals: (3T, 3) float32 unit shading normals, own space: ``corner_normals``, or for a
    flat-shaded mesh (no authored normals, subdivisionScheme none) its ``face_normals`` (T, 3)
    repeated. positions and normals are made when first asked for: `Scene.triangles()`
    transforms points and face normals, then expands, so loading never expands them.
    uv, uv1: (3T, 2) float32 or None: the primvar the material's textures read
    (`Texture.uv_primvar`, ``primvars:st`` by default) / the lightmap set;
    point_ids: (3T,) int32 source point of each corner; face_ids: (T,) int32 source face;
    transforms: (K, 4, 4) float64 own-to-world per instance; instance_paths: K prim paths.
    """

    path: str
    points: np.ndarray
    corner_normals: np.ndarray | None
    point_ids: np.ndarray
    face_ids: np.ndarray
    material: int
    transforms: np.ndarray
    instance_paths: tuple[str, ...]
    uv: np.ndarray | None = None
    uv1: np.ndarray | None = None
    double_sided: bool = False
    light_radiance: np.ndarray | None = None  # (3,) when the mesh is a UsdLux MeshLightAPI light
    used_points: np.ndarray | None = None     # (P, 3) float64 distinct points in use (bounds)
    local_bounds: np.ndarray | None = None    # (2, 3) min / max of used_points (None: of points)
    face_normals: np.ndarray | None = None    # (T, 3) float32, when corner_normals is None

    @cached_property
    def positions(self) -> np.ndarray:
        return self.points[self.point_ids]

    @cached_property
    def normals(self) -> np.ndarray:
        if self.corner_normals is not None:
            return self.corner_normals
        return repeat_per_corner(self.face_normals)

    @property
    def triangle_count(self) -> int:
        return len(self.point_ids) // 3

    @property
    def instance_count(self) -> int:
        return len(self.transforms)


@dataclass(frozen=True)
class StageSettings:
    """gipipe's attributes on the RenderSettings prim (``gipipe:*``), plus where they came from.

    attributes: every authored ``gipipe:*`` attribute, name -> Python value.
    """

    prim: str | None = None
    attributes: dict = field(default_factory=dict)
    ao_radius: float = 1.0
    ao_radius_authored: bool = False

    def get(self, name: str, default=None):
        return self.attributes.get(name, default)


@dataclass(eq=False)
class Scene:
    """A loaded stage. ``name`` is the file stem (used in output paths)."""

    path: Path
    name: str
    meshes: list[Mesh]
    materials: list[Material]
    lights: list[Light]
    # Always a Camera for a stage loaded to render (the default). Only
    # ``load_stage(..., require_camera=False)`` (``gipipe info``/``preview``) may leave it None.
    camera: Camera | None
    settings: StageSettings
    effects: EffectPlan
    meters_per_unit: float
    up_axis: str
    time: float | None
    bounds: np.ndarray                    # (2, 3) float64 world-space min / max
    warnings: list[str] = field(default_factory=list)
    dependencies: tuple[str, ...] = ()    # every layer / asset file the composed stage read
    # The stage animates a light or a shadow caster (`gipipe.shot.animates_shadows`): shadow
    # maps are then a per-frame cost; otherwise one render serves every frame of the shot.
    animates_shadows: bool = False

    @property
    def triangle_count(self) -> int:
        """Triangles with instances counted."""
        return int(sum(m.triangle_count * m.instance_count for m in self.meshes))

    @property
    def instance_count(self) -> int:
        """Mesh instances beyond the first of each mesh (0 for a scene without instancing)."""
        return int(sum(m.instance_count - 1 for m in self.meshes))

    @property
    def ao_radius(self) -> float:
        return self.settings.ao_radius

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.bounds[1] - self.bounds[0]))

    def triangles(self) -> Triangles:
        """World-space geometry of every instance, computed once (see `Triangles`)."""
        if getattr(self, "_triangles", None) is None:
            self._triangles = flatten_meshes(self.meshes)
        return self._triangles

    def digest(self) -> str:
        """Content hash of everything a backend reads: every field of the records it consumes
        (this Scene, its Mesh / Material / Texture / Light / Camera / StageSettings / EffectPlan
        records, recursively), walked generically by `_digest_update` so that a field added to
        any record is covered the day it is added. Left out (`DIGEST_SKIPS`) are names and
        bookkeeping that change no pixel: file and prim paths, warnings, the time code (its
        effect is already in the geometry), the plan's reasons."""
        h = hashlib.sha256()
        _digest_update(h, self)
        return h.hexdigest()


# Fields `Scene.digest` leaves out, by name on any record, with why: nothing a backend renders
# depends on them (a stage saved under another name, or with renamed prims, hits the cache).
DIGEST_SKIPS = frozenset({
    "path",             # file / prim / texture file path (the texture's pixels are hashed)
    "name",             # the stage's file stem
    "instance_paths",   # prim paths of instances (their transforms are hashed)
    "warnings",         # diagnostics
    "dependencies",     # the layer files read (their content is what is hashed)
    "time",             # the time code: the geometry and camera sampled at it are hashed
    "reasons",          # EffectPlan: why each effect is in the plan (text for the log)
    "source",           # EffectPlan: authored or inferred (the requested set is hashed)
    "prim",             # StageSettings: the RenderSettings prim path
    "animates_shadows",  # whether shadow maps may change over the shot (only how their time
                         # is reported: the geometry and lights at the time code are hashed)
})


def _digest_update(h, value) -> None:
    """Feed ``value`` into hash ``h``: dataclass records field by field (type and field names
    included, `DIGEST_SKIPS` left out), arrays with dtype and shape, containers in order (sets
    and dict keys sorted), USD values by repr. Any other type is an error, so nothing is
    skipped silently."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        h.update(type(value).__name__.encode())
        for f in dataclasses.fields(value):
            if f.name not in DIGEST_SKIPS:
                h.update(f"|{f.name}=".encode())
                _digest_update(h, getattr(value, f.name))
    elif isinstance(value, np.ndarray):
        array = np.ascontiguousarray(value)
        h.update(f"nd{array.dtype.str}{array.shape}".encode())
        h.update(array.tobytes())
    elif isinstance(value, (list, tuple)):
        h.update(f"{type(value).__name__}{len(value)}[".encode())
        for item in value:
            _digest_update(h, item)
        h.update(b"]")
    elif isinstance(value, (set, frozenset)):
        h.update(repr(sorted(repr(v) for v in value)).encode())
    elif isinstance(value, dict):
        h.update(f"dict{len(value)}{{".encode())
        for key in sorted(value, key=repr):
            h.update(repr(key).encode())
            _digest_update(h, value[key])
        h.update(b"}")
    elif value is None or isinstance(value, (bool, int, float, str, np.generic)):
        h.update(f"{type(value).__name__}:{value!r}".encode())
    elif type(value).__module__.startswith("pxr"):
        # A USD value as authored in a gipipe:* attribute (Gf vector, Sdf.AssetPath, ...):
        # its repr spells the whole value.
        h.update(f"{type(value).__name__}:{value!r}".encode())
    else:
        raise TypeError(f"Scene.digest: cannot hash a {type(value).__name__}; teach "
                        "_digest_update about it (or add the field to DIGEST_SKIPS)")


def repeat_per_corner(values: np.ndarray) -> np.ndarray:
    """(T, c) per-triangle values -> (3T, c), each repeated for the triangle's three corners
    (filled per component: twice as fast as np.repeat)."""
    out = np.empty((len(values), 3, values.shape[1]), values.dtype)
    for c in range(values.shape[1]):
        out[:, :, c] = values[:, c][:, None]
    return out.reshape(-1, values.shape[1])
