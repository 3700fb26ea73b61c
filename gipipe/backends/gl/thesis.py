"""The thesis' SSAO and SSDO exactly as its appendix computes them (``method = "thesis"``).

Alisavakis 2018, *Real Time Graphics Rendering Capabilities of Modern Game Engines*, appendix
(shaders "Dissertation/SSAO" and "Dissertation/SSDO", scripts ``SSAO`` and ``SSDO``), restated as
formulas in the shaders ``ssao_thesis.frag.glsl``, ``ssdo_thesis.frag.glsl``,
``thesis_blur.frag.glsl`` and ``thesis_composite.frag.glsl`` (shared code in
``thesis_common.glsl``). Passes, as the thesis' C# scripts chain them:

    ao          full resolution: the hash kernel, the thesis' formula (and SSDO's bounce)
    blur        ``blur`` > 0: horizontal, then vertical, into targets of
                (w >> downsampling, h >> downsampling), read back bilinearly; taps at
                1..4 x ``blur`` texels of the source, weights 5:4:3:2:1, each kept only when
                the encoded normals differ by < 0.1 and the depths by < 0.2 world units
    composite   SSAO: colour x ao; SSDO: (e + colour) x ao; ``debug``: ao, (e + 0.1) x ao

Where Unity has a quantity gipipe does not, the closest twin, and why:

- Depth-normals texture (8-bit stereographic normal, 16-bit linear depth): the G-buffer's
  float32 view depth and view normal. The blur tests the very encoding Unity stores
  (``EncodeViewNormalStereo``) but unquantised: the quantisation is Unity's storage error, not
  the algorithm, and it would make the result depend on a texture format gipipe does not have.
  On the sky Unity's clear value decodes to depth 1 (the far plane): ``th_depth`` gives the
  camera's far clip distance there.
- Light buffer (GBuffer3: emission + every light, HDR): the raster pass' image before the
  effect, ``D + rho L_dome + E`` (`gipipe.backends.gl.lighting.shade_direct`'s shadowed direct
  light D, the dome's reflected radiance, the G-buffer's emission). This is also the "colour"
  the composition multiplies: in Unity both are the lit frame.
- ``_Time.x`` (seconds / 20): ``time`` seconds, fixed for every frame of a render, so a render
  stays bit-identical run to run; another ``time`` gives another noise pattern.
- Texture reads at an offset uv: the texel containing the uv, clamped to the edge (Unity's
  render textures clamp); the effect textures are read bilinearly, as Unity's blits are.
- AO on the sky is 1 (gipipe's AO contract; the thesis computes something meaningless there).

The hash ``frac(sin(x) * 43758.5453)`` depends on the float implementation of ``sin`` at
arguments up to ~2500 radians, so no CPU evaluation can reproduce it bit for bit: the AO pass
can write its kernel out (``THESIS_KERNEL_OUT``, `thesis_passes` with ``kernel_out``) and the
tests evaluate the formulas in numpy from that kernel and the G-buffer read back.
"""
from __future__ import annotations

from gipipe.backends.gl import blur as filters
from gipipe.backends.gl.context import load_program, timed

# The thesis' blur tests (its shader's constants): encoded-normal units and world units.
BLUR_NORMAL_THRESHOLD = 0.1
BLUR_DEPTH_THRESHOLD = 0.2
# Unity's _Time.x is the time in seconds divided by 20.
UNITY_TIME_X = 1.0 / 20.0


def blur_size(size: tuple[int, int], downsampling: int) -> tuple[int, int]:
    """The thesis' blur targets: (w >> downsampling, h >> downsampling), at least 1 x 1."""
    return tuple(max(1, int(x) >> int(downsampling)) for x in size)


def common_uniforms(settings, gbuffer) -> dict:
    return {"u_full_size": tuple(float(x) for x in gbuffer.size),
            "u_far": float(gbuffer.camera.far), "u_time": float(settings.time) * UNITY_TIME_X}


def _linear(texture, on: bool = True) -> None:
    """Bilinear reads of a pooled texture (the pool hands them out nearest; reset after use)."""
    import moderngl

    mode = moderngl.LINEAR if on else moderngl.NEAREST
    texture.filter = (mode, mode)


def thesis_blur(targets, source, gbuffer, settings):
    """The thesis' blur of ``source`` (full resolution): a horizontal then a vertical pass into
    targets of `blur_size`; ``blur`` = 0 returns ``source`` itself."""

    if settings.blur <= 0:
        return source
    program = load_program(filters.VERTEX_SHADER, "thesis_blur.frag.glsl")
    size = blur_size(gbuffer.size, settings.downsampling)
    horizontal, vertical = targets.texture(size), targets.texture(size)
    current = source
    for step_axis, output in ((0, horizontal), (1, vertical)):
        texel = 1.0 / current.size[step_axis]
        step = (settings.blur * texel, 0.0) if step_axis == 0 else (0.0, settings.blur * texel)
        _linear(current)
        try:
            filters.draw(targets, program, [output],
                         {"u_source": current, "u_depth": gbuffer.depth,
                          "u_normal": gbuffer.normal},
                         {**common_uniforms(settings, gbuffer),
                          "u_target_size": tuple(float(x) for x in size), "u_step": step,
                          "u_normal_threshold": BLUR_NORMAL_THRESHOLD,
                          "u_depth_threshold": BLUR_DEPTH_THRESHOLD})
        finally:
            _linear(current, False)
        current = output
    return current


def ao_uniforms(settings, radius: float, indirect_radius: float | None = None) -> dict:
    """Settings + the resolved radii (world units) -> the AO pass' uniforms; with
    ``indirect_radius`` also SSDO's."""
    uniforms = {"u_radius": float(radius), "u_bias": float(settings.bias),
                "u_power": float(settings.power)}
    if indirect_radius is not None:
        uniforms.update(u_indirect_radius=float(indirect_radius),
                        u_indirect_scale=float(settings.indirect_scale),
                        u_environment_scale=float(settings.environment_scale),
                        u_distance_scale=float(settings.distance_scale),
                        u_distance_offset=float(settings.distance_offset))
    return uniforms


def thesis_passes(targets, gbuffer, lighting, settings, radius: float,
                  indirect_radius: float | None = None, timer=None,
                  kernel_out: bool = False) -> dict:
    """Run the thesis' passes; returns {name: texture}: "raw" (the AO pass' output at full
    resolution), "blurred" (the effect the composition reads, at `blur_size`), "beauty",
    "direct", "indirect", "ao" (the composition's, full resolution), and with ``kernel_out``
    "kernel" (a list of SAMPLE_COUNT RGBA32F textures: sample j's flipped kernel point).

    radius: the AO radius, world units; indirect_radius: SSDO's (None: SSAO).
    lighting: the raster pass' `DirectLighting` (SSDO's light buffer and the composition's
    colour); None for an AO-only plan, whose composition then only gives a valid "ao" (SSDO's
    light buffer is then black, emission included: no light is in the plan, so its AO is the
    occlusion alone, as gipipe's AO means).
    The composition always runs: it brings the blurred AO back to full resolution.
    """

    ssdo = indirect_radius is not None
    fragment = "ssdo_thesis.frag.glsl" if ssdo else "ssao_thesis.frag.glsl"
    program = load_program(filters.VERTEX_SHADER, fragment,
                           {"SAMPLE_COUNT": settings.samples, "THESIS_KERNEL_OUT": kernel_out})
    inputs = {"u_depth": gbuffer.depth, "u_normal": gbuffer.normal}
    uniforms = {**common_uniforms(settings, gbuffer),
                **ao_uniforms(settings, radius, indirect_radius)}
    if ssdo:   # the light buffer is part of SSDO's AO too (black without the raster pass)
        black = targets.constant()
        inputs.update(u_position=gbuffer.position, u_albedo=gbuffer.albedo,
                      u_direct=black if lighting is None else lighting.direct,
                      u_emission=black if lighting is None else gbuffer.emission,
                      u_ambient=filters.ambient_of(targets, lighting))
    raw = targets.texture(gbuffer.size)
    out = {"raw": raw}
    with timed(timer, "ao"):
        if kernel_out:
            out["kernel"] = []
            for j in range(settings.samples):
                kernel = targets.texture(gbuffer.size)
                filters.draw(targets, program, [raw, kernel], inputs,
                             {**uniforms, "u_kernel_index": j})
                out["kernel"].append(kernel)
        else:
            filters.draw(targets, program, [raw], inputs, uniforms)
    with timed(timer, "blur"):
        out["blurred"] = thesis_blur(targets, raw, gbuffer, settings)
    with timed(timer, "composite"):
        out.update(thesis_composite(targets, gbuffer, lighting, out["blurred"], settings, ssdo))
    return out


def thesis_composite(targets, gbuffer, lighting, effect, settings, ssdo: bool) -> dict:
    """The thesis' composition (``thesis_composite.frag.glsl``): {beauty, direct, indirect, ao}
    textures at full resolution; ``settings.debug`` makes beauty the debug view. Without
    ``lighting`` (an AO-only plan) only "ao" holds a meaningful value."""

    program = load_program(filters.VERTEX_SHADER, "thesis_composite.frag.glsl",
                           {"THESIS_SSDO": ssdo})
    names = ("beauty", "direct", "indirect", "ao")
    outputs = {name: targets.texture(gbuffer.size) for name in names}
    _linear(effect)
    try:
        filters.draw(targets, program, [outputs[n] for n in names],
                     {"u_effect": effect,
                      "u_direct": lighting.direct if lighting is not None else gbuffer.albedo,
                      "u_emission": gbuffer.emission, "u_albedo": gbuffer.albedo,
                      "u_depth": gbuffer.depth, "u_ambient": filters.ambient_of(targets, lighting)},
                     {"u_full_size": tuple(float(x) for x in gbuffer.size),
                      "u_debug": int(bool(settings.debug))})
    finally:
        _linear(effect, False)
    return outputs


def thesis_outputs(textures: dict, gbuffer, ssdo: bool, lit: bool) -> dict:
    """{AOV: (texture, channels)} for `gipipe.backends.gl.screen_space.read_outputs`; the radiance
    AOVs only when the composition had the raster pass' light (``lit``)."""
    outputs = {"emission": (gbuffer.emission, slice(0, 3)), "ao": (textures["ao"], 0)}
    if lit:
        outputs.update(beauty=(textures["beauty"], slice(0, 3)),
                       direct=(textures["direct"], slice(0, 3)))
        if ssdo:
            outputs["indirect"] = (textures["indirect"], slice(0, 3))
    return outputs


def thesis_log(settings, size, radius: float, indirect_radius: float | None = None) -> list[str]:
    ssdo = indirect_radius is not None
    lines = [f"thesis {'SSDO' if ssdo else 'SSAO'}: {settings.samples} samples at "
             f"{size[0]}x{size[1]}, AO radius {radius:g} world units, bias "
             f"{settings.bias:g}, time {settings.time:g} s"]
    if settings.blur:
        w, h = blur_size(size, settings.downsampling)
        lines.append(f"thesis blur: stride {settings.blur} texels, targets {w}x{h}")
    else:
        lines.append("thesis blur: off (blur 0)")
    if ssdo:
        lines.append(f"indirect radius {indirect_radius:g} world units")
    return lines

