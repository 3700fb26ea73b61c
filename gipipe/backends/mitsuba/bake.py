"""``bake``: lightmaps baked with Mitsuba 3, rendered in moderngl the way an engine uses them.

Game engines precompute lighting of static geometry into lightmaps (Unity's Progressive
Lightmapper, Unreal's Lightmass, Blender's Cycles bake). This backend does the same with
Mitsuba's vectorised ray casting, then draws the camera view with the lightmaps bound (bilinear),
so baked GI is scored exactly like the real-time approximations. docs/bake.md is the manual.

Per texel of the atlas (`gipipe.backends.mitsuba.atlas`), all texels x samples in one Dr.Jit
wavefront per batch (no Python loop over texels):

    ao                   fraction of cosine-weighted rays of length ``ao_radius`` that escape
                         (`gipipe.scene.effects.AO_DEFINITION`; 1 = unoccluded), ``scene.ray_test``
    ao_back              the same about the reversed normal: the AO a back face shows (the AOV
                         contract takes AO about the normal turned towards the viewer)
    irradiance_direct    E_d = integral of L_emitted cos over the hemisphere, with shadows:
                         next-event estimation, ``scene.sample_emitter_direction`` + ray_test
    irradiance_indirect  E_i = irradiance of light that bounced 1..``bounces`` times: a cosine-
                         sampled path (weight pi for the first segment, BSDF sampling after)
                         with next-event estimation at every vertex (pbrt-v4's PathIntegrator
                         without MIS: emitters are only reached through NEE)
    direct_direction     where E_d comes from: the luminance-weighted mean of the incident
                         directions of the E_d samples (world space, length = how much of the
                         light comes from one direction, 1 for a lone sun), baked only when a
                         material has a normal map; the view re-shades E_d with it (below)
    emission             the material's emitted radiance (not lighting; kept for export)

Irradiance is what a lightmap stores because it does not depend on the receiver's albedo: the
view computes ``direct = albedo / pi * E_d`` and ``indirect = albedo / pi * E_i`` per pixel from
the G-buffer's albedo (Lambertian receivers), so changing a colour re-bakes only
``irradiance_indirect`` (the bounce light) and a texture's detail stays sharper than a texel.
Normal maps are applied to the direct term the way engines use directional lightmaps (Unity's
"directional" mode, Enlighten's dominant direction): with d the unit direct_direction and r its
length, the view shades ``E_d * lerp(1, max(n_map . d, 0) / max(n_mesh . d, 0.05), r)``, exact
for light from one direction (a sun) and the mesh irradiance where the light has no direction.

Every ray starts at the texel's point (projected onto the plane of the float32 triangle Mitsuba
holds) offset along the geometric normal with Wächter & Binder's robust offset plus the bound on
the triangle's vertex rounding (`gipipe.backends.mitsuba.rays`), in the recentred, rescaled
Mitsuba space of `gipipe.backends.mitsuba.translate`, so a stage at scale 1e-4 or 1e4, or far
from the origin, bakes like one at unit scale.

Settings: `BakeSettings` (presets low / medium / high / ultra, ``default`` = medium), each field
declared once with its unit, range and meaning; docs/settings.md is the table, generated from
the declarations. Stage attributes ``gipipe:bake:<camelCaseName>`` on the RenderSettings prim set
the field of the same name (``gipipe:bake:aoSamples`` -> ao_samples); ``gipipe:bake:uvPrimvar``
names the lightmap UV primvar (read by `gipipe.scene`). CLI ``--set`` wins over the stage, the
stage over the preset.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gipipe.backends.base import (Backend, ContractProfile, RenderResult, Settings,
                                  ao_radius_setting, require_ray_tracing, setting)
from gipipe.backends.gl.context import PassTimer, bind_textures, get_context, load_program
from gipipe.backends.gl.gbuffer import (cutout_samplers, read_texture, render_gbuffer, rigid_camera,
                                        rigid_view_from_world, scene_geometry)
from gipipe.backends.mitsuba import atlas as atlas_mod
from gipipe.backends.mitsuba.atlas import LightmapAtlas
from gipipe.backends.mitsuba.translate import build_mitsuba_scene
from gipipe.errors import GipipeError
from gipipe.io.aovs import variance_layer
from gipipe.io.atomic import atomic_path
from gipipe.io.exr import read_layers, write_layers
from gipipe.io.outputs import safe_name
from gipipe.jobs import job_key
from gipipe.scene.lightshapes import SHAPED_LIGHT_TYPES

BAKE_VERSION = 12             # bump when a change alters baked values (invalidates caches);
                              # 3: the camera-relative Mitsuba frame (translate.py);
                              # 4: xatlas sees each mesh instance in its own frame (atlas.py)
                              # 5: ray offsets bounded by the triangle's vertex rounding, shadow
                              #    rays 1e-3 of their length short of a light (rays.py)
                              # 6: cutouts pass rays through, emitters with shared UVs, dome
                              #    textures, instanced atlases (chart layouts shared)
                              # 7: the reference's MIS weight (estimators.mis_weight, ratio
                              #    form): irradiance moves by float rounding (<= 6e-8)
                              # 8: normal-mapped surfaces reflect bounce light with
                              #    gipipe_normalmap (normalmap.py), not Mitsuba's normalmap
                              # 9: Embree's robust (watertight) intersection (translate.py):
                              #    texels move by float rounding (mean relative 1e-8)
                              # 10: lights of zero power left out, an emitting mesh's BSDF
                              #    textures read at its own st (translate.py)
                              # 11: cut-outs asked of each scene, never answered by an
                              #    earlier scene's reused id (cutouts.py)
                              # 12: bounce and shadow rays from a bounce hit leave from
                              #    the segment it arrived along (creases, rays.py)
                              # 13: texel points kept off their triangle's edges by their rays'
                              #    offset reach (creases, rays.py: texel points)
MAX_BOUNCES = 4
# Dr.Jit bytes per lane (texel x sample): each kernel is fused (rays, BSDFs and emitters stay in
# registers), so what is materialised per lane is the sample value and its square before the
# per-texel block sums, 32 bytes for RGB; doubled for headroom. Measured on the Cornell box
# (4-bounce indirect kernel): peak RSS +43 MB at 0.2M lanes per batch, +50 MB at 1.7M.
BYTES_PER_LANE = 64
CHANNELS = ("ao", "ao_back", "irradiance_direct", "direct_direction", "irradiance_indirect",
            "emission")
# The view divides by n_mesh . d (the mesh normal against the dominant direction); below this
# the light grazes the mesh and the ratio would amplify noise (Unity clamps at 1e-4 of a
# half-Lambert term instead; 0.05 keeps the factor <= 20).
MIN_DIRECTION_COSINE = 0.05


@dataclass(frozen=True)
class BakeSettings(Settings):
    """Settings of the `bake` backend (docs/settings.md: the table; docs/bake.md: what each
    costs)."""

    texels_per_diagonal: float = setting(128.0, unit="texels", range="(0, inf)",
                                         doc="texel density per bounding-box diagonal, used "
                                             "when texels_per_unit is 0")
    texels_per_unit: float = setting(0.0, unit="texels per world unit", range="[0, inf)",
                                     doc="texel density; 0 = derived from texels_per_diagonal")
    max_atlas_size: int = setting(2048, unit="texels", range="[16, 16384]",
                                  doc="atlas cap per side; the density is lowered to fit")
    padding: int = setting(4, unit="texels", range="[0, inf)", doc="between charts")
    # Blender's default.
    margin: int = setting(16, unit="texels", range="[0, inf)", doc="dilation rings")
    ao_samples: int = setting(1024, unit="rays per texel", range="[1, inf)",
                              doc="cosine-weighted AO rays")
    light_samples: int = setting(128, unit="samples per texel", range="[1, inf)",
                                 doc="emitter samples for irradiance_direct")
    indirect_samples: int = setting(128, unit="paths per texel", range="[1, inf)",
                                    doc="paths for irradiance_indirect")
    bounces: int = setting(3, range=f"[0, {MAX_BOUNCES}]",
                           doc="indirect bounces; 0 = no indirect light")
    ao_radius: float = ao_radius_setting()
    seed: int = setting(0, range="[0, inf)", role="seed", doc="sampler seed")
    memory_budget_mb: float = setting(256.0, unit="MiB", range="(0, inf)",
                                      doc="Dr.Jit memory for one batch of texels x samples")
    output_dir: str = setting("", stage=False, doc="DIR of the output contract: lightmaps are "
                              "cached in DIR/<stage>/bake/<preset>/lightmaps; \"\" = in this "
                              "process only")
    preset: str = setting("default", stage=False, role="preset",
                          doc="the preset these settings came from (names the lightmap folder)")
    frames: int = setting(3, unit="frames", range="[1, inf)", preset=False,
                          doc="view frames rendered; per-frame timings are their median")
    denoise: str = setting("off", choices=("off", "bilateral"),
                           doc="texel-space denoising of ao / irradiance: bilateral = "
                               "edge-aware (atlas.denoise)")


PRESETS = {
    "low": {"texels_per_diagonal": 64.0, "ao_samples": 256, "light_samples": 32,
            "indirect_samples": 32, "bounces": 1},
    "medium": {"texels_per_diagonal": 128.0, "ao_samples": 1024, "light_samples": 128,
               "indirect_samples": 128, "bounces": 3},
    "high": {"texels_per_diagonal": 256.0, "ao_samples": 2048, "light_samples": 256,
             "indirect_samples": 256, "bounces": 4},
    "ultra": {"texels_per_diagonal": 512.0, "ao_samples": 4096, "light_samples": 1024,
              "indirect_samples": 1024, "bounces": 4},
}
PRESETS["default"] = dict(PRESETS["medium"])


# --------------------------------------------------------------------------------------------
# Lightmaps: the baked result, its cache keys and its files
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)
class Lightmap:
    """One baked channel. values: (H, W) or (H, W, 3) float32, dilated; variance: same shape,
    variance of each texel's Monte Carlo mean (None for emission); key: content hash."""

    name: str
    values: np.ndarray
    variance: np.ndarray | None
    key: str
    bake_ms: float
    samples: int
    cached: bool = False        # True when read from the cache instead of baked this run
    rays: int = 0               # ray casts issued (lanes; masked-off lanes included)


@dataclass(eq=False)
class Lightmaps:
    """The atlas and the baked channels. coverage: (H, W) bool, filled after dilation."""

    atlas: object
    channels: dict[str, Lightmap]
    coverage: np.ndarray
    folder: Path | None = None
    atlas_ms: float = 0.0
    log: list[str] = field(default_factory=list)

    @property
    def bake_ms(self) -> float:
        """One-off cost of producing these lightmaps (atlas + every channel), as first baked."""
        return self.atlas_ms + sum(c.bake_ms for c in self.channels.values())

    @property
    def baked_now(self) -> list[str]:
        return [name for name, c in self.channels.items() if not c.cached]


def _hash(*parts) -> str:
    """The content key of a channel or the atlas (`gipipe.jobs.job_key`, with BAKE_VERSION)."""

    return job_key(bake=list(parts))[:32]


def _geometry_key(scene, s: BakeSettings, texels_per_unit: float) -> str:
    parts: list = [BAKE_VERSION, "atlas", texels_per_unit, s.max_atlas_size, s.padding]
    for m in scene.meshes:
        parts += [m.points, m.corner_normals, m.face_normals, m.transforms, m.point_ids,
                  m.uv1 if m.uv1 is not None else "no-uv1", m.double_sided]
    return _hash(*parts)


def _lights_key(scene) -> str:
    parts: list = []
    for light in scene.lights:
        parts += [light.describe(), light.type, light.mesh_index, light.radius, light.angle_deg,
                  np.asarray(light.position, float), np.asarray(light.normal, float),
                  np.asarray(light.axis_u, float), np.asarray(light.axis_v, float)]
        if light.texture is not None:     # a dome's or rect light's texture
            parts += [light.texture]
    for mat in scene.materials:       # emissive materials are lights; their textures too
        parts += [mat.emission.tolist()]
        if mat.emission_texture is not None:
            parts += [mat.emission_texture.image]
    return _hash(*parts)


def _light_shapes_key(scene) -> str:
    """The geometry of the sphere / rect / disk lights: it occludes AO rays (not their power)."""

    parts: list = []
    for light in scene.lights:
        if light.type in SHAPED_LIGHT_TYPES:
            parts += [light.type, light.radius, np.asarray(light.position, float),
                      np.asarray(light.normal, float), np.asarray(light.axis_u, float),
                      np.asarray(light.axis_v, float)]
    return _hash(*parts)


def _cutouts_key(scene) -> str:
    """Which surfaces are cut out where (opacityThreshold), and how opaque partially opaque
    ones are: rays pass through them, so every channel that casts rays depends on it."""
    parts: list = []
    for index, mat in enumerate(scene.materials):
        if mat.cutout:
            mask = mat.cutout_mask()
            parts += [index, mask if mask is not None else "cut everywhere",
                      mat.opacity_texture.wrap_s if mat.opacity_texture else ""]
        elif mat.partially_transparent:
            image = mat.opacity_image()
            parts += [index, "partial", image if image is not None else mat.opacity,
                      mat.opacity_texture.wrap_s if mat.opacity_texture else ""]
    if not parts:
        return ""                     # keys of scenes without cutouts stay as they were
    return _hash(*parts, [m.material for m in scene.meshes])


def _materials_key(scene) -> str:
    parts: list = []
    for mat in scene.materials:
        parts += [mat.diffuse.tolist(), mat.roughness, mat.metallic, mat.opacity]
        if mat.diffuse_texture is not None:
            t = mat.diffuse_texture
            parts += [t.image, t.scale, t.bias, t.wrap_s, t.wrap_t, t.output]
    parts += [[m.material for m in scene.meshes]]
    return _hash(*parts)


def channel_keys(scene, s: BakeSettings, atlas_key: str, ao_radius: float) -> dict[str, str]:
    """The content hash of each channel: exactly what can change its values (docs/bake.md).

    ao, ao_back: geometry (light shapes included) + atlas + AO radius + samples. irradiance_direct: geometry + atlas + lights
    (emissive materials included) + samples; not the receivers' colours. irradiance_indirect:
    that + every material (bounce light depends on every surface's albedo) + bounces.
    emission: atlas + materials' emission.
    """
    lights = _lights_key(scene) + _cutouts_key(scene)
    shapes = _light_shapes_key(scene) + _cutouts_key(scene)
    return {
        "ao": _hash(atlas_key, "ao", shapes, ao_radius, s.ao_samples, s.seed, s.denoise),
        "ao_back": _hash(atlas_key, "ao_back", shapes, ao_radius, s.ao_samples, s.seed,
                         s.denoise),
        "irradiance_direct": _hash(atlas_key, "direct", lights, s.light_samples, s.seed,
                                   s.denoise),
        "direct_direction": _hash(atlas_key, "direct_direction", lights, s.light_samples, s.seed,
                                  s.denoise),
        "irradiance_indirect": _hash(atlas_key, "indirect", lights, _materials_key(scene),
                                     s.indirect_samples, s.bounces, s.seed, s.denoise),
        "emission": _hash(atlas_key, "emission", lights, [m.material for m in scene.meshes]),
    }


_memory_cache: dict[str, object] = {}   # key -> Lightmap / atlas, for this process


def lightmap_folder(output_dir: str, stage: str, preset: str) -> Path:

    return Path(output_dir) / safe_name(stage) / "bake" / safe_name(preset) / "lightmaps"


def _write_channel(folder: Path, lm: Lightmap) -> None:

    layers = {lm.name: lm.values[::-1]}           # file row 0 = v = 1 (USD st convention)
    if lm.variance is not None:
        layers[variance_layer(lm.name)] = lm.variance[::-1]
    write_layers(folder / f"{lm.name}.exr", layers,
                 {"gipipe:bake:key": lm.key, "gipipe:bake:ms": f"{lm.bake_ms:.3f}",
                  "gipipe:bake:samples": str(lm.samples), "gipipe:bake:rays": str(lm.rays),
                  "gipipe:bake:version": str(BAKE_VERSION)})


def _read_channel(folder: Path, name: str, key: str) -> Lightmap | None:

    path = folder / f"{name}.exr"
    if not path.is_file():
        return None
    try:
        layers, meta = read_layers(path)
    except OSError:
        return None
    if meta.get("gipipe:bake:key") != key or name not in layers:
        return None
    var = layers.get(variance_layer(name))
    return Lightmap(name, np.ascontiguousarray(layers[name][::-1]),
                    None if var is None else np.ascontiguousarray(var[::-1]), key,
                    float(meta.get("gipipe:bake:ms", 0.0)), int(meta.get("gipipe:bake:samples", 0)),
                    cached=True, rays=int(meta.get("gipipe:bake:rays", 0)))


def _write_atlas(folder: Path, atlas, key: str, atlas_ms: float) -> None:

    with atomic_path(folder / "atlas.npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, key=key, uv=atlas.uv, texel_triangle=atlas.texel_triangle,
                                texel_position=atlas.texel_position,
                                texel_normal=atlas.texel_normal,
                                texel_face_normal=atlas.texel_face_normal,
                                meta=json.dumps({"texels_per_unit": atlas.texels_per_unit,
                                                 "source": atlas.source, "padding": atlas.padding,
                                                 "chart_count": atlas.chart_count,
                                                 "notes": atlas.notes, "ms": atlas_ms}))


def _read_atlas(folder: Path, key: str):

    path = folder / "atlas.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            if str(data["key"]) != key:
                return None
            meta = json.loads(str(data["meta"]))
            tri = data["texel_triangle"]
            atlas = LightmapAtlas(int(tri.shape[1]), int(tri.shape[0]), data["uv"], tri,
                                  data["texel_position"], data["texel_normal"],
                                  data["texel_face_normal"], float(meta["texels_per_unit"]),
                                  meta["source"], int(meta["padding"]), int(meta["chart_count"]),
                                  list(meta["notes"]))
            return atlas, float(meta.get("ms", 0.0))
    except (OSError, KeyError, ValueError):
        return None


# --------------------------------------------------------------------------------------------
# Baking with Mitsuba (vectorised over texels x samples)
# --------------------------------------------------------------------------------------------

def effective_texels_per_unit(scene, s: BakeSettings) -> float:
    if s.texels_per_unit > 0:
        return float(s.texels_per_unit)
    return float(s.texels_per_diagonal / max(scene.diagonal, 1e-300))


def rays_per_sample(channel: str, s: BakeSettings) -> int:
    """Ray casts per texel sample: ao 1 (ray_test); irradiance_direct 2 (shadow + cosine ray);
    irradiance_indirect 1 + 2 per bounce (shadow + BSDF ray); emission 0."""
    return {"ao": 1, "ao_back": 1, "irradiance_direct": 2, "direct_direction": 2,
            "irradiance_indirect": (1 + 2 * s.bounces) if s.bounces else 0}.get(channel, 0)


def _batch_texels(samples: int, budget_mb: float) -> int:
    return max(1, int(budget_mb * 2**20 / BYTES_PER_LANE) // max(samples, 1))


# Rec. 709 luminance weights (Mitsuba's mi.luminance), for the direct light's mean direction.
_LUMINANCE = np.array([0.212671, 0.715160, 0.072169])


class _TexelBaker:
    """Bakes channels of one atlas. Holds the Mitsuba scenes (built once) and the texel list."""

    def __init__(self, scene, atlas, settings: BakeSettings, ao_radius: float):
        self.scene, self.atlas, self.s, self.ao_radius = scene, atlas, settings, ao_radius
        filled = atlas.filled
        self.rows, self.cols = np.nonzero(filled)
        self._translated: dict[bool, object] = {}
        self._direct: tuple | None = None    # (E_d mean, variance, direction): one kernel run
        # Where E_d comes from is only needed (and reduced) when a normal map re-shades it.
        self.directional = any(m.normal_texture is not None for m in scene.materials)
        # Emitter samples of the direct-light kernel that came back without a finite direction
        # (counted, reported in the bake's log, and given no light; see _direct_kernel).
        self.directionless_samples = 0
        self._crease_insets = None   # `atlas.crease_insets`, found when first needed

    def translated(self, with_emitters: bool):
        if with_emitters not in self._translated:

            self._translated[with_emitters] = build_mitsuba_scene(
                self.scene, with_emitters=with_emitters)
        return self._translated[with_emitters]

    def _inputs(self, ts, sl: slice):
        """Mitsuba-space points, geometric and shading normals of texels ``sl`` and the bound on
        each point's rounding error (Dr.Jit).

        The texel's world point (float64) is off its triangle's plane by a few float64 ulps of
        its world coordinates: 1e-5 AO radii for a stage at scale 1e-3 placed 6e7 from the
        origin, more than the ulp offset of a point near the camera (AO between planes read
        0.17 instead of 0.25). So the point is projected, in float64 and in the recentred frame,
        onto the plane of the float32 vertices that Mitsuba holds; what is left is the cast of
        the point to float32 (half an ulp, covered by the ulp offset). The bound passed on is
        `rays.triangle_error` of those vertices, as for a ray hit.
        """
        import mitsuba as mi

        from gipipe.backends.mitsuba.rays import (inset_texel_points, offset_reach,
                                                  triangle_error)

        r, c = self.rows[sl], self.cols[sl]
        triangle = self.atlas.texel_triangle[r, c].astype(np.int64)
        corners = self.scene.triangles().positions.reshape(-1, 3, 3)[triangle]
        vertices = [ts.to_mitsuba(corners[:, k]).astype(np.float32) for k in range(3)]
        v0, v1, v2 = (v.astype(np.float64) for v in vertices)
        plane_n = np.cross(v1 - v0, v2 - v0)
        length = np.linalg.norm(plane_n, axis=1, keepdims=True)
        # A sliver whose float32 corners are collinear has no plane: its point stays as it is.
        plane_n = np.divide(plane_n, length, out=np.zeros_like(plane_n), where=length > 0)
        p = ts.to_mitsuba(self.atlas.texel_position[r, c])
        p -= np.einsum("ij,ij->i", p - v0, plane_n)[:, None] * plane_n
        ng = self.atlas.texel_face_normal[r, c].astype(np.float32)
        ns = self.atlas.texel_normal[r, c].astype(np.float32)
        err = triangle_error(*vertices)
        # A point within its rays' offset of an edge would start them behind a wall meeting
        # that edge: such points move inside (`rays` module doc: texel points), the rest stay.
        if self._crease_insets is None:
            self._crease_insets = atlas_mod.crease_insets(self.scene.triangles().positions)
        edge_factor, corner_factor = (f[triangle] for f in self._crease_insets)
        p, _ = inset_texel_points(p, v0, v1, v2, offset_reach(p.astype(np.float32), ng, err),
                                  edge_factor, corner_factor)
        p = p.astype(np.float32)
        return (mi.Point3f(p[:, 0], p[:, 1], p[:, 2]), mi.Vector3f(ng[:, 0], ng[:, 1], ng[:, 2]),
                mi.Vector3f(ns[:, 0], ns[:, 1], ns[:, 2]),
                mi.Vector3f(err[:, 0], err[:, 1], err[:, 2]))

    def _lanes(self, n_texels: int, samples: int, first_texel: int, stream: int):
        """Per-lane texel index and an independent PCG32 stream per (texel, sample)."""
        import drjit as dr
        import mitsuba as mi

        lanes = n_texels * samples
        lane = dr.arange(mi.UInt32, lanes)
        # Opaque (not literal) constants: every batch then runs the same compiled kernel, where
        # literals would make Dr.Jit compile a new one per batch (seconds each on LLVM).
        per_texel = dr.opaque(mi.UInt32, samples)
        texel = lane // per_texel
        sample = lane - texel * per_texel
        # Seeds scrambled with TEA (as Mitsuba's independent sampler does): PCG32 streams with
        # consecutive seeds are correlated, which shows up as a too-small variance across texels.
        key = dr.opaque(mi.UInt32, (self.s.seed * 0x9E3779B9 + stream * 0x85EBCA6B) & 0xFFFFFFFF)
        v0, v1 = mi.sample_tea_32(texel + dr.opaque(mi.UInt32, first_texel), sample ^ key)
        rng = mi.PCG32(size=lanes, initstate=mi.UInt64(v0) | (mi.UInt64(v1) << 32),
                       initseq=mi.UInt64(v1) | (mi.UInt64(v0) << 32))
        return texel, rng

    @staticmethod
    def _gather(arrays, texel):
        import drjit as dr

        return tuple(dr.gather(type(a), a, texel) for a in arrays)

    def bake(self, name: str) -> tuple[np.ndarray, np.ndarray | None, int]:
        """(values (n,) or (n, 3), variance of the mean, samples) for every filled texel."""
        if name == "emission":
            return self._emission(), None, 1
        if name in ("irradiance_direct", "direct_direction"):
            # One kernel gives both: E_d and where it comes from.
            if name == "direct_direction" and not self.directional:
                self.directional, self._direct = True, None     # asked for without a normal map
            if self._direct is None:
                mean, var, samples = self._bake_kernel(self._direct_kernel,
                                                       6 if self.directional else 3,
                                                       self.s.light_samples, lit_only=True)
                luminance = mean[:, :3] @ _LUMINANCE
                direction = np.divide(mean[:, 3:], luminance[:, None],
                                      out=np.zeros_like(mean[:, 3:]),
                                      where=luminance[:, None] > 0)
                self._direct = (mean[:, :3], var[:, :3], direction, samples)
            mean, var, direction, samples = self._direct
            if name == "direct_direction":
                return direction, None, samples
            return mean, var, samples
        samples = {"ao": self.s.ao_samples, "ao_back": self.s.ao_samples,
                   "irradiance_indirect": self.s.indirect_samples}[name]
        ao = name in ("ao", "ao_back")
        kernel = {"ao": self._ao_kernel, "ao_back": self._ao_back_kernel,
                  "irradiance_indirect": self._indirect_kernel}[name]
        mean, var, samples = self._bake_kernel(kernel, 1 if ao else 3, samples, lit_only=not ao)
        if ao:
            return mean[:, 0], var[:, 0], samples
        return mean, var, samples

    def _bake_kernel(self, kernel, channels: int, samples: int, lit_only: bool):
        """(mean, variance of the mean, samples), (n, channels) float64, of ``kernel`` over every
        filled texel in batches; lit_only: all zero when the scene has no emitter."""
        n = len(self.rows)
        mean = np.zeros((n, channels), np.float64)
        var = np.zeros((n, channels), np.float64)
        # BYTES_PER_LANE is for up to 3 channels; 6 (E_d and its direction) hold twice as much.
        batch = _batch_texels(samples * max(1, channels // 3), self.s.memory_budget_mb)
        # With emitters for AO too: light shapes occlude like any geometry (AOV contract).
        ts = self.translated(with_emitters=True)
        if lit_only and not ts.mi_scene.emitters():
            return mean, var, samples                     # nothing lights the scene: E = 0
        for start in range(0, n, batch):
            sl = slice(start, min(start + batch, n))
            m, v = kernel(ts, sl, samples)
            mean[sl], var[sl] = m, v
        return mean, var, samples

    def _reduce(self, value, samples: int, n_texels: int):
        """Per-texel mean and variance of the mean of a per-lane Dr.Jit value (Float/Color3f)."""
        import drjit as dr
        import mitsuba as mi

        if isinstance(value, mi.Float):
            comps = [value]
        elif isinstance(value, (list, tuple)):        # several values: their channels in order
            comps = [v[i] for v in value for i in range(3)]
        else:
            comps = [value[i] for i in range(3)]
        sums = [dr.block_sum(c, samples) for c in comps]
        squares = [dr.block_sum(c * c, samples) for c in comps]
        dr.eval(*sums, *squares)
        s1 = np.stack([np.asarray(x, np.float64) for x in sums], axis=1)
        s2 = np.stack([np.asarray(x, np.float64) for x in squares], axis=1)
        mean = s1 / samples
        if samples > 1:
            with np.errstate(invalid="ignore"):
                var = np.maximum(s2 - samples * mean**2, 0.0) / (samples - 1) / samples
            var = np.nan_to_num(var, nan=0.0, posinf=0.0)
        else:
            var = np.zeros_like(mean)
        return mean.reshape(n_texels, -1), var.reshape(n_texels, -1)

    # -- ao: 1 = unoccluded, cosine-weighted, bounded by the AO radius (gipipe.scene.effects) --
    def _ao_kernel(self, ts, sl, samples, back: bool = False):
        import drjit as dr
        import mitsuba as mi

        from gipipe.backends.mitsuba.cutouts import presence_seed
        from gipipe.backends.mitsuba.estimators import ao_sample

        radius = self.ao_radius
        p, ng, ns, p_error = self._inputs(ts, sl)
        if back:                         # the back face's side: both normals reversed
            ng, ns = -ng, -ns
        n_texels = sl.stop - sl.start
        texel, rng = self._lanes(n_texels, samples, sl.start, stream=5 if back else 1)
        p, ng, ns, p_error = self._gather((p, ng, ns, p_error), texel)
        u = mi.Point2f(rng.next_float32(), rng.next_float32())
        escaped = ao_sample(ts.mi_scene, p, ng, ns, u,
                            dr.opaque(mi.Float, ts.length_to_mitsuba(radius)), p_error,
                            seed=presence_seed(ts.mi_scene, rng.next_float32))
        return self._reduce(mi.Float(escaped), samples, n_texels)

    def _ao_back_kernel(self, ts, sl, samples):
        return self._ao_kernel(ts, sl, samples, back=True)

    # -- direct irradiance: next-event estimation + cosine sampling, MIS-weighted -------------
    # Veach's power heuristic (`estimators.mis_weight`, shared with the reference): emitter
    # sampling alone has unbounded variance where a surface meets an emitter at an edge.
    def _nee(self, ts, it, ng, rng, active, p_error, seed=None, back=None):
        """Emitter sample at ``it``: (DirectionSample3f, Le / pdf_light, 0 where occluded);
        p_error: the rounding-error bound of ``it.p`` (`rays.spawn_ray`); seed:
        `cutouts.presence_seed`; back: for a vertex a ray hit, the vector from it to that ray's
        origin (``-ray.d * si.t``), so the shadow ray leaves from the arriving segment as the
        reference's does (`rays.spawn_shadow_ray`: creases); None for a texel's own point."""
        import drjit as dr
        import mitsuba as mi

        from gipipe.backends.mitsuba.cutouts import ray_test_opaque
        from gipipe.backends.mitsuba.rays import spawn_ray, spawn_ray_to, spawn_shadow_ray

        u = mi.Point2f(rng.next_float32(), rng.next_float32())
        ds, weight = ts.mi_scene.sample_emitter_direction(it, u, False, active)
        if back is None:
            shadow = dr.select(dr.isfinite(ds.dist),
                               spawn_ray_to(it.p, ng, ds.p, ds.n, p_error),
                               spawn_ray(it.p, ng, ds.d, p_error=p_error))
        else:
            shadow = spawn_shadow_ray(it.p, ng, ds, p_error, back)
        # A point sampled in the receiver's own plane has pdf -> inf: weight 0, never NaN.
        finite = dr.isfinite(weight[0]) & dr.isfinite(weight[1]) & dr.isfinite(weight[2])
        visible = active & (ds.pdf > 0) & finite
        visible &= ~ray_test_opaque(ts.mi_scene, shadow, visible, seed)
        return ds, dr.select(visible, weight, 0.0)

    @staticmethod
    def _emitted(ts, si, prev, pdf_sampled, active, delta=False):
        """Le of the emitter ``si`` hit (the environment where it missed), MIS-weighted
        against emitter sampling from ``prev``; pdf_sampled: solid-angle pdf of the ray;
        delta: the ray came from a delta BSDF lobe, which emitter sampling cannot find."""
        import drjit as dr
        import mitsuba as mi

        from gipipe.backends.mitsuba.estimators import mis_weight

        ds = mi.DirectionSample3f(ts.mi_scene, si, prev)
        # Only lanes that hit an emitter run the emitter calls (most rays hit plain surfaces).
        active = active & (dr.reinterpret_array(mi.UInt32, ds.emitter) != 0)
        pdf_light = dr.select(delta, 0.0, ts.mi_scene.pdf_emitter_direction(prev, ds, active))
        le = ds.emitter.eval(si, active)
        value = le * mis_weight(pdf_sampled, pdf_light)
        finite = dr.isfinite(value[0]) & dr.isfinite(value[1]) & dr.isfinite(value[2])
        return dr.select(active & finite, value, 0.0)

    def _interaction(self, p, ns, n_lanes):
        import drjit as dr
        import mitsuba as mi

        it = dr.zeros(mi.SurfaceInteraction3f, n_lanes)
        it.p = p
        it.n = mi.Normal3f(ns)
        it.sh_frame = mi.Frame3f(ns)
        return it

    def _direct_kernel(self, ts, sl, samples):
        """E_d = integral of Le cos over the hemisphere (shadowed): one emitter sample and one
        cosine-sampled ray per sample, combined with the power heuristic. Channels 3..5: each
        strategy's luminance times its direction (world = Mitsuba directions), whose mean over
        E_d's luminance is direct_direction."""
        import drjit as dr
        import mitsuba as mi

        from gipipe.backends.mitsuba.cutouts import intersect_opaque, presence_seed
        from gipipe.backends.mitsuba.estimators import mis_weight
        from gipipe.backends.mitsuba.rays import spawn_ray

        p, ng, ns, p_error = self._inputs(ts, sl)
        n_texels = sl.stop - sl.start
        texel, rng = self._lanes(n_texels, samples, sl.start, stream=2)
        p, ng, ns, p_error = self._gather((p, ng, ns, p_error), texel)
        it = self._interaction(p, ns, n_texels * samples)
        on = mi.Bool(True)
        seed = presence_seed(ts.mi_scene, rng.next_float32)
        ds, weight = self._nee(ts, it, ng, rng, on, p_error, seed)
        # An emitter sample without a finite direction (its light point at the texel itself, as
        # on an emitter's own surface) has weight 0 from _nee, but 0 times its NaN cosine is
        # NaN. Seen on McUsd, intermittently: one texel in 22,935, and the bake refused the
        # stage; the cause is not proven. Such samples are counted and reported in the log
        # ("had no direction"), and they add no light.
        toward = dr.isfinite(ds.d.x) & dr.isfinite(ds.d.y) & dr.isfinite(ds.d.z)
        self.directionless_samples += int(dr.count(~toward)[0])
        light_d = dr.select(toward, ds.d, mi.Vector3f(0.0))
        cos = dr.maximum(dr.dot(ns, light_d), 0.0)
        mis = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, cos / math.pi))
        from_light = dr.select(toward, weight * cos * mis, 0.0)
        u = mi.Point2f(rng.next_float32(), rng.next_float32())
        local = mi.warp.square_to_cosine_hemisphere(u)
        ray = spawn_ray(p, ng, mi.Frame3f(ns).to_world(local), p_error=p_error)
        si = intersect_opaque(ts.mi_scene, ray, seed=seed)
        # Le cos / (cos / pi) = pi Le for a cosine-sampled direction.
        from_bsdf = math.pi * self._emitted(ts, si, it, local.z / math.pi, local.z > 0)
        irradiance = mi.Color3f(from_light + from_bsdf)
        if not self.directional:
            return self._reduce(irradiance, samples, n_texels)
        direction = (mi.luminance(mi.Color3f(from_light)) * light_d
                     + mi.luminance(mi.Color3f(from_bsdf)) * ray.d)
        return self._reduce((irradiance, mi.Vector3f(direction)), samples, n_texels)

    # -- indirect irradiance: paths of 1..bounces bounces, NEE + BSDF sampling with MIS ------
    def _indirect_kernel(self, ts, sl, samples):
        import drjit as dr
        import mitsuba as mi

        from gipipe.backends.mitsuba.cutouts import intersect_opaque, presence_seed
        from gipipe.backends.mitsuba.estimators import mis_weight
        from gipipe.backends.mitsuba.rays import hit_error, spawn_ray

        p, ng, ns, p_error = self._inputs(ts, sl)
        n_texels = sl.stop - sl.start
        lanes = n_texels * samples
        texel, rng = self._lanes(n_texels, samples, sl.start, stream=3)
        p, ng, ns, p_error = self._gather((p, ng, ns, p_error), texel)
        result = dr.zeros(mi.Color3f, lanes)
        if self.s.bounces == 0:
            return self._reduce(result, samples, n_texels)
        # E = integral L cos dw = pi * E_cos[L] for cosine sampling: the path starts with
        # throughput pi, and light reaching the first vertex directly is E_d, not counted here.
        u = mi.Point2f(rng.next_float32(), rng.next_float32())
        ray = spawn_ray(p, ng, mi.Frame3f(ns).to_world(mi.warp.square_to_cosine_hemisphere(u)),
                        p_error=p_error)
        seed = presence_seed(ts.mi_scene, rng.next_float32)
        si = intersect_opaque(ts.mi_scene, ray, seed=seed)
        throughput = mi.Color3f(math.pi)
        active = si.is_valid()
        ctx = mi.BSDFContext()
        for _ in range(self.s.bounces):            # unrolled: bounces <= 4
            bsdf = si.bsdf(ray)
            ng_y = dr.select(dr.dot(si.n, -ray.d) < 0, -si.n, si.n)
            error_y = hit_error(si, active)
            # Rays from a vertex a ray hit leave from the segment it arrived along (free space),
            # not only off its own surface: a hit on a crease lies in the other wall's plane too
            # (`rays` module doc: creases). The texel's own point above arrived along no ray.
            back = -ray.d * si.t
            # Next-event estimation at the vertex, MIS-weighted against BSDF sampling.
            ds, le_weight = self._nee(ts, si, ng_y, rng, active, error_y, seed, back)
            wo = si.to_local(ds.d)
            f, pdf_bsdf = bsdf.eval_pdf(ctx, si, wo, active)
            mis = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, pdf_bsdf))
            result += dr.select(active, throughput * f * le_weight * mis, 0.0)
            # Continue by BSDF sampling; an emitter it hits ends a path of the same bounce count.
            bs, bsdf_weight = bsdf.sample(ctx, si, rng.next_float32(),
                                          mi.Point2f(rng.next_float32(), rng.next_float32()),
                                          active)
            ray = spawn_ray(si.p, ng_y, si.to_world(bs.wo), p_error=error_y, back=back)
            prev = si
            si = intersect_opaque(ts.mi_scene, ray, active, seed)
            throughput *= bsdf_weight
            delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            hit_light = self._emitted(ts, si, prev, bs.pdf, active & (bs.pdf > 0), delta)
            result += dr.select(active, throughput * hit_light, 0.0)
            active &= si.is_valid() & (dr.max(throughput) > 0)
        result = dr.select(dr.isfinite(result[0]) & dr.isfinite(result[1]) &
                           dr.isfinite(result[2]), result, 0.0)
        return self._reduce(result, samples, n_texels)

    # -- emission: the material's radiance (texture mean where textured) ----------------------
    def _emission(self) -> np.ndarray:
        tri = self.scene.triangles()
        t = self.atlas.texel_triangle[self.rows, self.cols]
        table = np.zeros((len(self.scene.meshes), 3))
        for index, mesh in enumerate(self.scene.meshes):
            mat = self.scene.materials[mesh.material]
            if mesh.light_radiance is not None:
                table[index] = mesh.light_radiance
            elif mat.emission_texture is not None:
                table[index] = mat.emission_texture.mean_rgb
            else:
                table[index] = mat.emission
        return table[tri.mesh[t]]


def bake_lightmaps(scene, settings: BakeSettings, channels,
                   ao_radius: float | None = None) -> Lightmaps:
    """Bake (or read from the cache) the requested channels of ``scene``'s lightmaps.

    channels: names from `CHANNELS`. Each channel is cached under its own content hash
    (`channel_keys`): in this process always, and in DIR/<stage>/bake/<preset>/lightmaps when
    ``settings.output_dir`` is set. Only channels whose hash changed are baked again.
    ao_radius: world units, as `Backend.render` resolved it; None = by the same rule
    (`Backend.ao_radius`), for a caller outside the template.
    """

    s = settings
    unknown = sorted(set(channels) - set(CHANNELS))
    if unknown:
        raise GipipeError(f"bake: unknown lightmap channel(s) {', '.join(unknown)}")
    folder = lightmap_folder(s.output_dir, scene.name, s.preset) if s.output_dir else None
    log: list[str] = []
    density = effective_texels_per_unit(scene, s)
    atlas_key = _geometry_key(scene, s, density)

    atlas_ms = 0.0
    entry = _memory_cache.get(atlas_key)
    if entry is None and folder is not None:
        entry = _read_atlas(folder, atlas_key)
    if entry is None:
        start = time.perf_counter()
        atlas = atlas_mod.build_atlas(scene, density, max_size=s.max_atlas_size,
                                      padding=s.padding)
        atlas_ms = (time.perf_counter() - start) * 1e3
        log.append(f"atlas {atlas.width}x{atlas.height}, {atlas.chart_count} charts, "
                   f"{atlas.texel_count} texels ({atlas.source}) in {atlas_ms:.0f} ms")
        entry = (atlas, atlas_ms)
        if folder is not None:
            _write_atlas(folder, atlas, atlas_key, atlas_ms)
    else:
        log.append("atlas from the cache")
    _memory_cache[atlas_key] = entry
    atlas, atlas_ms = entry
    log += atlas.notes

    radius = Backend.ao_radius(scene, s) if ao_radius is None else ao_radius
    keys = channel_keys(scene, s, atlas_key, radius)
    baker = None
    out: dict[str, Lightmap] = {}
    filled = atlas.filled
    for name in [c for c in CHANNELS if c in channels]:
        key = keys[name]
        lm = _memory_cache.get(key)
        if lm is None and folder is not None:
            lm = _read_channel(folder, name, key)
        if lm is not None:
            lm = dataclasses.replace(lm, cached=True)
            log.append(f"{name}: cached ({key[:12]})")
        else:
            baker = baker or _TexelBaker(scene, atlas, s, radius)
            start = time.perf_counter()
            values, variance, samples = baker.bake(name)
            shape = (atlas.height, atlas.width) + (() if values.ndim == 1 else (3,))
            image = np.zeros(shape, np.float32)
            image[baker.rows, baker.cols] = values
            var_image = None
            if variance is not None:
                var_image = np.zeros(shape, np.float32)
                var_image[baker.rows, baker.cols] = variance
            if s.denoise == "bilateral" and variance is not None:
                noisy = image
                image, var_image = atlas_mod.denoise(image, var_image, atlas)
                log.append(f"{name}: denoised (bilateral), mean |change| "
                           f"{float(np.abs(image - noisy)[filled].mean()):.4g}")
            image, _ = atlas_mod.dilate(image, filled, s.margin)
            if var_image is not None:
                var_image, _ = atlas_mod.dilate(var_image, filled, s.margin)
            if not np.all(np.isfinite(image)):
                raise GipipeError(f"bake: {name} has NaN/Inf texels (a bug; please report)")
            ms = (time.perf_counter() - start) * 1e3
            lm = Lightmap(name, image, var_image, key, ms, samples,
                          rays=len(baker.rows) * samples * rays_per_sample(name, s))
            log.append(f"{name}: baked {len(baker.rows)} texels x {samples} samples "
                       f"in {ms:.0f} ms")
            if name == "irradiance_direct" and baker.directionless_samples:
                log.append(f"{name}: {baker.directionless_samples} of "
                           f"{len(baker.rows) * samples} emitter samples had no direction "
                           "(light point at the texel) and added no light")
            if folder is not None:
                _write_channel(folder, lm)
        _memory_cache[key] = dataclasses.replace(lm, cached=True)
        out[name] = lm
    _, coverage = atlas_mod.dilate(np.zeros(filled.shape, np.float32), filled, s.margin)
    return Lightmaps(atlas, out, coverage, folder, atlas_ms, log)


def clear_memory_cache() -> None:
    """Forget every lightmap baked in this process (tests use it to force a re-bake)."""
    _memory_cache.clear()


# --------------------------------------------------------------------------------------------
# The view: moderngl with the lightmaps bound (bilinear)
# --------------------------------------------------------------------------------------------

def _upload_lightmap(ctx, image: np.ndarray, alpha: np.ndarray):
    import moderngl

    h, w = image.shape[:2]
    rgba = np.zeros((h, w, 4), np.float32)
    rgba[..., :3] = image[..., None] if image.ndim == 2 else image
    rgba[..., 3] = alpha
    texture = ctx.texture((w, h), 4, np.ascontiguousarray(rgba).tobytes(), dtype="f4")
    texture.filter = (moderngl.LINEAR, moderngl.LINEAR)
    texture.repeat_x = texture.repeat_y = False
    return texture


def render_view(scene, lightmaps: Lightmaps, frames: int = 1):
    """Draw the camera view with the lightmaps bound; returns ({aov: image}, timings, clock).

    Images follow the output contract (row 0 = top). The G-buffer (`render_gbuffer`) gives
    albedo and emission; a second pass over the same vertices with the lightmap UVs, depth-
    tested for equality against the G-buffer's depth, looks the lightmaps up per pixel.
    """
    import moderngl


    ctx = get_context()
    camera = scene.camera
    w, h = camera.resolution
    geometry = scene_geometry(scene)
    atlas = lightmaps.atlas
    tri = scene.triangles()
    order = np.argsort(tri.mesh, kind="stable")       # the corner order of scene_geometry
    corners = (3 * order[:, None] + np.arange(3)).ravel()
    uv1 = ctx.buffer(np.ascontiguousarray(atlas.uv[corners], np.float32).tobytes())
    program = load_program("bake.vert.glsl", "bake.frag.glsl")
    vao = ctx.vertex_array(program, [(geometry.positions, "3f", "in_position"),
                                     (uv1, "2f", "in_uv1")]
                           + ([(geometry.uv, "2f", "in_uv")] if "in_uv" in program else []))
    alpha = lightmaps.coverage.astype(np.float32)
    zero = np.zeros(lightmaps.coverage.shape, np.float32)
    textures = {}
    for sampler, name in (("u_ao_map", "ao"), ("u_direct_map", "irradiance_direct"),
                          ("u_indirect_map", "irradiance_indirect"), ("u_ao_back_map", "ao_back"),
                          ("u_direction_map", "direct_direction")):
        lm = lightmaps.channels.get(name)
        textures[sampler] = _upload_lightmap(ctx, lm.values if lm is not None else zero, alpha)
    # Without a direction map (no normal map in the scene) the view shades E_d as baked.
    program["u_has_direction_map"].value = int("direct_direction" in lightmaps.channels)

    rigid, projection = rigid_camera(camera)
    model_view = rigid_view_from_world(rigid) @ geometry.world_from_local
    program["u_model_view"].write(model_view.T.astype(np.float32).tobytes())
    program["u_projection"].write(projection.T.astype(np.float32).tobytes())
    # World directions (direct_direction) to view space, as the G-buffer's normals.
    program["u_normal_to_view"].write(
        np.ascontiguousarray(rigid_view_from_world(rigid)[:3, :3].T, np.float32).tobytes())
    program["u_min_direction_cosine"].value = MIN_DIRECTION_COSINE
    program["u_orthographic"].value = int(camera.projection == "orthographic")
    program["u_depth_range"].value = (float(camera.near), float(camera.far))

    outputs = [ctx.texture((w, h), 4, dtype="f4") for _ in range(4)]
    timer = PassTimer(ctx)
    gbuffer = None
    for frame in range(max(1, frames)):
        if gbuffer is not None:
            gbuffer.release()
        gbuffer = render_gbuffer(scene, camera, timer)
        fbo = ctx.framebuffer(outputs, gbuffer.depth_attachment)
        with timer("lightmap_shading"):
            # Depth is tested, never written or cleared: the pass sees exactly the G-buffer's
            # surfaces (the mask must be off before clear(), which would reset it otherwise).
            fbo.depth_mask = False
            fbo.use()
            ctx.viewport = (0, 0, w, h)
            fbo.clear(0.0, 0.0, 0.0, 0.0)
            # Bound here, after the G-buffer pass (which binds material textures to units of
            # its own), and all at once: `bind_textures` owns the units.
            samplers = {**textures, "u_albedo_target": gbuffer.albedo,
                        "u_emission_target": gbuffer.emission,
                        "u_normal_target": gbuffer.normal,
                        "u_mapped_normal_target": gbuffer.mapped_normal}
            ctx.enable_only(moderngl.DEPTH_TEST)
            ctx.depth_func = "<="
            # Per mesh where some material is a cutout (the G-buffer's discard, repeated);
            # otherwise one draw of every lightmapped corner.
            cut = [d for d in geometry.draws if d.light is None and d.cutout is not None]
            for d in ([d for d in geometry.draws if d.light is None] if cut else []):
                bind_textures(program, {**samplers, **cutout_samplers(program, d)})
                vao.render(moderngl.TRIANGLES, vertices=d.count, first=d.first)
            if not cut:
                bind_textures(program, samplers)
                if "u_cutout" in program:
                    program["u_cutout"].value = 0
                vao.render(moderngl.TRIANGLES, vertices=geometry.scene_corners)
            ctx.disable(moderngl.DEPTH_TEST)
            fbo.depth_mask = True
        fbo.release()
    images = [read_texture(t) for t in outputs]
    geometry_mask = gbuffer.read("normal")[..., 3] > 0.5
    # The G-buffer's emission: light shapes (not lightmapped) and the sky's dome radiance too.
    emission = gbuffer.read("emission")[..., :3]
    gbuffer.release()
    for t in outputs + list(textures.values()):
        t.release()
    vao.release()
    uv1.release()
    ao_img, direct, indirect, beauty_sum = images
    drawn = ao_img[..., 3] > 0.5    # lightmapped geometry (not the sky, not a light shape)
    out = {"ao": np.where(drawn, ao_img[..., 0], 1.0),
           "ao_coverage": np.where(drawn, ao_img[..., 1], 1.0),
           "direct": direct[..., :3], "indirect": indirect[..., :3],
           "emission": emission,
           "drawn": ao_img[..., 3] > 0.5, "geometry": geometry_mask}
    return out, timer.ms, timer.clock


# --------------------------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------------------------

class BakeBackend(Backend):
    """Baked lightmaps (Mitsuba 3) rendered in moderngl. Module doc: settings and channels."""

    name = "bake"
    Settings = BakeSettings
    presets = PRESETS
    effects = frozenset({"ao", "direct", "indirect", "emission"})
    shading = "diffuse"      # lightmaps hold irradiance; drawn times albedo (Lambertian)
    monte_carlo = True
    description = "Mitsuba-baked lightmaps (AO, direct and indirect irradiance) drawn in moderngl"
    code_version = BAKE_VERSION
    contract_profile = ContractProfile("low", {"ao_samples": 128, "light_samples": 16,
                                               "indirect_samples": 8, "frames": 1}, ao_drop=0.08)

    def check_available(self) -> None:

        require_ray_tracing(self.name, ("mitsuba", "xatlas"))
        get_context()

    def _render(self, scene, settings: BakeSettings, plan, *, ao_radius: float) -> RenderResult:
        s = settings
        wanted = set(plan.requested)
        channels = []
        if "ao" in wanted:
            channels += ["ao", "ao_back"]    # front and back faces (AOV contract, base.py)
        if wanted & {"direct", "indirect"}:
            channels.append("irradiance_direct")   # beauty needs both radiance terms
            channels.append("irradiance_indirect")
            if any(m.normal_texture is not None for m in scene.materials):
                channels.append("direct_direction")   # normal maps re-shade E_d in the view
        if "emission" in wanted:
            channels.append("emission")
        start = time.perf_counter()
        lightmaps = bake_lightmaps(scene, s, channels, ao_radius)
        bake_wall_ms = (time.perf_counter() - start) * 1e3
        images, timings, clock = render_view(scene, lightmaps, s.frames)

        result = RenderResult(self.name, s.preset, s, clock=clock)
        if "ao" in wanted:
            result.add("ao", images["ao"])
        radiance = bool(wanted & {"direct", "indirect", "emission"})
        if radiance:
            zero = np.zeros_like(images["direct"])
            direct = images["direct"] if "direct" in wanted else zero
            indirect = images["indirect"] if "indirect" in wanted else zero
            # Emission (light shapes, emissive faces, the sky: the G-buffer's) is always part
            # of beauty, as in the reference (AOV contract, gipipe/backends/base.py).
            emission = images["emission"]
            if "direct" in wanted:
                result.add("direct", direct)
            if "indirect" in wanted:
                result.add("indirect", indirect)
            if "emission" in wanted:
                result.add("emission", emission)
            result.add("beauty", direct + indirect + emission)
        # Per-frame passes (the real-time cost) plus one "bake" pass, the one-off cost as first
        # baked (also on a cache hit): gipipe.scoring.score splits passes named "bake*" off the
        # frame.
        result.timings_ms = {**timings, "bake": round(lightmaps.bake_ms, 3)}
        atlas = lightmaps.atlas
        result.metadata.update({
            "bake_ms": round(lightmaps.bake_ms, 3),
            "bake_wall_ms_this_run": round(bake_wall_ms, 3),
            "bake_channels": {n: {"ms": round(c.bake_ms, 3), "cached": c.cached,
                                  "samples": c.samples, "rays": c.rays, "key": c.key}
                              for n, c in lightmaps.channels.items()},
            "baked_now": lightmaps.baked_now,
            "atlas": {"width": atlas.width, "height": atlas.height, "texels": atlas.texel_count,
                      "charts": atlas.chart_count, "source": atlas.source,
                      "texels_per_unit": atlas.texels_per_unit,
                      "warnings": [n for n in atlas.notes if n.startswith("warning")]},
            "lightmaps": str(lightmaps.folder) if lightmaps.folder else "",
            "unfilled_lookups": int(np.count_nonzero(
                images["geometry"] & (images["ao_coverage"] < 1.0 - 1e-6))),
        })
        result.log += lightmaps.log
        baked = ", ".join(lightmaps.baked_now) or "nothing"
        result.log.append(f"bake {lightmaps.bake_ms:.0f} ms one-off (this run "
                          f"{bake_wall_ms:.0f} ms; baked: {baked}); "
                          f"view {sum(timings.values()):.2f} ms per frame ({clock})")
        result.metadata["frame_ms"] = round(sum(timings.values()), 4)
        return result
