"""The G-buffer every GL backend starts from, shared by all of them.

`render_gbuffer` rasterises the scene once through `gipipe.scene.camera.Camera`'s window, so pixel
(i, j) of every target is the camera's pixel (i, j) (row 0 = top after `GBuffer.read`; the GL
textures themselves are bottom-up). Targets, all float32:

    depth     R32F     linear view depth: distance along -Z in world units; 0 on the background
    normal    RGBA32F  view-space unit shading normal from the mesh, turned towards the viewer on
                       every back face (what the reference's AO is taken about: every AO pass
                       reads it); w = 1 on geometry, 0 on the background
    mapped_normal RGBA32F  ``normal`` perturbed by the material's tangent-space normal map
                       (equal to ``normal`` without one): what light is shaded with (raster
                       direct, the dome's ambient, the bake's view); w = 1 on geometry
    position  RGBA32F  view-space position (world units), w = 1 on geometry
    albedo    RGBA32F  linear diffuse albedo (textured where the material has a diffuse texture,
                       times the filtered normal map's length, gbuffer.frag.glsl);
                       0 on the back of single-sided meshes and on light shapes (neither reflects);
                       w = 1 where a front face is seen, 0.5 a back face, 0 the background
    emission  RGBA32F  emitted radiance of the visible face (front faces only: one-sided
                       emitters); the dome's radiance on the background (`dome_radiance`), w = 0

The AOV contract's conventions (`gipipe.backends.base`) are applied here, once for every GL
backend: sphere / rect / disk lights are drawn as geometry (`gipipe.scene.lightshapes`: black,
emitting, occluding), a single-sided back face gets albedo 0, and the background carries the
dome's radiance in ``emission``.

"View space" is the camera's *rigid* frame (`Camera.frame`: a scale, shear or mirror in the camera
transform is not applied, as in usd-core; see `gipipe.scene.camera.camera_frame`), so lengths in it
are world units.

Precision: a camera-relative frame, as engines use. Positions are recentred on the camera's
position in float64 (``p_local = p_world - eye``, world units, no rescale) before the cast to
float32, and the local -> view matrix (a rotation for the scene camera) is composed in float64,
so a scene 1e5 sizes from the origin or at scale 1e-4..1e4 rasterises like one at the origin, and
geometry near the camera keeps float32's relative precision at its own distance from the eye,
whatever else the scene holds. (Recentring on the scene-bounds centre and dividing by the
diagonal instead rounded the near box of stages/hard/depth_range.usda, 2 units from a camera
whose scene spans 4.4e6, by up to 0.06 world units.) World units in float32 cover any range a
stage can have (a 1e7-unit clip range is 1e7, squared 1e14; float32 reaches 3e38). The depth
*test* runs on a log map of view depth (see gbuffer.frag.glsl), so a [1, 1e7] clip range does not
stair-step; the stored depth is the float32 view depth itself.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np

from gipipe.backends.gl.context import bind_textures, get_context, load_program, timed
from gipipe.backends.passes import Pass
from gipipe.scene.camera import Camera
from gipipe.scene.lights import dome_background, dome_radiance
from gipipe.scene.lightshapes import light_shapes

GBUFFER_TARGETS = ("depth", "normal", "position", "albedo", "emission", "mapped_normal")
_WRAP_MODES = {"repeat": 0, "mirror": 1, "clamp": 2, "black": 3}


# --------------------------------------------------------------------------------------------
# Camera decomposition
# --------------------------------------------------------------------------------------------

def rigid_camera(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(rigid camera_to_world (4, 4), projection (4, 4)) of a camera, float64.

    The rigid frame is `Camera.frame` (`gipipe.scene.camera.camera_frame` owns what a scale in the
    camera transform means: nothing, as in usd-core), so view-space lengths are world units,
    the clipping range is the authored one, and ``projection @ inv(rigid)`` draws the pixels of
    ``camera.primary_rays()``.
    """
    return camera.frame, camera.projection_matrix()


def rigid_view_from_world(rigid: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (rotation + translation) 4x4, exactly (no general inverse)."""
    out = np.eye(4)
    out[:3, :3] = rigid[:3, :3].T
    out[:3, 3] = -rigid[:3, :3].T @ rigid[:3, 3]
    return out


# --------------------------------------------------------------------------------------------
# Geometry on the GPU (uploaded once per scene and context)
# --------------------------------------------------------------------------------------------

@dataclass
class MeshDraw:
    """One draw call: corners [first, first + count) of the scene buffers (one mesh)."""

    first: int
    count: int
    mesh: int
    material: int
    double_sided: bool
    albedo: np.ndarray
    emission: np.ndarray
    albedo_texture: object = None       # (moderngl.Texture, (wrap_s, wrap_t)) or None
    emission_texture: object = None
    normal_texture: object = None       # tangent-space normal map, as albedo_texture
    light: str | None = None            # a light shape (`gipipe.scene.lightshapes`):
                                        # the light's path
    # An opacity cutout or partial opacity: (moderngl.Texture of the thresholded mask or of the
    # opacity, or None for a constant opacity, (wrap_s, wrap_t), that constant: 0 for a
    # surface cut out everywhere); None for an opaque material.
    cutout: object = None


@dataclass(eq=False)
class SceneGeometry:
    """The scene's corner-expanded triangles in GPU buffers, recentred on the camera.

    ``p_local = (p_world - centre) / scale`` (float64, then float32), with centre = the scene
    camera's position and scale = 1 (module doc: Precision); `world_from_local` is the
    float64 matrix that undoes it. positions/normals/uv: moderngl Buffers of float32 corners:
    the scene's ``scene_corners`` first (the order of ``scene.triangles()`` sorted by mesh),
    then the light shapes' (draws with ``light`` set; mesh = -1).
    """

    centre: np.ndarray
    scale: float
    positions: object
    normals: object
    uv: object
    draws: list[MeshDraw]
    corner_count: int
    scene_corners: int = 0
    _vaos: dict = field(default_factory=dict)

    @property
    def world_from_local(self) -> np.ndarray:
        m = np.eye(4) * self.scale
        m[3, 3] = 1.0
        m[:3, 3] = self.centre
        return m

    def vertex_array(self, program):
        """A VertexArray binding whichever of in_position / in_normal / in_uv ``program`` uses."""
        key = program.glo
        vao = self._vaos.get(key)
        if vao is None:
            content = [(buf, fmt, name) for buf, fmt, name in (
                (self.positions, "3f", "in_position"), (self.normals, "3f", "in_normal"),
                (self.uv, "2f", "in_uv")) if name in program]
            vao = get_context().vertex_array(program, content)
            self._vaos[key] = vao
        return vao


_geometry_cache: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def camera_frame_centre(scene) -> np.ndarray:
    """(3,) float64: the scene camera's position (the bounds centre for a stage with none)."""
    if scene.camera is not None:
        return scene.camera.position
    return 0.5 * (np.asarray(scene.bounds[0], np.float64) + np.asarray(scene.bounds[1], np.float64))


def _corner_order(tri) -> tuple[np.ndarray, np.ndarray]:
    """The order of the geometry buffer's scene corners: triangle indices sorted by mesh, and
    the corner indices into ``tri.positions`` they give."""
    order = np.argsort(tri.mesh, kind="stable")   # already mesh-ordered; stays cheap if so
    return order, (3 * order[:, None] + np.arange(3)).ravel()


def corner_positions(scene) -> np.ndarray:
    """(corner_count, 3) float64 world positions of `scene_geometry`'s corners, in its buffer
    order (the scene's corners, then the light shapes'), for passes that recentre the geometry
    elsewhere than on the camera (raster's shadow maps)."""
    tri = scene.triangles()
    shapes = [np.asarray(shape.positions, np.float64) for shape in light_shapes(scene.lights)]
    return np.concatenate([np.asarray(tri.positions[_corner_order(tri)[1]], np.float64),
                           *shapes]).reshape(-1, 3)


def scene_geometry(scene) -> SceneGeometry:
    """The scene's `SceneGeometry`, uploaded on first use and cached with the scene."""
    cached = _geometry_cache.get(scene)
    if cached is not None:
        return cached
    ctx = get_context()
    tri = scene.triangles()
    centre = camera_frame_centre(scene)
    scale = 1.0
    order, corners = _corner_order(tri)
    local = ((tri.positions[corners] - centre) / scale).astype(np.float32)
    normals = np.ascontiguousarray(tri.normals[corners], np.float32)
    uv = np.ascontiguousarray(tri.uv[corners], np.float32)
    mesh_of_tri = tri.mesh[order]
    draws = []
    textures: dict = {}
    starts = np.flatnonzero(np.r_[True, mesh_of_tri[1:] != mesh_of_tri[:-1]])
    ends = np.r_[starts[1:], len(mesh_of_tri)]
    for start, end in zip(starts, ends):
        index = int(mesh_of_tri[start])
        mesh = scene.meshes[index]
        material = scene.materials[mesh.material]
        emission = material.emission
        emission_texture = material.emission_texture
        if mesh.light_radiance is not None:   # MeshLightAPI: the light's radiance wins
            emission, emission_texture = np.asarray(mesh.light_radiance, float), None
        draws.append(MeshDraw(
            first=3 * int(start), count=3 * int(end - start), mesh=index,
            material=mesh.material, double_sided=bool(mesh.double_sided),
            albedo=np.asarray(material.diffuse, np.float64),
            emission=np.asarray(emission, np.float64),
            albedo_texture=_upload_texture(ctx, material.diffuse_texture, textures),
            emission_texture=_upload_texture(ctx, emission_texture, textures),
            normal_texture=_upload_texture(ctx, material.normal_texture, textures,
                                          unit=True),
            cutout=_upload_cutout(ctx, material, textures)))
    scene_corners = len(corners)
    local, normals, uv = [local], [normals], [uv]
    first = scene_corners
    for shape in light_shapes(scene.lights):
        count = len(shape.positions)
        local.append(((shape.positions - centre) / scale).astype(np.float32))
        normals.append(shape.normals.astype(np.float32))
        uv.append(np.zeros((count, 2), np.float32))
        draws.append(MeshDraw(first=first, count=count, mesh=-1, material=-1, double_sided=False,
                              albedo=np.zeros(3), emission=shape.radiance, light=shape.path))
        first += count
    local, normals, uv = (np.ascontiguousarray(np.concatenate(a), np.float32)
                          for a in (local, normals, uv))
    geometry = SceneGeometry(centre=centre, scale=float(scale),
                             positions=ctx.buffer(local.tobytes()),
                             normals=ctx.buffer(normals.tobytes()), uv=ctx.buffer(uv.tobytes()),
                             draws=draws, corner_count=first, scene_corners=scene_corners)
    _geometry_cache[scene] = geometry
    return geometry


def texture_values(texture) -> np.ndarray:
    """(h, w, 3) float32 value of a `gipipe.scene.Texture` (scale, bias and output applied),
    rows flipped so row 0 is v = 0 (GL's bottom row)."""
    image = np.asarray(texture.image, np.float64)
    channels = image.shape[2]
    rgba = np.zeros(image.shape[:2] + (4,))
    if channels >= 3:
        rgba[..., :3] = image[..., :3]
    else:
        rgba[..., :3] = image[..., :1]
    rgba[..., 3] = image[..., 3] if channels in (2, 4) else 1.0
    if channels == 2:
        rgba[..., 3] = image[..., 1]
    rgba = rgba * np.asarray(texture.scale) + np.asarray(texture.bias)
    if texture.output in ("r", "g", "b", "a"):
        rgb = np.repeat(rgba[..., "rgba".index(texture.output)][..., None], 3, axis=2)
    else:
        rgb = rgba[..., :3]
    return np.ascontiguousarray(rgb[::-1], np.float32)


def _upload_texture(ctx, texture, cache: dict, unit: bool = False):
    """(mipmapped moderngl texture, wrap modes) of a `gipipe.scene.Texture`, uploaded once.

    unit: a normal map; each texel is normalised before the mipmaps are built, so that a
    filtered lookup's length < 1 measures only how much the normals under the pixel spread
    (Toksvig, "Mipmapping Normal Maps", 2005), which the G-buffer folds into the albedo.
    """
    if texture is None:
        return None
    key = (id(texture), unit)
    if key not in cache:
        values = texture_values(texture)
        if unit:
            # A texel without a direction (zero length) is the unmapped normal (0, 0, 1), as in
            # the reference's gipipe_normalmap; left at 0 its Toksvig length blackened it.
            length = np.linalg.norm(values, axis=2, keepdims=True)
            unmapped = np.broadcast_to(np.float32([0.0, 0.0, 1.0]), values.shape).copy()
            values = np.ascontiguousarray(np.divide(values, length, out=unmapped,
                                                    where=length > 0), np.float32)
        h, w = values.shape[:2]
        gl_texture = ctx.texture((w, h), 3, values.tobytes(), dtype="f4")
        gl_texture.build_mipmaps()
        import moderngl

        gl_texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        wrap = (_WRAP_MODES.get(texture.wrap_s, 0), _WRAP_MODES.get(texture.wrap_t, 0))
        cache[key] = (gl_texture, wrap)
    return cache[key]


def _upload_cutout(ctx, material, cache: dict):
    """(opacity texture or None, wrap, constant opacity) of a cut-out material
    (`Material.cutout_mask`: 1 where the surface is present, nearest-filtered as the
    reference's mask BSDF) or a partially transparent one (`Material.opacity_image`, linear as
    the reference's presence BSDF); None when opaque."""
    import moderngl

    partial = material.partially_transparent
    if not (material.cutout or partial):
        return None
    key = ("cutout", id(material))
    if key not in cache:
        image = material.opacity_image() if partial else material.cutout_mask()
        if image is None:
            cache[key] = (None, (0, 0), float(np.clip(material.opacity, 0, 1)) if partial else 0.0)
        else:
            rows = np.ascontiguousarray(image[::-1], np.float32)     # row 0 = v 0 in GL
            texture = ctx.texture((rows.shape[1], rows.shape[0]), 1, rows.tobytes(), dtype="f4")
            filtering = moderngl.LINEAR if partial else moderngl.NEAREST
            texture.filter = (filtering, filtering)
            tex = material.opacity_texture
            cache[key] = (texture, (_WRAP_MODES.get(tex.wrap_s, 0), _WRAP_MODES.get(tex.wrap_t, 0)),
                          1.0)
    return cache[key]


def cutout_samplers(program, draw: MeshDraw) -> dict:
    """Set ``draw``'s cutout uniforms (material_common.glsl) on ``program``; returns the
    sampler it needs ({} when none), for `bind_textures` with the pass's other samplers."""
    cutout = draw.cutout
    _set_if(program, "u_cutout", int(cutout is not None))
    if cutout is None:
        return {}
    _set_if(program, "u_has_cutout_texture", int(cutout[0] is not None))
    _set_if(program, "u_cutout_seed", int(draw.mesh) & 7)
    if cutout[0] is None:
        _set_if(program, "u_cutout_opacity", cutout[2])
        return {}
    _set_if(program, "u_cutout_wrap", cutout[1])
    return {"u_cutout_texture": cutout[0]}


# --------------------------------------------------------------------------------------------
# The G-buffer
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)
class GBuffer:
    """The G-buffer targets (see the module doc) and the camera they were rendered with.

    view_from_world: (4, 4) float64 rigid view matrix (world units); projection: (4, 4) float64
    clip-from-view matrix of *this* view space (``camera.projection_matrix()`` of the rigid
    `Camera.frame`; use it to project view-space points).
    """

    width: int
    height: int
    depth: object
    normal: object
    position: object
    albedo: object
    emission: object
    mapped_normal: object
    camera: Camera
    view_from_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    projection: np.ndarray = field(default_factory=lambda: np.eye(4))
    framebuffer: object = None
    depth_attachment: object = None
    background_framebuffer: object = None
    pooled: bool = False    # from `render_gbuffer`: `release` returns the targets to the pool

    @property
    def size(self) -> tuple[int, int]:
        return (self.width, self.height)

    @property
    def orthographic(self) -> bool:
        return self.camera.projection == "orthographic"

    def read(self, name: str) -> np.ndarray:
        """(h, w, c) float32 copy of target ``name``, row 0 = the TOP of the image."""
        if name not in GBUFFER_TARGETS:
            raise KeyError(f"no G-buffer target {name!r}; targets: {', '.join(GBUFFER_TARGETS)}")
        return read_texture(getattr(self, name))

    def release(self) -> None:
        names = GBUFFER_TARGETS + ("framebuffer", "depth_attachment", "background_framebuffer")
        if self.pooled and self.framebuffer is not None:
            _return_targets(self.size, {name: getattr(self, name) for name in names})
            for name in names:
                setattr(self, name, None)
            return
        for name in names:
            obj = getattr(self, name)
            if obj is not None:
                obj.release()
                setattr(self, name, None)


# A frame's G-buffer targets go back to this pool on release and the next frame of the same
# size takes them, so a timed frame measures rendering, not allocation (llvmpipe spends ~75 ms
# on a fresh 1280x720 float texture). Free sets are kept for the `_POOL_SIZES` most recently
# used sizes, at most `_POOL_DEPTH` each (a frame holds one G-buffer, SSDO's peel one more).
_POOL_SIZES = 2
_POOL_DEPTH = 2
_target_pool: dict = {}     # (w, h) -> [ {name: GL object} ]


def gbuffer_textures(ctx, size: tuple[int, int]) -> dict:
    """{name: texture} for `GBUFFER_TARGETS` at ``size`` (w, h): float32, nearest, clamped."""
    import moderngl

    w, h = size
    targets = {"depth": ctx.texture((w, h), 1, dtype="f4")}
    for name in GBUFFER_TARGETS[1:]:
        targets[name] = ctx.texture((w, h), 4, dtype="f4")
    for texture in targets.values():
        texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
        texture.repeat_x = texture.repeat_y = False
    return targets


def _take_targets(ctx, size: tuple[int, int]) -> dict:
    free = _target_pool.get(size)
    if free:
        return free.pop()
    w, h = size
    targets = gbuffer_textures(ctx, size)
    targets["depth_attachment"] = ctx.depth_renderbuffer((w, h))
    targets["framebuffer"] = ctx.framebuffer([targets[name] for name in GBUFFER_TARGETS],
                                             targets["depth_attachment"])
    # The sky's emission is cleared to the dome's radiance through this one-target framebuffer.
    targets["background_framebuffer"] = ctx.framebuffer([targets["emission"]])
    return targets


def _return_targets(size: tuple[int, int], targets: dict) -> None:
    free = _target_pool.pop(size, [])
    free.append(targets)
    _target_pool[size] = free                  # most recently used last
    while len(free) > _POOL_DEPTH:
        _release_all(free.pop(0))
    for old in list(_target_pool)[:-_POOL_SIZES]:
        for stale in _target_pool.pop(old):
            _release_all(stale)


def _release_all(targets: dict) -> None:
    for name in ("background_framebuffer", "framebuffer", "depth_attachment") + GBUFFER_TARGETS:
        targets[name].release()


def read_texture(texture) -> np.ndarray:
    """(h, w, c) float32 copy of a float texture, flipped to row 0 = top."""
    w, h = texture.size
    data = np.frombuffer(texture.read(), np.float32).reshape(h, w, texture.components)
    return np.ascontiguousarray(data[::-1])


def gbuffer_pass() -> Pass:
    """The G-buffer pass (`render_gbuffer`): it writes every G-buffer target."""
    return Pass("gbuffer", writes=GBUFFER_TARGETS)


def render_gbuffer(scene, camera: Camera | None = None, timer=None) -> GBuffer:
    """Rasterise ``scene`` through ``camera`` (default ``scene.camera``) into a `GBuffer`.

    timer: an optional `PassTimer`; the pass is timed as "gbuffer".
    """
    import moderngl

    camera = camera or scene.camera
    ctx = get_context()
    geometry = scene_geometry(scene)
    w, h = camera.resolution
    targets = _take_targets(ctx, (int(w), int(h)))
    fbo, background_fbo = targets["framebuffer"], targets["background_framebuffer"]
    background = tuple(float(x) for x in dome_radiance(scene.lights)) + (0.0,)
    # A textured dome's sky: its radiance along each pixel's primary ray (GL rows bottom-up).
    sky = dome_background(scene.lights, camera.primary_rays()[1])
    if sky is not None:
        sky = np.concatenate([sky, np.zeros(sky.shape[:2] + (1,))], axis=-1)[::-1]
        sky = np.ascontiguousarray(sky, np.float32).tobytes()

    rigid, projection = rigid_camera(camera)
    view_from_world = rigid_view_from_world(rigid)
    program, vao = geometry_program("gbuffer.frag.glsl", geometry, camera, view_from_world,
                                    projection)

    with timed(timer, "gbuffer"):
        fbo.use()
        ctx.viewport = (0, 0, w, h)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        background_fbo.clear(*background)
        if sky is not None:
            targets["emission"].write(sky)
        fbo.use()
        ctx.enable_only(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        for d in geometry.draws:
            set_draw_material(program, d)
            samplers = {}
            for name, tex in (("albedo", d.albedo_texture), ("emission", d.emission_texture),
                              ("normal", d.normal_texture)):
                _set_if(program, f"u_has_{name}_texture", int(tex is not None))
                if tex is not None:
                    samplers[f"u_{name}_texture"] = tex[0]
                    _set_if(program, f"u_{name}_wrap", tex[1])
            bind_textures(program, {**samplers, **cutout_samplers(program, d)})
            vao.render(moderngl.TRIANGLES, vertices=d.count, first=d.first)
        ctx.disable(moderngl.DEPTH_TEST)
    return GBuffer(width=w, height=h, camera=camera, view_from_world=view_from_world,
                   projection=projection, pooled=True, **targets)


def geometry_program(fragment: str, geometry, camera: Camera, view_from_world: np.ndarray,
                     projection: np.ndarray, **uniforms):
    """(program, vertex array) of ``gbuffer.vert.glsl`` + ``fragment`` over ``geometry`` (a
    `scene_geometry`), with the camera's matrices and depth mapping set: what the G-buffer and
    SSDO's second depth layer share. ``uniforms``: the fragment shader's own, by name."""
    program = load_program("gbuffer.vert.glsl", fragment)
    model_view = view_from_world @ geometry.world_from_local
    program["u_model_view"].write(np.ascontiguousarray(model_view.T, np.float32).tobytes())
    program["u_projection"].write(np.ascontiguousarray(projection.T, np.float32).tobytes())
    program["u_normal_to_view"].write(
        np.ascontiguousarray(view_from_world[:3, :3].T, np.float32).tobytes())
    values = {"u_orthographic": int(camera.projection == "orthographic"),
              "u_depth_range": (float(camera.near), float(camera.far)), **uniforms}
    for name, value in values.items():
        _set_if(program, name, value)
    return program, geometry.vertex_array(program)


def set_draw_material(program, draw) -> None:
    """The uniforms of one draw's material that every geometry pass reads: its sidedness,
    albedo and emission (the textures are the pass's own)."""
    program["u_double_sided"].value = int(draw.double_sided)
    program["u_albedo"].value = tuple(float(x) for x in draw.albedo)
    program["u_emission"].value = tuple(float(x) for x in draw.emission)


def _set_if(program, name: str, value) -> None:
    """Set a uniform the compiler kept (unused ones are optimised away)."""
    if name in program:
        program[name].value = value
