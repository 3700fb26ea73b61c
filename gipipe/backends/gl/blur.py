"""Geometry-aware filters shared by the ``ssao`` and ``ssdo`` backends.

The thesis (Alisavakis 2018, ch. 3.3.5) follows its SSAO/SSDO pass with "a geometry-aware
technique that preserves hard edges": a blur that rejects neighbours whose view-space normal or
depth differ from the pixel's (Segovia et al. 2006). Here:

- `geometry_aware_blur`: gipipe's blur (not the thesis', which is `gipipe.backends.gl.thesis`):
  ``iterations`` x separable (horizontal then vertical) stride-1 Gaussian taps; a neighbour is
  kept when ``|dnx| + |dny| <= normal_threshold`` on the view-space normals (default 0.1; the
  thesis' 0.1 is on its stereographic-encoded normals, a looser test) and
  ``|d depth| <= depth_threshold`` (the backends pass 0.2 AO radii in world units,
  `gipipe.backends.gl.screen_space.blur_thresholds`, so the blur does not depend on the
  stage's scale; the thesis has 0.2 world units at its radius 0.3). The kept weights are renormalised
  (``blur.frag.glsl``).
- `downsample_gbuffer`: the G-buffer at 1/2 or 1/4 resolution, one full-resolution texel per
  block (the nearest to the camera), so the AO pass itself runs at the reduced resolution
  (gipipe's reading of the thesis' "reduce the resolution", ch. 3.3.6, whose AO pass is at full
  resolution and whose blur targets alone are reduced) (``ssao_downsample.frag.glsl``).
  Measured against folding it into the AO pass
  (the AO pass reading the full-resolution G-buffer, each AO texel picking its block's nearest
  texel): 19 + 52 = 71 ms for this pass + a 16-sample AO pass at 640x360 vs 102 ms folded
  (llvmpipe, one process, best of 8): the samples' scattered reads miss the cache 4x as often in
  the full-resolution targets, which costs more than the pass saves.
- `depth_aware_upsample`: back to full resolution with bilinear weights restricted to texels
  within the blur's depth threshold (``upsample_common.glsl``; depth only, see there why), as a
  pass of its own when no composition pass follows; otherwise the composition upsamples as it
  composes (`upsample_bindings`, `gipipe.backends.gl.screen_space.composite`).

Every function draws with the shared context and returns textures owned by a `Targets` list, so
the caller releases everything of a frame at once.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from gipipe.backends.gl.context import bind_textures, fullscreen_quad, get_context, load_program

VERTEX_SHADER = "fullscreen.vert.glsl"


# Allocating a 1280x720 RGBA32F texture costs ~75 ms on llvmpipe here (more than a blur pass),
# so frame targets come from a pool kept across frames and renders, as a real-time renderer
# allocates its render targets once. Sizes not used by the last `_POOL_SIZES` renders are freed.
_pool: dict = {}           # (size, components) -> list of free textures
_POOL_SIZES = 8


@dataclass
class Targets:
    """The GL objects one frame uses: pooled textures (every pass writes all their texels, so
    they need no clearing), and framebuffers / vertex arrays; `release` returns or frees them."""

    objects: list = field(default_factory=list)
    textures: list = field(default_factory=list)

    def texture(self, size: tuple[int, int], components: int = 4):
        """A float32 texture, nearest filtering, no wrap (reads outside are never made)."""
        import moderngl

        key = (tuple(int(x) for x in size), int(components))
        free = _pool.get(key)
        if free:
            texture = free.pop()
        else:
            texture = get_context().texture(key[0], key[1], dtype="f4")
            texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
            texture.repeat_x = texture.repeat_y = False
        self.textures.append((key, texture))
        return texture

    def constant(self, value=(0.0, 0.0, 0.0, 0.0)):
        """A 1x1 RGBA texture holding ``value`` (stands in for an input a pass does not need)."""
        import numpy as np

        texture = self.texture((1, 1))
        texture.write(np.asarray(value, np.float32).tobytes())
        return texture

    def release(self) -> None:
        for obj in reversed(self.objects):
            obj.release()
        self.objects.clear()
        for key, texture in self.textures:
            _pool.setdefault(key, []).append(texture)
            _pool[key] = _pool.pop(key)          # most recently used last
        self.textures.clear()
        sizes = list(dict.fromkeys(size for size, _ in _pool))
        for old in sizes[:-_POOL_SIZES]:
            for key in [k for k in _pool if k[0] == old]:
                for texture in _pool.pop(key):
                    texture.release()


def draw(targets: Targets, program, outputs: list, inputs: dict, uniforms: dict) -> None:
    """One full-screen pass: bind ``inputs`` (uniform name -> texture) to texture units, set the
    ``uniforms`` the program kept (unused ones are optimised away), draw into ``outputs``."""
    import moderngl

    ctx = get_context()
    fbo = ctx.framebuffer(color_attachments=outputs)
    targets.objects.append(fbo)
    bind_textures(program, inputs)
    for name, value in uniforms.items():
        if name not in program:
            continue
        if hasattr(value, "tobytes"):
            program[name].write(value.tobytes())
        else:
            program[name].value = value
    fbo.use()
    ctx.viewport = (0, 0) + tuple(outputs[0].size)
    ctx.disable(moderngl.DEPTH_TEST | moderngl.BLEND)
    vao = fullscreen_quad(ctx, program)
    targets.objects.append(vao)
    vao.render(moderngl.TRIANGLES, vertices=3)


def ambient_of(targets: Targets, lighting):
    """The raster pass' per-pixel dome ambient E(n) / pi (`DirectLighting.ambient`), or a
    black texture without one."""
    if lighting is None or lighting.ambient is None:
        return targets.constant()
    return lighting.ambient


def geometry_aware_blur(targets: Targets, source, key, iterations: int, radius: int,
                        normal_threshold: float, depth_threshold: float, packed: bool):
    """``iterations`` x (horizontal + vertical) blur passes of ``source``; returns the result.

    source: RGBA32F at the AO resolution; packed: source is (value, depth, nx, ny) (SSAO),
    otherwise all four channels are blurred and ``key`` is the (depth, nx, ny, valid) texture.
    radius: taps on each side (pixels at the AO resolution); thresholds as in the module doc.
    """
    if iterations <= 0:
        return source
    program = load_program(VERTEX_SHADER, "blur.frag.glsl",
                           {"BLUR_RADIUS": int(radius), "PACKED_KEY": bool(packed)})
    inputs = {} if packed else {"u_key": key}
    ping = targets.texture(source.size)
    pong = targets.texture(source.size)
    # Packed, the last pass keeps (value, depth) only: what the upsample reads (an RG32F tap
    # costs less than an RGBA32F one on llvmpipe) and all the AO AOV needs.
    last = targets.texture(source.size, 2) if packed else pong
    current = source
    for iteration in range(iterations):
        final = iteration == iterations - 1
        for step, output in (((1, 0), ping), ((0, 1), last if final else pong)):
            draw(targets, program, [output], {"u_source": current, **inputs},
                 {"u_step": step, "u_normal_threshold": float(normal_threshold),
                  "u_depth_threshold": float(depth_threshold)})
            current = output      # each pass reads the other texture: two suffice
    return current


@dataclass
class LowResolution:
    """The G-buffer at the AO resolution: RGBA32F textures (radiance only when asked)."""

    position: object
    normal: object
    radiance: object = None


def ao_resolution(size: tuple[int, int], downsampling: int) -> tuple[int, int]:
    """(w, h) of the AO targets: the G-buffer's size divided by 2^downsampling, rounded up."""
    factor = 1 << int(downsampling)
    return (-(-size[0] // factor), -(-size[1] // factor))


def downsample_gbuffer(targets: Targets, gbuffer, downsampling: int, lighting=None,
                       sender_mode: int = 0) -> LowResolution:
    """The G-buffer's position and normal at 1/2^downsampling; with ``lighting`` (the raster
    pass' `DirectLighting`) also the SSDO sender radiance (``ss_sender_radiance``, mode
    ``sender_mode``)."""
    import numpy as np

    factor = 1 << int(downsampling)
    size = ao_resolution(gbuffer.size, downsampling)
    with_radiance = lighting is not None
    program = load_program(VERTEX_SHADER, "ssao_downsample.frag.glsl",
                           {"DOWNSAMPLE_FACTOR": factor, "DOWNSAMPLE_RADIANCE": with_radiance})
    low = LowResolution(targets.texture(size), targets.texture(size))
    outputs = [low.position, low.normal]
    # The nearest texel of each block is picked on the R32F depth (gathered 2x2 at a time), then
    # only its position and normal are read (``ssao_downsample.frag.glsl``).
    inputs = {"u_depth": gbuffer.depth, "u_position": gbuffer.position, "u_normal": gbuffer.normal}
    uniforms = {}
    if with_radiance:
        low.radiance = targets.texture(size)
        outputs.append(low.radiance)
        inputs.update(u_direct=lighting.direct, u_emission=gbuffer.emission,
                      u_albedo=gbuffer.albedo,
                      u_ambient=lighting.ambient if lighting.ambient is not None
                      else targets.constant())
        uniforms.update(u_sender_mode=int(sender_mode))
    draw(targets, program, outputs, inputs, uniforms)
    return low


def upsample_bindings(source, key, gbuffer, downsampling: int, depth_threshold: float,
                      background) -> tuple[dict, dict]:
    """(textures, uniforms) that ``upsample_common.glsl`` reads, for `depth_aware_upsample` and
    the composition pass that upsamples as it composes
    (`gipipe.backends.gl.screen_space.composite`).

    source, key: the effect (and, unpacked, its key) at the AO resolution; the shader gathers
    2x2 of their texels at the image's edge, so they are set to clamp, not wrap (the pool's
    textures do already; a caller's own, e.g. GTAO's, may not).
    """
    for texture in (source,) if key is None else (source, key):
        if texture.repeat_x or texture.repeat_y:   # setting it anyway costs a GL state change
            texture.repeat_x = texture.repeat_y = False
    textures = {"u_source": source, "u_depth": gbuffer.depth}
    if key is not None:
        textures["u_key"] = key
    uniforms = {"u_factor": 1 << int(downsampling), "u_depth_threshold": float(depth_threshold),
                "u_background": tuple(float(x) for x in background)}
    return textures, uniforms


def depth_aware_upsample(targets: Targets, source, key, gbuffer, downsampling: int,
                         normal_threshold: float, depth_threshold: float, packed: bool,
                         background=(1.0, 0.0, 0.0, 0.0)):
    """``source`` (AO resolution) at the G-buffer's resolution; ``background`` on the sky.
    Packed sources give an R32F result holding the value only. ``normal_threshold`` is not used
    (the test is depth only, ``upsample_common.glsl``); it stays for the blur's signature."""
    program = load_program(VERTEX_SHADER, "upsample.frag.glsl", {"PACKED_KEY": bool(packed)})
    # Packed (AO only): nothing after the upsample needs the key, so the full-resolution target
    # is R32F; writing it costs a third of writing RGBA32F on llvmpipe.
    output = targets.texture(gbuffer.size, 1 if packed else 4)
    textures, uniforms = upsample_bindings(source, key, gbuffer, downsampling, depth_threshold,
                                           background)
    draw(targets, program, [output], textures, uniforms)
    return output
