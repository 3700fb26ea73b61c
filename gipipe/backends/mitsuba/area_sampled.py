"""``gipipe_area_sampled``: a texture that an ``area`` emitter samples by area, not through uv.

Mitsuba's ``area`` emitter importance-samples a spatially varying radiance in uv
(``Texture.sample_position``) and finds the surface point through the shape's uv
parameterisation (``Shape.eval_parameterization``), which must be one-to-one: where faces share
uvs (Minecraft-style exports) only one of them is ever found, and the others get no samples.
A radiance that is not spatially varying is sampled by area instead (``Shape.sample_direction``)
and evaluated at the point found, at that point's own uvs. This texture wraps a texture and
says it is not spatially varying, so the emitter takes the second strategy while the radiance
it evaluates is still the wrapped texture's: unbiased for any uv layout, with the same uvs as
the BSDF's textures, at the cost of not importance-sampling the texture's bright parts.

Parameters (Mitsuba properties):

============ ======= ==========================================================================
 name         type    meaning
============ ======= ==========================================================================
 texture      Texture the radiance (a ``bitmap``), evaluated at the shading point's uv
============ ======= ==========================================================================
"""
from __future__ import annotations

import mitsuba as mi

_variant = mi.variant()  # the class below subclasses this variant's Texture


class AreaSampledTexture(mi.Texture):
    """The wrapped ``texture`` in every evaluation; not spatially varying to its emitter."""

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        self.texture = props["texture"]

    def eval(self, si, active=True):
        return self.texture.eval(si, active)

    def eval_1(self, si, active=True):
        return self.texture.eval_1(si, active)

    def eval_3(self, si, active=True):
        return self.texture.eval_3(si, active)

    def mean(self):
        return self.texture.mean()

    def is_spatially_varying(self):
        return False

    def traverse(self, callback):
        callback.put_object("texture", self.texture, mi.ParamFlags.NonDifferentiable)

    def to_string(self):
        return f"AreaSampledTexture[texture={self.texture}]"


mi.register_texture("gipipe_area_sampled", lambda props: AreaSampledTexture(props))
