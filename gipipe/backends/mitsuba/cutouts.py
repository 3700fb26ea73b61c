"""Ray casts that pass through opacity cutouts (UsdPreviewSurface ``opacityThreshold``) and
partially opaque surfaces (opacity below 1 with threshold 0).

A cut-out material is a Mitsuba ``mask`` BSDF whose opacity is 0 or 1 (the thresholded opacity,
`gipipe.scene.Material.cutout_mask`, nearest-filtered); a partially opaque one is a
``gipipe_presence`` BSDF (`presence`) whose opacity is the material's, bilinear. Mitsuba's
``ray_test`` and ``ray_intersect`` stop at the first triangle whatever its BSDF, so every ray
gipipe casts in the reference and the bake (camera rays, AO rays, shadow rays, bounces) goes
through these two functions: where the surface hit is cut out (null transmission 1), or by
chance with probability its null transmission 1 - opacity (`presence_sample`), the ray goes on
from the hit point with what is left of its length, up to `CUTOUT_LAYERS` such surfaces. A
cutout's transmission is 0 or 1, so for it the chance never decides. A scene without either
takes the plain Mitsuba call (`has_cutouts` is False), so nothing changes for it, not even the
cost.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from gipipe.backends.mitsuba.rays import spawn_ray

# Cut-out surfaces one ray passes through before the next one counts as opaque (a fern of
# crossed cards is 2-4 layers deep; each layer costs one more intersection for the rays still
# going).
CUTOUT_LAYERS = 8

# The two questions below are asked afresh each time, never cached by ``id(scene)``: a
# mi.Scene takes neither weak references nor attributes, and the id of a freed scene is reused
# by the next one, which then got the freed scene's answer (a partially opaque card rendered
# opaque after enough scenes had come and gone in one process). gipipe's scenes have a shape
# per material group, so asking costs microseconds.

def has_cutouts(scene) -> bool:
    """Whether some shape of the mi.Scene has a BSDF with a null (pass-through) component."""
    return any(shape.bsdf() is not None and mi.has_flag(shape.bsdf().flags(), mi.BSDFFlags.Null)
               for shape in scene.shapes())


def has_partial_opacity(scene) -> bool:
    """Whether some shape of the mi.Scene is partially opaque (a `presence` BSDF)."""
    return any(type(shape.bsdf()).__name__ == "PresenceBSDF" for shape in scene.shapes())


def presence_seed(scene, next_float):
    """(n,) UInt32 per lane from ``next_float()`` (a sampler's next_1d, a PCG32's
    next_float32), which makes the pass-through decisions of `presence_sample` differ between
    samples that cast the same ray (camera rays through a pixel centre, shadow rays from one
    texel); None, drawing nothing, where the scene has no partially opaque surface, so nothing
    else the caller samples moves."""
    if not has_partial_opacity(scene):
        return None
    return mi.UInt32(next_float() * 4294967040.0)


def presence_sample(si, ray, seed=None):
    """(n,) Float in [0, 1): the random number that decides whether ``ray`` passes a partially
    opaque surface at ``si``: the hit point's and the ray direction's float bits and the lane's
    ``seed`` (`presence_seed`) through TEA. Stateless, so the casts need no sampler of their
    own; successive hits of one path differ by their points."""
    bits = [dr.reinterpret_array(mi.UInt32, c) for c in (si.p.x, si.p.y, si.p.z,
                                                         ray.d.x, ray.d.y, ray.d.z)]
    mixed = bits[1] ^ (bits[2] * 0x85EBCA77) ^ (bits[4] * 0xC2B2AE3D)
    if seed is not None:
        mixed ^= seed
    v0, _ = mi.sample_tea_32(bits[0] ^ (bits[3] * 0x9E3779B1) ^ bits[5], mixed)
    return mi.Float(v0 >> 8) * (1.0 / (1 << 24))


def _cut(si, ray, active, seed=None):
    """Lanes whose hit ``si`` the ray passes: where the surface is cut out (transmission 1, a
    cutout's mask) or, on a partially opaque one (`presence`), with probability its
    transmission 1 - opacity (`presence_sample`)."""
    bsdf = si.bsdf()
    transmission = bsdf.eval_null_transmission(si, active)
    return active & (transmission[0] > presence_sample(si, ray, seed))


def intersect_opaque(scene, ray, active=True, seed=None, **kwargs):
    """``scene.ray_intersect(ray, active)`` that skips cut-out surfaces (and partially opaque
    ones by chance): the first hit that stops the ray (or a miss). seed: `presence_seed`;
    kwargs go to ray_intersect (ray_flags, coherent)."""
    active = mi.Bool(active)
    si = scene.ray_intersect(ray, active=active, **kwargs)
    if not has_cutouts(scene):
        return si
    ray = mi.Ray3f(ray)
    going = _cut(si, ray, active & si.is_valid(), seed)
    # A fixed number of masked layers, no early exit: these run inside symbolic Dr.Jit loops
    # (the path tracer's), where a horizontal reduction such as dr.any cannot be evaluated.
    for _ in range(CUTOUT_LAYERS):
        ray = dr.select(going, spawn_ray(si.p, si.n, ray.d, ray.maxt - si.t), ray)
        si = dr.select(going, scene.ray_intersect(ray, active=going, **kwargs), si)
        going = _cut(si, ray, going & si.is_valid(), seed)
    return si


def ray_test_opaque(scene, ray, active=True, seed=None):
    """``scene.ray_test(ray, active)`` that lets cut-out surfaces (and partially opaque ones by
    chance) through; seed: `presence_seed`."""
    active = mi.Bool(active)
    if not has_cutouts(scene):
        return scene.ray_test(ray, active)
    si = intersect_opaque(scene, ray, active, seed)
    return active & si.is_valid()
