"""A small numpy evaluation of the thesis' SSAO, SSDO, blur and composition (its appendix, as
restated in ``../shared/seed/chapter3-ssao-ssdo.md``), independent of the GLSL in
``gipipe/backends/gl/shaders/thesis_*.glsl`` except for the kernel: the hash
``frac(sin(x) * 43758.5453)`` cannot be reproduced across float implementations, so the GPU's
per-pixel kernel points are read back and given to these functions.

Arrays are in GL order (row 0 = bottom, as the textures are), float32 like the shaders; uv of
pixel (i, j) is ((i + 0.5) / w, (j + 0.5) / h).
"""
from __future__ import annotations

import numpy as np

F = np.float32
KSCALE = F(1.7777)          # Unity's EncodeViewNormalStereo


def gl_array(texture) -> np.ndarray:
    """(h, w, c) float32 of a float texture, GL rows (row 0 = bottom)."""
    w, h = texture.size
    return np.frombuffer(texture.read(), np.float32).reshape(h, w, texture.components).copy()


def pixel_uv(size) -> tuple[np.ndarray, np.ndarray]:
    w, h = size
    jj, ii = np.mgrid[0:h, 0:w].astype(F)
    return (ii + F(0.5)) / F(w), (jj + F(0.5)) / F(h)


def texel(ux, uy, size):
    """The texel containing uv, clamped to the edge: (row, column) index arrays."""
    w, h = size
    tx = np.clip(np.floor(ux * F(w)).astype(np.int64), 0, w - 1)
    ty = np.clip(np.floor(uy * F(h)).astype(np.int64), 0, h - 1)
    return ty, tx


def bilinear(image, ux, uy):
    """GL bilinear filtering of (h, w, c) ``image`` at uv, clamp to edge."""
    h, w = image.shape[:2]
    x, y = ux * F(w) - F(0.5), uy * F(h) - F(0.5)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xs = np.clip([x0, x0 + 1], 0, w - 1)
    ys = np.clip([y0, y0 + 1], 0, h - 1)
    top = image[ys[0], xs[0]] * (1 - fx) + image[ys[0], xs[1]] * fx
    bottom = image[ys[1], xs[0]] * (1 - fx) + image[ys[1], xs[1]] * fx
    return (top * (1 - fy) + bottom * fy).astype(F)


class GBufferArrays:
    """The G-buffer read back (GL rows): depth (h, w), normal, position, albedo, emission,
    direct (h, w, 3); far: the camera's far clip distance."""

    def __init__(self, gbuffer, lighting=None):
        self.size = tuple(gbuffer.size)
        self.depth = gl_array(gbuffer.depth)[..., 0]
        self.normal = gl_array(gbuffer.normal)[..., :3]
        self.position = gl_array(gbuffer.position)[..., :3]
        self.albedo = gl_array(gbuffer.albedo)[..., :3]
        self.emission = gl_array(gbuffer.emission)[..., :3]
        self.direct = (gl_array(lighting.direct)[..., :3] if lighting is not None
                       else np.zeros_like(self.albedo))
        # The dome's E(n) / pi per pixel (`DirectLighting.ambient`), zero without a dome.
        self.ambient = (gl_array(lighting.ambient)[..., :3]
                        if lighting is not None and lighting.ambient is not None
                        else np.zeros_like(self.albedo))
        self.far = F(gbuffer.camera.far)

    @property
    def light(self) -> np.ndarray:
        """The light buffer / the image before the effect: D + rho L_dome + E."""
        return (self.direct + self.albedo * self.ambient + self.emission).astype(F)

    def depth_at(self, ty, tx):
        d = self.depth[ty, tx]
        return np.where(d > 0, d, self.far).astype(F)

    def encoded_normal(self, ty, tx):
        n = self.normal[ty, tx]
        return (n[..., :2] / (n[..., 2:3] + F(1)) / KSCALE * F(0.5) + F(0.5)).astype(F)


def occlusion(n, k, radius, d, d_s, bias):
    """max(0, (dot(n, normalize(v)) - bias) / (|v| + 1)), v = (k.xy R, d - d_s)."""
    v = np.concatenate([k[..., :2] * F(radius), (d - d_s)[..., None]], axis=-1).astype(F)
    length = np.linalg.norm(v, axis=-1).astype(F)
    safe = np.where(length > 0, length, F(1))
    cosine = np.sum(n * v, axis=-1) / safe
    return np.where(length > 0, np.maximum(F(0), (cosine - F(bias)) / (length + F(1))), F(0))


def thesis_ssao(g: GBufferArrays, kernel, radius, bias, power) -> np.ndarray:
    """(h, w) raw AO of the thesis' SSAO pass; kernel: (N, h, w, 3), the GPU's."""
    ux, uy = pixel_uv(g.size)
    d = g.depth
    geometry = d > 0
    safe_d = np.where(geometry, d, F(1))
    n = g.normal / np.maximum(np.linalg.norm(g.normal, axis=-1, keepdims=True), F(1e-30))
    ao = np.zeros_like(d)
    for k in kernel:
        scale = F(radius) / safe_d
        ty, tx = texel(ux + k[..., 0] * scale, uy + k[..., 1] * scale, g.size)
        ao += F(1) - occlusion(n, k, radius, safe_d, g.depth_at(ty, tx), bias)
    ao = (ao / F(len(kernel))) ** F(power)
    return np.where(geometry, ao, F(1)).astype(F)


def thesis_ssdo(g: GBufferArrays, kernel, radius, indirect_radius, bias, power, s_i, s_e, s_d,
                o_d) -> np.ndarray:
    """(h, w, 4) raw (e, ao^p) of the thesis' SSDO pass."""
    ux, uy = pixel_uv(g.size)
    d = g.depth
    geometry = d > 0
    safe_d = np.where(geometry, d, F(1))
    n = g.normal / np.maximum(np.linalg.norm(g.normal, axis=-1, keepdims=True), F(1e-30))
    light = g.light
    e = np.zeros(d.shape + (3,), F)
    ao = np.zeros_like(d)
    for k in kernel:
        w = k / np.maximum(np.linalg.norm(k, axis=-1, keepdims=True), F(1e-30))
        scale = F(indirect_radius) / safe_d
        ty, tx = texel(ux + k[..., 0] * scale, uy + k[..., 1] * scale, g.size)
        light_s = light[ty, tx]
        sender = (g.albedo[ty, tx] + light_s) * light_s
        offset = F(s_d) * (g.position[ty, tx] - g.position)
        dist2 = np.sum(offset * offset, axis=-1) + F(o_d)
        cos1 = np.clip(np.sum(g.normal[ty, tx] * -w, axis=-1), 0, 1)
        cos2 = np.clip(np.sum(n * w, axis=-1), 0, 1)
        e += sender * F(s_i) * (cos1 * cos2 / dist2)[..., None]
        scale = F(radius) / safe_d
        ty, tx = texel(ux + k[..., 0] * scale, uy + k[..., 1] * scale, g.size)
        occ = occlusion(n, k, radius, safe_d, g.depth_at(ty, tx), bias)
        ao += F(1) - occ * (F(1) - light[ty, tx, 0])
    ao /= F(len(kernel))
    e = g.albedo * e * F(s_e) / F(len(kernel))
    out = np.concatenate([e, (np.maximum(ao, 0) ** F(power))[..., None]], axis=-1)
    out[~geometry] = (0, 0, 0, 1)
    return out.astype(F)


def thesis_blur(g: GBufferArrays, source, stride: int, downsampling: int) -> np.ndarray:
    """The thesis' blur of (h, w, c) ``source``: horizontal then vertical into
    (w >> downsampling, h >> downsampling); taps at s * stride source texels, weights
    5, 4, 3, 2, 1, kept when |d enc.x| + |d enc.y| < 0.1 and |d depth| < 0.2 world units."""
    if stride == 0:
        return source
    size = tuple(max(1, x >> downsampling) for x in g.size)
    ux, uy = pixel_uv(size)
    centre = texel(ux, uy, g.size)
    enc, depth = g.encoded_normal(*centre), g.depth_at(*centre)
    current = source
    for axis in (0, 1):
        step = F(stride) / F(current.shape[1 - axis])
        total = F(5) * bilinear(current, ux, uy)
        weights = np.full(ux.shape, F(5))
        for s in range(1, 5):
            for side in (-1, 1):
                offset = F(side * s) * step
                tx_, ty_ = (ux + offset, uy) if axis == 0 else (ux, uy + offset)
                t = texel(tx_, ty_, g.size)
                same = ((np.abs(g.encoded_normal(*t) - enc).sum(-1) < F(0.1))
                        & (np.abs(g.depth_at(*t) - depth) < F(0.2)))
                weight = np.where(same, F(5 - s), F(0))
                total = total + weight[..., None] * bilinear(current, tx_, ty_)
                weights = weights + weight
        current = (total / weights[..., None]).astype(F)
    return current


def thesis_composite(g: GBufferArrays, effect, ssdo: bool, debug: bool = False):
    """(beauty (h, w, 3), ao (h, w)) of the thesis' composition (or its debug view)."""
    ux, uy = pixel_uv(g.size)
    value = bilinear(effect, ux, uy)
    sky = g.depth <= 0
    colour = g.light
    if ssdo:
        ao = np.where(sky, F(1), value[..., 3])
        e = np.where(sky[..., None], F(0), value[..., :3])
        beauty = (e + F(0.1)) * ao[..., None] if debug else (e + colour) * ao[..., None]
    else:
        ao = np.where(sky, F(1), value[..., 0])
        beauty = np.repeat(ao[..., None], 3, -1) if debug else colour * ao[..., None]
    return beauty.astype(F), ao.astype(F)


def run_thesis_passes(scene, backend: str, lit: bool = False, **overrides):
    """(settings, G-buffer arrays, {texture name: GL-order array}, kernel (N, h, w, 3)) of one
    run of the thesis' passes with the kernel written out."""
    from gipipe.backends.gl import blur as filters
    from gipipe.backends.gl import thesis
    from gipipe.backends.gl.gbuffer import render_gbuffer
    from gipipe.backends.gl.lighting import shade_direct
    from gipipe.backends.registry import get_backend

    impl = get_backend(backend)
    settings = impl.settings_for("thesis", scene, **overrides)
    ssdo = backend == "ssdo"
    targets = filters.Targets()
    gbuffer = render_gbuffer(scene)
    lighting = shade_direct(scene, gbuffer) if (lit or ssdo) else None
    try:
        textures = thesis.thesis_passes(
            targets, gbuffer, lighting, settings, settings.radius,
            settings.indirect_radius if ssdo else None, kernel_out=True)
        arrays = {name: gl_array(textures[name])
                  for name in ("raw", "blurred", "ao", "beauty")}
        kernel = np.stack([gl_array(t)[..., :3] for t in textures["kernel"]])
        g = GBufferArrays(gbuffer, lighting)
    finally:
        targets.release()
        if lighting is not None:
            lighting.release()
        gbuffer.release()
    return settings, g, arrays, kernel
