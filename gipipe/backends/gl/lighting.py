"""The direct-light pass of every moderngl backend: exact irradiance, shadow maps and the dome's
ambient term at the G-buffer's pixels (`shade_direct`), with its pass declarations
(`lighting_passes`) and its read-back (`direct_radiance`). ``raster``
(`gipipe.backends.gl.raster`) is this pass on its own; ssao, ssdo, hbao, gtao and probes draw it
under their own (`gipipe.backends.gl.frames`).

Per light, ``direct = albedo / pi * E * V``:

    E   the unshadowed irradiance, exact for every light type of `gipipe.scene.lights`:
        distant  E_perp * cos;  point  I cos / d^2;
        rect, emissive polygon (a ``mesh`` light, per triangle)  Lambert's polygon formula
                 (Lambert 1760; Arvo 1995), clipped to the horizon;
        sphere   Snyder 1996 (the Frostbite form, Lagarde & de Rousiers 2014): exact with the
                 horizon cutting the sphere;
        disk     the disk's irradiance vector (parallel and perpendicular form factors,
                 Howell's catalogue), exact while the disk is above the horizon; a disk cut by
                 the horizon uses a 64-gon through Lambert (area-preserving, error < 1e-3).
        Python mirrors below (`polygon_irradiance`, `sphere_irradiance`, `disk_irradiance`) are
        checked against brute-force integration in tests/test_raster.py.
    V   shadow-map visibility. DistantLight: an orthographic map fitted to the scene bounds (one
        per sample direction of its cone when ``angle`` > 0). Positional lights: a cube map (six
        tiles of one atlas) per sample point, ``shadow_samples`` stratified points on the light
        (1 for a point light), each filtered with PCF; their mean is the fraction of the light
        a point sees, which gives the penumbra. An emissive mesh is left out of its own maps,
        a sphere / rect / disk light's shape (drawn in the G-buffer, `gipipe.scene.lightshapes`) out
        of its own; other lights' shapes cast shadows like any geometry. The maps are drawn
        from the casters recentred on the light, never the camera, and kept between renders
        under a digest of what draws them (`gipipe.backends.gl.shadow_cache`): a shot's static
        lights are drawn once.
    DomeLight: an ambient term, ``ambient(n) * albedo`` with ambient(n) = E(n) / pi the dome's
        irradiance over pi at the normal (its radiance L for a constant dome: the reflected
        radiance of an unoccluded diffuse surface under it; a lat-long texture is prefiltered
        to nine spherical harmonics, `gipipe.scene.lights.dome_ambient_sh`), unshadowed -- occlusion
        of the dome is exactly what the AO backends add.

The shadow settings (`ShadowSettings`) are raster's (`gipipe.backends.gl.raster.RasterSettings`
adds its frame counts); every other backend lights at their defaults.
Timings: `shadow_map_pass` (``static_shadow_maps``, one-off; ``shadow_maps``, per frame, on a
stage that animates a light or caster), ``shadow`` (visibility), ``direct``.
"""
from __future__ import annotations

import hashlib
import math
import weakref
from dataclasses import dataclass, field

import numpy as np

from gipipe.backends.base import Settings, setting
from gipipe.backends.gl import shadow_cache
from gipipe.backends.gl.context import (PassTimer, bind_textures, fullscreen_quad, get_context,
                                        load_program, timed)
from gipipe.backends.gl.gbuffer import (GBuffer, corner_positions, cutout_samplers, read_texture,
                                        rigid_camera, scene_geometry, texture_values)
from gipipe.backends.passes import Pass
from gipipe.scene.lights import dome_ambient_sh

LIGHT_TYPE_CODES = {"distant": 0, "point": 1, "sphere": 2, "rect": 3, "disk": 4, "mesh": 5}
# Faces of a cube shadow map, +X -X +Y -Y +Z -Z: rows are (right, up, backward) in the light
# frame, so a face view looks down its -Z along the face axis.
_FACE_AXES = np.array([
    [[0, 0, -1], [0, 1, 0], [-1, 0, 0]], [[0, 0, 1], [0, 1, 0], [1, 0, 0]],
    [[1, 0, 0], [0, 0, -1], [0, -1, 0]], [[1, 0, 0], [0, 0, 1], [0, 1, 0]],
    [[1, 0, 0], [0, 1, 0], [0, 0, -1]], [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]], np.float64)
# Cube tiles are rendered a little wider than 90 degrees, so PCF taps near a face edge still
# read that face's own texels: the margin is the PCF radius plus two texels.
_CUBE_MARGIN_TEXELS = 2.0


@dataclass(frozen=True)
class ShadowSettings(Settings):
    """The shadow maps of `shade_direct`: raster's settings (table: docs/settings.md); the other
    backends light at the defaults."""

    shadows: bool = setting(True, doc="shadow maps on; off gives unshadowed (but still exact) "
                            "irradiance")
    shadow_map_size: int = setting(1024, unit="texels", range="[16, 8192]",
                                   doc="per side of each shadow tile (an orthographic map, or "
                                       "one cube face)")
    # Rounded down to a square g x g grid (1, 4, 9, 16, ...); point lights use one.
    shadow_samples: int = setting(4, unit="samples", range="[1, 64]",
                                  doc="sample points per area light (cube maps), or directions "
                                      "per DistantLight with an angle")
    pcf_taps: int = setting(8, unit="taps", range="[1, 64]",
                            doc="bilinear comparisons per shadow lookup (Vogel spiral)")
    pcf_radius: float = setting(1.5, unit="texels", range="[0, 16]",
                                doc="PCF kernel radius in shadow-map texels")
    shadow_bias: float = setting(0.0, unit="world units", range="[0, inf)",
                                 doc="constant depth bias, added to the texel-scaled bias")
    bias_texels: float = setting(1.5, unit="texels", range="[0, 16]",
                                 doc="depth bias in shadow-map texels at the receiver")
    normal_offset_texels: float = setting(1.0, unit="texels", range="[0, 16]",
                                          doc="receiver offset along its normal, shadow-map "
                                              "texels at the receiver")
    slope_bias_texels: float = setting(1.0, unit="texels", range="[0, 16]",
                                       doc="slope-scaled depth bias: texels x tan(angle to the "
                                           "light), capped at 10")

    @property
    def sample_grid(self) -> int:
        """g: the side of the g x g grid of light samples."""
        return max(1, int(math.isqrt(int(self.shadow_samples))))


# --------------------------------------------------------------------------------------------
# Exact irradiance, Python mirrors of raster_lights.glsl (E / L; tests check these)
# --------------------------------------------------------------------------------------------

def _edge_integral(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = np.cross(a, b)
    s = np.linalg.norm(c)
    return c * (math.atan2(s, float(np.dot(a, b))) / s) if s > 1e-12 else np.zeros(3)


def polygon_irradiance(vertices, n) -> float:
    """E / L at the origin with unit normal n from a planar polygon (k, 3) (positions relative to
    the shading point), clipped to the hemisphere of n: Lambert's formula."""
    v = np.asarray(vertices, np.float64)
    n = np.asarray(n, np.float64)
    clipped = []
    for i in range(len(v)):
        a, b = v[i], v[(i + 1) % len(v)]
        da, db = float(a @ n), float(b @ n)
        if da >= 0:
            clipped.append(a)
        if (da >= 0) != (db >= 0):
            clipped.append(a + (b - a) * (da / (da - db)))
    if len(clipped) < 3:
        return 0.0
    units = [c / np.linalg.norm(c) for c in clipped]
    total = sum(_edge_integral(units[i], units[(i + 1) % len(units)])
                for i in range(len(units)))
    return 0.5 * abs(float(n @ total))


def sphere_irradiance(centre, radius: float, n) -> float:
    """E / L at the origin (normal n) from a sphere at ``centre`` (Snyder 1996, exact)."""
    c = np.asarray(centre, np.float64)
    d2 = float(c @ c)
    if d2 <= radius * radius:
        return math.pi
    sin_sigma2 = radius * radius / d2
    cos_theta = float(np.clip(np.dot(n, c) / math.sqrt(d2), -1.0, 1.0))
    if cos_theta * cos_theta > sin_sigma2:
        return math.pi * sin_sigma2 * max(cos_theta, 0.0)
    sin_theta = math.sqrt(max(1.0 - cos_theta ** 2, 0.0))
    x = math.sqrt(max(1.0 / sin_sigma2 - 1.0, 0.0))
    y = -x * cos_theta / max(sin_theta, 1e-12)
    sty = sin_theta * math.sqrt(max(1.0 - y * y, 0.0))
    e = (cos_theta * math.acos(float(np.clip(y, -1, 1))) - x * sty) * sin_sigma2 + math.atan2(sty, x)
    return max(e, 0.0)


def disk_irradiance(centre, normal, axis_u, axis_v, n, edges: int = 64) -> float:
    """E / L at the origin (normal n) from a one-sided disk emitting along ``normal``: the
    closed form above the horizon, the area-preserving ``edges``-gon otherwise."""
    c, nd = np.asarray(centre, float), np.asarray(normal, float)
    u, v, n = np.asarray(axis_u, float), np.asarray(axis_v, float), np.asarray(n, float)
    d = -c
    h = float(d @ nd)
    if h <= 0:
        return 0.0
    ru, rv = np.linalg.norm(u), np.linalg.norm(v)
    reach = ru * np.linalg.norm(n - (n @ nd) * nd)
    if abs(ru - rv) <= 1e-4 * ru and float(n @ c) - reach > 0:
        r2 = ru * ru
        rho = d - h * nd
        l = float(np.linalg.norm(rho))
        a = l * l + h * h + r2
        b = math.sqrt(max(a * a - 4 * r2 * l * l, 0.0))
        f_par = r2 * (1 - 2 * l * l / (a + b)) / b
        f_perp = 2 * h * r2 * l / (b * (a + b))
        rho_hat = rho / l if l > 0 else np.zeros(3)
        return max(math.pi * (f_par * float(n @ -nd) + f_perp * float(n @ -rho_hat)), 0.0)
    grow = math.sqrt((2 * math.pi / edges) / math.sin(2 * math.pi / edges))
    phi = 2 * math.pi * np.arange(edges) / edges
    rim = c + grow * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    return polygon_irradiance(rim, n)


# --------------------------------------------------------------------------------------------
# Shadow views
# --------------------------------------------------------------------------------------------

@dataclass
class ShadowView:
    """One shadow map: orthographic (``cube`` False) or a cube of six tiles around ``origin``.

    light_from_world: (4, 4) float64; projection(s): (4, 4) float64 per tile; depth range of the
    tiles; ortho_window (left, right, bottom, top) in light view for orthographic views.
    """

    cube: bool
    light_from_world: np.ndarray
    projections: list
    depth_range: tuple[float, float]
    ortho_window: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0)
    tile_tan: float = 1.0
    exclude_mesh: int | None = None
    exclude_light: str | None = None   # a light's own shape
                                       # (`gipipe.scene.lightshapes`) is left out
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))     # world, cube views
    emitter_normal: np.ndarray = field(default_factory=lambda: np.zeros(3))  # 0: isotropic
    direction: np.ndarray = field(default_factory=lambda: np.zeros(3))  # orthographic views
    faces: tuple[int, ...] = (0,)   # cube tiles rendered (those wholly behind a one-sided
                                    # emitter are skipped: no point there receives its light)


def _face_in_front(face: int, emitter_normal: np.ndarray, tile_tan: float) -> bool:
    """Whether some direction of cube tile ``face`` leaves a one-sided emitter's front side
    (always, for an isotropic sample: emitter_normal = 0)."""
    if not np.any(emitter_normal):
        return True
    right, up, back = _FACE_AXES[face]
    n = np.asarray(emitter_normal, float)
    return float(n @ -back) + tile_tan * (abs(float(n @ right)) + abs(float(n @ up))) > 0


def _grid_points(g: int) -> np.ndarray:
    """(g*g, 2) cell centres of a g x g grid on [-1, 1]^2."""
    s = (np.arange(g) + 0.5) / g * 2 - 1
    a, b = np.meshgrid(s, s, indexing="ij")
    return np.stack([a.ravel(), b.ravel()], axis=1)


def _concentric(points: np.ndarray) -> np.ndarray:
    """Shirley-Chiu concentric map of [-1, 1]^2 to the unit disk (area-preserving, stratified)."""
    a, b = points[:, 0], points[:, 1]
    out = np.zeros_like(points)
    use_a = np.abs(a) > np.abs(b)
    r = np.where(use_a, a, b)
    # Each branch divides by the larger coordinate, which is 0 only at the origin (r = 0, any
    # angle): the divisor there is 1, so no NaN is made and none needs zeroing.
    larger = np.where(use_a, a, b)
    ratio = np.where(use_a, b, a) / np.where(larger == 0, 1.0, larger)
    phi = np.where(use_a, (np.pi / 4) * ratio, (np.pi / 2) - (np.pi / 4) * ratio)
    out[:, 0], out[:, 1] = r * np.cos(phi), r * np.sin(phi)
    return out


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = n / np.linalg.norm(n)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t = np.cross(n, helper)
    t /= np.linalg.norm(t)
    return t, np.cross(n, t)


def light_sample_points(scene, light, settings: ShadowSettings) -> np.ndarray:
    """(k, 3) world points on a positional light from which its cube shadow maps are rendered:
    stratified (g x g cells) on rects and disks, on the disk a sphere shows the scene centre,
    area-weighted on emissive meshes; the centre for point lights."""
    g = settings.sample_grid
    if light.type == "point" or g == 1 and light.type != "mesh":
        return np.asarray(light.position, float)[None]
    eps = 1e-4 * scene.diagonal
    if light.type == "rect":
        st = _grid_points(g)
        return (light.position + st[:, :1] * light.axis_u + st[:, 1:] * light.axis_v
                + eps * light.normal)
    if light.type == "disk":
        st = _concentric(_grid_points(g))
        return (light.position + st[:, :1] * light.axis_u + st[:, 1:] * light.axis_v
                + eps * light.normal)
    if light.type == "sphere":
        towards = 0.5 * (scene.bounds[0] + scene.bounds[1]) - light.position
        if np.linalg.norm(towards) < 1e-12:
            towards = np.array([0.0, -1.0, 0.0])
        t, b = _basis(towards)
        st = _concentric(_grid_points(g)) * light.radius
        return light.position + st[:, :1] * t + st[:, 1:] * b
    if light.type == "mesh":
        corners, normals = emitter_triangles(scene, light)
        k = g * g
        area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0],
                                             corners[:, 2] - corners[:, 0]), axis=1)
        cdf = np.cumsum(area) / area.sum()
        u = (np.arange(k) + 0.5) / k
        index = np.minimum(np.searchsorted(cdf, u), len(area) - 1)
        lower = np.where(index > 0, cdf[np.maximum(index - 1, 0)], 0.0)
        s = np.clip((u - lower) / np.maximum(cdf[index] - lower, 1e-300), 0, 1)
        t = _radical_inverse(np.arange(k))
        root = np.sqrt(s)[:, None]
        tri = corners[index]
        p = (1 - root) * tri[:, 0] + root * (1 - t[:, None]) * tri[:, 1] + root * t[:, None] * tri[:, 2]
        return p + eps * normals[index]
    raise ValueError(f"no sample points for light type {light.type}")


def _sample_normals(scene, light, points: np.ndarray) -> np.ndarray:
    """Front normal of the emitting triangle nearest each sample point of a mesh light."""
    corners, normals = emitter_triangles(scene, light)
    centroids = corners.mean(axis=1)
    nearest = np.argmin(np.linalg.norm(points[:, None] - centroids[None], axis=2), axis=1)
    return normals[nearest]


def _radical_inverse(i: np.ndarray) -> np.ndarray:
    """Van der Corput sequence in base 2 (the second Hammersley coordinate)."""
    i = np.asarray(i, np.uint32)
    bits = np.zeros(len(i), np.float64)
    f, x = 0.5, i.copy()
    while np.any(x):
        bits += f * (x & 1)
        x >>= 1
        f *= 0.5
    return bits


def emitter_triangles(scene, light) -> tuple[np.ndarray, np.ndarray]:
    """World corners (t, 3, 3) and unit front normals (t, 3) of a ``mesh`` light's triangles.

    The front is the winding's side (what the G-buffer's gl_FrontFacing sees), flipped where the
    mesh's own normals disagree with it, as Mitsuba's emitters follow the shading normals.
    """
    tri = scene.triangles()
    mask = tri.mesh == light.mesh_index
    corners = tri.positions.reshape(-1, 3, 3)[mask]
    face = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    face /= np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-300)
    shading = tri.normals.reshape(-1, 3, 3)[mask].astype(np.float64).sum(axis=1)
    flip = np.einsum("ij,ij->i", face, shading) < 0
    face[flip] *= -1
    corners = corners.copy()
    corners[flip] = corners[flip][:, [0, 2, 1]]
    return corners, face


def _frustum(tan_half: float, near: float, far: float) -> np.ndarray:
    p = np.zeros((4, 4))
    p[0, 0] = p[1, 1] = 1.0 / tan_half
    p[2, 2] = -(far + near) / (far - near)
    p[2, 3] = -2 * far * near / (far - near)
    p[3, 2] = -1.0
    return p


def _ortho(left, right, bottom, top, near, far) -> np.ndarray:
    p = np.eye(4)
    p[0, 0], p[0, 3] = 2 / (right - left), -(right + left) / (right - left)
    p[1, 1], p[1, 3] = 2 / (top - bottom), -(top + bottom) / (top - bottom)
    p[2, 2], p[2, 3] = -2 / (far - near), -(far + near) / (far - near)
    return p


def _bounds_corners(scene) -> np.ndarray:
    lo, hi = scene.bounds
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])], np.float64)


def shadow_views(scene, light, settings: ShadowSettings) -> list[ShadowView]:
    """The shadow maps a light needs (empty for dome lights)."""
    if light.type == "dome":
        return []
    size = settings.shadow_map_size
    corners = _bounds_corners(scene)
    centre = 0.5 * (scene.bounds[0] + scene.bounds[1])
    margin_texels = settings.pcf_radius + _CUBE_MARGIN_TEXELS
    if light.type == "distant":
        axis = np.asarray(light.normal, float) / np.linalg.norm(light.normal)
        directions = [axis]
        if light.angle_deg > 0 and settings.sample_grid > 1:
            t, b = _basis(axis)
            spread = math.tan(math.radians(light.angle_deg) / 2)
            st = _concentric(_grid_points(settings.sample_grid)) * spread
            directions = [axis + s * t + r * b for s, r in st]
        views = []
        for d in directions:
            d = d / np.linalg.norm(d)
            t, b = _basis(d)
            view = np.eye(4)
            view[:3, :3] = np.stack([t, b, -d])          # looks down -Z = along d
            view[:3, 3] = -view[:3, :3] @ centre
            q = (corners - centre) @ view[:3, :3].T
            lo, hi = q.min(axis=0), q.max(axis=0)
            pad = (hi[:2] - lo[:2]).max() * (margin_texels + 1) / size + 1e-6 * scene.diagonal
            window = (lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad)
            side = max(window[1] - window[0], window[3] - window[2])   # square texels
            cx, cy = 0.5 * (window[0] + window[1]), 0.5 * (window[2] + window[3])
            window = (cx - side / 2, cx + side / 2, cy - side / 2, cy + side / 2)
            near, far = -hi[2] - 0.01 * scene.diagonal, -lo[2] + 0.01 * scene.diagonal
            views.append(ShadowView(False, view, [_ortho(*window, near, far)], (near, far),
                                    ortho_window=window, direction=d))
        return views
    tile_tan = size / (size - 2 * margin_texels)
    views = []
    points = light_sample_points(scene, light, settings)
    if light.type in ("rect", "disk"):
        normals = np.broadcast_to(light.normal, points.shape)
    elif light.type == "mesh":
        normals = _sample_normals(scene, light, points)
    else:
        normals = np.zeros_like(points)
    for origin, emitter_normal in zip(points, normals):
        faces = tuple(f for f in range(6) if _face_in_front(f, emitter_normal, tile_tan))
        frame = np.eye(4)
        frame[:3, 3] = -origin
        far = float(np.linalg.norm(corners - origin, axis=1).max()) * 1.01 + 1e-9
        near = max(1e-6 * scene.diagonal, 1e-7 * far)
        projection = _frustum(tile_tan, near, far)
        views.append(ShadowView(True, frame, [projection] * 6, (near, far), tile_tan=tile_tan,
                                exclude_mesh=light.mesh_index if light.type == "mesh" else None,
                                exclude_light=light.path,
                                origin=origin, emitter_normal=np.asarray(emitter_normal, float),
                                faces=faces))
    return views


# --------------------------------------------------------------------------------------------
# GPU passes
# --------------------------------------------------------------------------------------------

@dataclass
class DirectLighting:
    """What `shade_direct` returns.

    direct: moderngl.Texture RGBA32F (rgb), direct radiance with shadows, dome NOT included;
    ambient: moderngl.Texture RGBA32F (rgb), the dome lights' E(n) / pi at each pixel's normal
    (``dome_ambient.frag.glsl``; L for a constant dome L, 0 on the sky), None without a dome:
    the dome's reflected radiance is ambient * albedo, not applied to ``direct``; visibility: one RG32F texture
    (sum w V, sum w) per light that has shadow views (V = r / g, shadow_visibility.frag.glsl).
    """

    direct: object
    ambient: object
    visibility: list = field(default_factory=list)

    def release(self) -> None:
        for texture in [self.direct, self.ambient, *self.visibility]:
            if texture is not None:
                _return_texture(texture)
        self.direct, self.ambient, self.visibility = None, None, []


# Float targets of `shade_direct` are pooled by (size, components) like the G-buffer's
# (gbuffer.py): the next frame reuses them, so the timed passes do not pay for allocation.
_POOL_SIZES = 2
_POOL_DEPTH = 8            # visibility targets: one per shadowed light, plus the direct target
_texture_pool: dict = {}   # ((w, h), components) -> [moderngl.Texture]


def _take_texture(ctx, size, components: int):
    import moderngl

    key = ((int(size[0]), int(size[1])), int(components))
    free = _texture_pool.get(key)
    if free:
        return free.pop()
    texture = ctx.texture(key[0], key[1], dtype="f4")
    texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
    return texture


def _return_texture(texture) -> None:
    key = (tuple(texture.size), texture.components)
    free = _texture_pool.pop(key, [])
    free.append(texture)
    _texture_pool[key] = free                  # most recently used last
    while len(free) > _POOL_DEPTH:
        free.pop(0).release()
    sizes = list(dict.fromkeys(k[0] for k in _texture_pool))
    for old in sizes[:-_POOL_SIZES]:
        for k in [k for k in _texture_pool if k[0] == old]:
            for stale in _texture_pool.pop(k):
                stale.release()


def _write_matrix(program, name: str, m: np.ndarray) -> None:
    if name in program:
        program[name].write(np.ascontiguousarray(m.T, np.float32).tobytes())


def _set(program, values: dict) -> None:
    for name, value in values.items():
        if name in program:
            program[name].value = value


def _vec3(x) -> tuple[float, float, float]:
    return tuple(float(c) for c in np.asarray(x, np.float64).ravel()[:3])


def light_uniforms(light, view_from_world: np.ndarray) -> dict:
    """The uniforms raster_direct.frag.glsl sees for one light (view space, float)."""
    rot = view_from_world[:3, :3]
    value = next(v for v in (light.radiance, light.irradiance, light.intensity) if v is not None)
    position = view_from_world[:3, :3] @ np.asarray(light.position, float) + view_from_world[:3, 3]
    return {"u_light_type": LIGHT_TYPE_CODES[light.type], "u_light_value": _vec3(value),
            "u_light_position": _vec3(position), "u_light_normal": _vec3(rot @ light.normal),
            "u_light_u": _vec3(rot @ light.axis_u), "u_light_v": _vec3(rot @ light.axis_v),
            "u_light_radius": float(light.radius)}


def visibility_uniforms(settings: ShadowSettings, view: ShadowView, world_from_camera_view
                        ) -> dict:
    """The uniforms shadow_visibility.frag.glsl sees for one shadow view (a pure function)."""
    view_from_world = np.linalg.inv(world_from_camera_view)
    rot = view_from_world[:3, :3]
    return {"u_sample_origin": _vec3(rot @ view.origin + view_from_world[:3, 3]),
            "u_depth_range": tuple(map(float, view.depth_range)),
            "u_sample_normal": _vec3(rot @ view.emitter_normal),
            "u_sample_direction": _vec3(rot @ view.direction),
            "u_cube": int(view.cube), "u_tile": float(settings.shadow_map_size),
            "u_tile_tan": float(view.tile_tan), "u_ortho_window": tuple(map(float, view.ortho_window)),
            "u_taps": int(settings.pcf_taps), "u_pcf_radius": float(settings.pcf_radius),
            "u_bias_world": float(settings.shadow_bias),
            "u_bias_texels": float(settings.bias_texels),
            "u_normal_offset_texels": float(settings.normal_offset_texels),
            "u_slope_bias_texels": float(settings.slope_bias_texels),
            "light_from_view": view.light_from_world @ world_from_camera_view}


class _ShadowAtlas:
    """One reusable 6S x S depth texture (tiles side by side) that each shadow view renders into;
    sampled with hardware comparison and LINEAR filtering (bilinear PCF per lookup)."""

    def __init__(self, ctx, size: int):
        import moderngl

        self.size = size
        self.texture = ctx.depth_texture((6 * size, size))
        self.texture.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.texture.compare_func = "<="
        self.texture.repeat_x = self.texture.repeat_y = False
        self.fbo = ctx.framebuffer(depth_attachment=self.texture)

    def release(self):
        for obj in (self.fbo, self.texture):
            obj.release()


_atlases: dict[int, _ShadowAtlas] = {}


def _atlas(ctx, size: int) -> _ShadowAtlas:
    if size not in _atlases:
        for other in list(_atlases):
            _atlases.pop(other).release()   # keep one strip alive at a time
        _atlases[size] = _ShadowAtlas(ctx, size)
    return _atlases[size]


def _render_shadow_view(ctx, casters: "_MapGeometry", view: ShadowView,
                        atlas: _ShadowAtlas) -> None:
    import moderngl

    geometry, program, vao = casters.geometry, casters.program, casters.vao
    s = atlas.size
    atlas.fbo.use()
    ctx.viewport = (0, 0, 6 * s, s)
    atlas.fbo.clear(depth=1.0)
    ctx.enable_only(moderngl.DEPTH_TEST)
    ctx.depth_func = "<"
    _set(program, {"u_depth_range": tuple(map(float, view.depth_range)),
                   "u_orthographic": int(not view.cube)})
    faces = view.faces
    draws = [d for d in geometry.draws if d.mesh != view.exclude_mesh
             and (d.light is None or d.light != view.exclude_light)]
    for face in faces:
        ctx.viewport = (face * s, 0, s, s)
        rotation = np.eye(4)
        if view.cube:
            rotation[:3, :3] = _FACE_AXES[face]
        model_view = rotation @ view.light_from_world @ casters.world_from_local
        _write_matrix(program, "u_model_view", model_view)
        _write_matrix(program, "u_projection", view.projections[0 if not view.cube else face])
        for d in draws:
            bind_textures(program, cutout_samplers(program, d))   # cutouts cast no shadow
            vao.render(moderngl.TRIANGLES, vertices=d.count, first=d.first)
    ctx.disable(moderngl.DEPTH_TEST)


@dataclass(eq=False)
class _MapGeometry:
    """The casters as the shadow pass draws them: the scene's corners recentred on ``centre``
    (world, float64; a light's first sample point, or the scene's centre for a DistantLight)
    instead of the camera, so a map is the same whatever the camera (and a shot's frames can
    share it); float32 positions relative to a point at the light also keep the depth they
    give as precise as the map resolves it. uv and draws are the G-buffer geometry's."""

    geometry: object
    program: object
    centre: np.ndarray
    buffer: object = None
    vao: object = None

    @property
    def world_from_local(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, 3] = self.centre
        return m

    def release(self) -> None:
        for obj in (self.vao, self.buffer):
            if obj is not None:
                obj.release()
        self.vao = self.buffer = None


def _map_centre(scene, views: list[ShadowView]) -> np.ndarray:
    """Where a light's shadow geometry is recentred (`_MapGeometry`)."""
    if views[0].cube:
        return np.asarray(views[0].origin, np.float64)
    return 0.5 * (np.asarray(scene.bounds[0], np.float64) + np.asarray(scene.bounds[1], np.float64))


def _map_geometry(ctx, scene, centre: np.ndarray) -> _MapGeometry:
    """The casters recentred on ``centre`` in a vertex buffer of their own (`_MapGeometry`)."""
    geometry = scene_geometry(scene)
    program = load_program("shadow.vert.glsl", "shadow.frag.glsl")
    local = np.ascontiguousarray(corner_positions(scene) - centre, np.float32)
    buffer = ctx.buffer(local.tobytes())
    content = [(buffer, "3f", "in_position")]
    if "in_uv" in program:
        content.append((geometry.uv, "2f", "in_uv"))
    return _MapGeometry(geometry, program, centre, buffer, ctx.vertex_array(program, content))


_caster_digests: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def caster_digest(scene) -> str:
    """A digest of everything a shadow map reads of the scene: every corner's world position
    (float64), the uvs and draws (mesh, light shape, range) and each cut-out or partially
    transparent draw's opacity (texture, wrap modes, constant). Computed once per loaded scene."""
    found = _caster_digests.get(scene)
    if found is not None:
        return found
    geometry = scene_geometry(scene)
    h = hashlib.sha256(np.ascontiguousarray(corner_positions(scene), np.float64).tobytes())
    h.update(geometry.uv.read())
    for draw in geometry.draws:
        h.update(repr((draw.first, draw.count, draw.mesh, draw.light)).encode())
        if draw.cutout is not None:   # (opacity texture or None, wrap, constant opacity)
            mask, wrap, opacity = draw.cutout
            h.update(repr(("cutout", tuple(wrap), float(opacity))).encode())
            if mask is not None:
                h.update(mask.read())
    _caster_digests[scene] = digest = h.hexdigest()
    return digest


def shadow_map_key(scene, views: list[ShadowView], size: int) -> str:
    """The key of a light's shadow maps in `gipipe.backends.gl.shadow_cache`: the casters
    (`caster_digest`), the map size and every field of every view that the map pass reads
    (matrices, depth range, tiles, what it leaves out). Lookup settings (PCF, biases) and the
    camera are not in it: they do not change the map."""
    h = hashlib.sha256(caster_digest(scene).encode())
    h.update(repr(int(size)).encode())
    h.update(np.asarray(_map_centre(scene, views), np.float64).tobytes())
    for view in views:
        h.update(repr((view.cube, tuple(view.faces), view.exclude_mesh, view.exclude_light,
                       tuple(map(float, view.depth_range)))).encode())
        h.update(np.ascontiguousarray(view.light_from_world, np.float64).tobytes())
        for projection in view.projections:
            h.update(np.ascontiguousarray(projection, np.float64).tobytes())
    return h.hexdigest()


def _accumulate_visibility(ctx, gbuffer: GBuffer, view: ShadowView, atlas, target_fbo,
                           settings, world_from_camera_view) -> None:
    import moderngl

    program = load_program("fullscreen.vert.glsl", "shadow_visibility.frag.glsl")
    values = visibility_uniforms(settings, view, world_from_camera_view)
    _write_matrix(program, "u_light_from_view", values.pop("light_from_view"))
    _set(program, values)
    if "u_face_rotation" in program:
        program["u_face_rotation"].write(
            np.ascontiguousarray(np.transpose(_FACE_AXES, (0, 2, 1)), np.float32).tobytes())
    bind_textures(program, {"u_position": gbuffer.position, "u_normal": gbuffer.normal,
                            "u_shadow": atlas.texture})
    target_fbo.use()
    ctx.viewport = (0, 0, gbuffer.width, gbuffer.height)
    ctx.enable_only(moderngl.BLEND)
    ctx.blend_func = moderngl.ONE, moderngl.ONE
    quad = fullscreen_quad(ctx, program)
    quad.render()
    quad.release()
    ctx.disable(moderngl.BLEND)


def _shadow_maps(ctx, scene, views: list[ShadowView], settings: ShadowSettings, timer, clock
                 ) -> tuple["shadow_cache.ShadowMaps | None", bool]:
    """A light's maps from `gipipe.backends.gl.shadow_cache`, drawn now when they are not kept
    yet (or ``timer``'s own render drew them: it draws them every frame, so its timings are
    those of a render without reuse). Returns (maps, drawn now); (None, True) when they are
    too large for the cache, for the caller to draw view by view. ``clock`` times the drawing
    (pass "maps")."""
    size = int(settings.shadow_map_size)
    nbytes = len(views) * 6 * size * size * 4   # a strip of six S x S tiles, 32-bit depth
    if not shadow_cache.fits(nbytes):
        shadow_cache.counts["rendered"] += 1
        return None, True
    key = shadow_map_key(scene, views, size)
    maps = shadow_cache.lookup(key)
    if maps is not None and not maps.drawn_by(timer):
        shadow_cache.counts["reused"] += 1
        return maps, False
    if maps is None:
        maps = shadow_cache.store(shadow_cache.ShadowMaps(
            key, [_ShadowAtlas(ctx, size) for _ in views], nbytes), timer)
    with clock("maps"):
        casters = _map_geometry(ctx, scene, _map_centre(scene, views))
        for view, atlas in zip(views, maps.atlases):
            _render_shadow_view(ctx, casters, view, atlas)
        casters.release()
    maps.samples.append(clock.samples["maps"][-1])
    shadow_cache.counts["rendered"] += 1
    return maps, True


def shade_direct(scene, gbuffer: GBuffer, settings: ShadowSettings | None = None,
                 timer: PassTimer | None = None) -> DirectLighting:
    """Direct lighting of every non-dome light at the G-buffer's pixels (module doc).

    timer: optional `PassTimer`; passes `shadow_map_pass(scene)` (drawing the shadow maps, or
    for static ones what drawing the reused maps took), "shadow" (their lookups: visibility)
    and "direct"; ``timer.notes["shadow_maps"]`` counts the lights whose maps were rendered
    and reused (`gipipe.backends.gl.shadow_cache`).
    """
    import moderngl

    settings = settings or ShadowSettings()
    ctx = get_context()
    w, h = gbuffer.width, gbuffer.height
    world_from_camera_view = rigid_camera(gbuffer.camera)[0]
    lights = [l for l in scene.lights if l.type != "dome" and l.emits()
              and not (l.type == "mesh" and l.mesh_index is None)]

    visibility: dict[int, object] = {}
    # Each light's maps and lookups are timed apart and summed into one sample per pass.
    clock = PassTimer(ctx, None if timer is None else timer.clock)
    rendered = reused = 0
    reused_ms = 0.0
    if settings.shadows:
        for index, light in enumerate(lights):
            views = shadow_views(scene, light, settings)
            if not views:
                continue
            target = _take_texture(ctx, (w, h), 2)   # (sum w V, sum w)
            fbo = ctx.framebuffer([target])
            fbo.clear(0.0, 0.0, 0.0, 0.0)
            maps, drew = _shadow_maps(ctx, scene, views, settings, timer, clock)
            if maps is None:   # too large to keep: each view drawn into one strip, then read
                atlas = _atlas(ctx, settings.shadow_map_size)
                casters = _map_geometry(ctx, scene, _map_centre(scene, views))
                for view in views:
                    with clock("maps"):
                        _render_shadow_view(ctx, casters, view, atlas)
                    with clock("lookups"):
                        _accumulate_visibility(ctx, gbuffer, view, atlas, fbo, settings,
                                               world_from_camera_view)
                casters.release()
            else:
                with clock("lookups"):
                    for view, atlas in zip(views, maps.atlases):
                        _accumulate_visibility(ctx, gbuffer, view, atlas, fbo, settings,
                                               world_from_camera_view)
                if not drew:
                    reused_ms += maps.ms
            rendered, reused = rendered + drew, reused + (not drew)
            fbo.release()
            visibility[index] = target
    if timer is not None:
        # Static maps are a one-off cost: reused ones report what drawing them took (as the
        # bake reports its lightmaps'); maps that may move are the cost of this frame.
        drawn_ms = sum(clock.samples.get("maps", []))
        timer.add(shadow_map_pass(scene),
                  drawn_ms + (0.0 if scene.animates_shadows else reused_ms))
        timer.add("shadow", sum(clock.samples.get("lookups", [])))
        timer.notes["shadow_maps"] = {"rendered": rendered, "reused": reused}

    direct = _take_texture(ctx, (w, h), 4)
    with timed(timer, "direct"):
        fbo = ctx.framebuffer([direct])
        fbo.use()
        ctx.viewport = (0, 0, w, h)
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        program = load_program("fullscreen.vert.glsl", "raster_direct.frag.glsl")
        # Light is shaded about the normal-mapped normal (AO passes read the mesh's).
        inputs = {"u_position": gbuffer.position, "u_normal": gbuffer.mapped_normal,
                  "u_albedo": gbuffer.albedo}
        quad = fullscreen_quad(ctx, program)
        ctx.enable_only(moderngl.BLEND)
        ctx.blend_func = moderngl.ONE, moderngl.ONE
        buffers = []
        for index, light in enumerate(lights):
            values = light_uniforms(light, gbuffer.view_from_world)
            values["u_use_visibility"] = int(index in visibility)
            bind_textures(program, {**inputs, "u_visibility": visibility.get(index)})
            if light.type == "mesh":
                buffer = _emitter_buffer(ctx, scene, light, gbuffer.view_from_world)
                buffer.bind_to_storage_buffer(0)
                buffers.append(buffer)
                values["u_polygon_count"] = buffer.size // 80
            _set(program, values)
            fbo.use()
            quad.render()
        ctx.disable(moderngl.BLEND)
        quad.release()
        fbo.release()
        for buffer in buffers:
            buffer.release()
        ambient = _dome_ambient(ctx, scene, gbuffer, world_from_camera_view)
    return DirectLighting(direct=direct, ambient=ambient,
                          visibility=[visibility[k] for k in sorted(visibility)])


def _dome_ambient(ctx, scene, gbuffer: GBuffer, world_from_camera_view: np.ndarray):
    """The dome lights' E(n) / pi per pixel (``dome_ambient.frag.glsl``), RGBA32F; None (no
    pass) without a dome."""
    if not any(light.type == "dome" for light in scene.lights):
        return None
    ambient = _take_texture(ctx, (gbuffer.width, gbuffer.height), 4)
    fbo = ctx.framebuffer([ambient])
    fbo.use()
    ctx.viewport = (0, 0, gbuffer.width, gbuffer.height)
    program = load_program("fullscreen.vert.glsl", "dome_ambient.frag.glsl")
    gbuffer.mapped_normal.use(location=1)
    _set(program, {"u_normal": 1})
    rotation = np.asarray(world_from_camera_view, np.float64)[:3, :3]
    program["u_world_from_view"].write(np.ascontiguousarray(rotation.T, np.float32).tobytes())
    program["u_sh"].write(np.ascontiguousarray(dome_ambient_sh(scene.lights), np.float32)
                          .tobytes())
    quad = fullscreen_quad(ctx, program)
    quad.render()
    quad.release()
    fbo.release()
    return ambient


# Barycentric points per emitting triangle at which its emission texture is averaged: a
# stratified 8 x 8 set (square-root warp), enough for the mean of a texture over a face.
EMITTER_TEXTURE_SAMPLES = 8


def emitter_triangle_radiance(scene, light) -> np.ndarray:
    """(t, 3) radiance of each of a ``mesh`` light's triangles, in `emitter_triangles`' order.

    An emitter textured through its material's emissiveColor emits, per triangle, the mean of
    the texture over that triangle's uvs (bilinear lookups with the texture's wrap modes at
    `EMITTER_TEXTURE_SAMPLES`^2 stratified points), as the reference's textured area emitter
    does on average; otherwise every triangle has ``light.radiance``. Lambert's formula then
    gives each polygon's irradiance exactly for a constant radiance over it, so what is left
    of the texture is its variation within a triangle.
    """
    from scipy.ndimage import map_coordinates


    tri = scene.triangles()
    mask = tri.mesh == light.mesh_index
    mesh = scene.meshes[light.mesh_index]
    texture = scene.materials[mesh.material].emission_texture
    count = int(mask.sum())
    if texture is None or mesh.light_radiance is not None or not tri.has_uv[mask].all():
        return np.broadcast_to(np.asarray(light.radiance, np.float64), (count, 3)).copy()
    uv = tri.uv.reshape(-1, 3, 2)[mask].astype(np.float64)
    k = EMITTER_TEXTURE_SAMPLES
    s, t = np.meshgrid((np.arange(k) + 0.5) / k, (np.arange(k) + 0.5) / k)
    root = np.sqrt(s.ravel())
    weights = np.stack([1 - root, root * (1 - t.ravel()), root * t.ravel()], axis=1)  # (k^2, 3)
    points = np.einsum("sc,tcd->tsd", weights, uv)                                   # (t, k^2, 2)
    values = texture_values(texture)                 # (h, w, 3), row 0 = v 0
    h, w = values.shape[:2]
    rows, cols = points[..., 1] * h - 0.5, points[..., 0] * w - 0.5
    modes = {"repeat": "grid-wrap", "mirror": "mirror", "clamp": "nearest", "black": "constant"}
    out = np.stack([map_coordinates(values[..., c].astype(np.float64), [rows, cols], order=1,
                                    mode=modes.get(texture.wrap_s, "grid-wrap"))
                    for c in range(3)], axis=-1)
    return np.clip(out.mean(axis=1), 0.0, None)


def emitter_polygons(scene, light) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A mesh light's triangles with coplanar fan pairs merged into convex quads.

    Returns corners (p, 4, 3) world (the 4th repeats the 3rd for a triangle), front normals
    (p, 3) and vertex counts (p,) in {3, 4}. Lambert's formula is additive over polygons, so
    merging changes nothing but the cost (one quad instead of two triangles).
    """
    return _emitter_polygons(scene, light)[:3]


def _emitter_polygons(scene, light):
    """`emitter_polygons` and each polygon's radiance (p, 3) (`emitter_triangle_radiance`);
    two triangles merge only where they emit the same radiance."""
    corners, normals = emitter_triangles(scene, light)
    radiance = emitter_triangle_radiance(scene, light)
    out, out_n, counts, out_l = [], [], [], []
    t = 0
    while t < len(corners):
        a, b, c = corners[t]
        if t + 1 < len(corners):
            a2, c2, d = corners[t + 1]
            quad = np.array([a, b, c, d])
            if (np.allclose(a2, a) and np.allclose(c2, c)
                    and float(normals[t] @ normals[t + 1]) > 1 - 1e-9 and _convex(quad, normals[t])
                    and np.allclose(radiance[t], radiance[t + 1], rtol=1e-6, atol=0.0)):
                out.append(quad)
                out_n.append(normals[t])
                counts.append(4)
                out_l.append(radiance[t])
                t += 2
                continue
        out.append(np.array([a, b, c, c]))
        out_n.append(normals[t])
        counts.append(3)
        out_l.append(radiance[t])
        t += 1
    return (np.array(out).reshape(-1, 4, 3), np.array(out_n).reshape(-1, 3), np.array(counts),
            np.array(out_l).reshape(-1, 3))


def _convex(polygon: np.ndarray, normal: np.ndarray) -> bool:
    edges = np.roll(polygon, -1, axis=0) - polygon
    turns = np.cross(edges, np.roll(edges, -1, axis=0)) @ normal
    return bool(np.all(turns > 0) or np.all(turns < 0))


def _emitter_buffer(ctx, scene, light, view_from_world):
    """The storage buffer of raster_direct.frag.glsl's mesh light: 5 vec4 per polygon, the
    vertices (view space; w of the first three: the polygon's radiance over u_light_value's,
    per channel) and (front normal, vertex count)."""
    corners, normals, counts, radiance = _emitter_polygons(scene, light)
    data = np.zeros((len(corners), 5, 4), np.float32)
    data[:, :4, :3] = corners @ view_from_world[:3, :3].T + view_from_world[:3, 3]
    data[:, 4, :3] = normals @ view_from_world[:3, :3].T
    data[:, 4, 3] = counts
    value = np.asarray(light.radiance, np.float64)
    data[:, :3, 3] = np.divide(radiance, value, out=np.zeros_like(radiance), where=value > 0)
    return ctx.buffer(data.tobytes())


def shadow_map_pass(scene=None) -> str:
    """The name of the shadow-map pass: ``static_shadow_maps``, a one-off cost
    (`gipipe.backends.base.is_one_off_pass`), unless the stage animates a light or a caster
    (``scene.animates_shadows``): then ``shadow_maps``, a per-frame cost."""
    return "shadow_maps" if getattr(scene, "animates_shadows", False) else "static_shadow_maps"


def lighting_passes(scene=None) -> tuple[Pass, Pass, Pass]:
    """`shade_direct`'s passes: the shadow maps (`shadow_map_pass`), the visibility they give,
    then the light (the raw direct light and the dome's ambient E(n) / pi)."""
    return (Pass(shadow_map_pass(scene), writes=("shadow_maps",)),
            Pass("shadow", reads=("position", "normal", "shadow_maps"), writes=("visibility",)),
            Pass("direct", reads=("position", "mapped_normal", "albedo", "visibility"),
                 writes=("direct_light", "ambient")))


def direct_radiance(lighting: DirectLighting | None, albedo: np.ndarray,
                    geometry: np.ndarray) -> np.ndarray:
    """(h, w, 3) raster's ``direct`` AOV read back from `shade_direct`'s targets: the shadowed
    direct light plus the dome's ambient times ``albedo`` (h, w, 3) where ``geometry`` (h, w, 1)
    is set; 0 without lighting (an AO-only plan)."""
    direct = np.zeros_like(albedo)
    if lighting is not None:
        direct = read_texture(lighting.direct)[..., :3]
        if lighting.ambient is not None:
            direct = direct + read_texture(lighting.ambient)[..., :3] * albedo * geometry
    # No replacement of non-finite values: `Backend.render` refuses an image that has any, with
    # their count, so a NaN from the shaders is found rather than painted black.
    return direct
