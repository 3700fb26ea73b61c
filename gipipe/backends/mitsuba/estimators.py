"""The Monte Carlo estimators the reference's integrators and the bake share, written once.

`ao_sample`    one sample of gipipe's AO (`gipipe.scene.effects.AO_DEFINITION`) at a surface point;
`mis_weight`   Veach's power heuristic, the MIS weight of next-event estimation against BSDF
               (or cosine) sampling.

Both are Dr.Jit expressions over every lane at once; the reference (`integrators`) and the bake
(`bake`) call them on their own inputs, so the two agree by construction.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from gipipe.backends.mitsuba.cutouts import ray_test_opaque
from gipipe.backends.mitsuba.rays import spawn_ray


def ao_sample(scene, p, ng, ns, u, radius, p_error, active=True, back=None, seed=None):
    """One AO sample per lane: 1.0 where a cosine-distributed ray around the shading normal
    ``ns``, of length ``radius``, escapes, 0.0 where it hits something (cut-outs let through).

    With cosine-weighted sampling (pdf cos / pi) the estimator of (1/pi) int V cos dw is V
    itself, so fully visible is exactly one. p, ng: the surface point and its geometric normal
    (on the side the ray leaves from); u: (Point2f) uniform sample; radius: Mitsuba-space
    length; p_error: the rounding-error bound of ``p`` (`rays.spawn_ray`); active: lanes to
    trace (the others read 1); back: the vector from ``p`` to the origin of the ray that hit
    it, or None where ``p`` is no ray hit (`rays.spawn_ray`); seed: `cutouts.presence_seed` (a
    partially opaque surface stops the ray with probability its opacity, so AO is the expected
    escape).
    """
    d = mi.Frame3f(ns).to_world(mi.warp.square_to_cosine_hemisphere(u))
    occluded = ray_test_opaque(scene, spawn_ray(p, ng, d, radius, p_error, back), active, seed)
    return dr.select(occluded, 0.0, 1.0)


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (beta = 2): pdf_a^2 / (pdf_a^2 + pdf_b^2), written as 1 / (1 + r^2) with
    r = pdf_b / pdf_a so that it stays finite for every pdf float32 can hold.

    A light sample that grazes the light (cosine ~ 0 at the sampled point) has a solid-angle
    pdf of dist^2 / (cos A) that can exceed 1.8e19, whose square overflows to inf: the direct
    form gives inf / inf = NaN there (the Cornell box with a UsdLux RectLight produced a few
    per million samples). The ratio form tends to the right limits instead: weight 1 when pdf_a
    overflows, 0 when pdf_b does or when pdf_a is 0, 1/2 when both do. Mitsuba's own version
    zeroes every non-finite weight, which is 0 where the limit is 1.
    """
    ratio = dr.select(pdf_a == pdf_b, 1.0, pdf_b / pdf_a)   # inf == inf: an even split
    return dr.detach(dr.select(pdf_a > 0, dr.rcp(1.0 + ratio * ratio), 0.0))
