"""``gipipe_presence``: a BSDF present with a probability (UsdPreviewSurface partial opacity).

UsdPreviewSurface's ``opacity`` with ``opacityThreshold`` 0 is partial transparency: a
fraction ``opacity`` of the light meeting the surface stops there, the rest goes on. gipipe
renders it as stochastic transparency (presence): every ray cast through
`gipipe.backends.mitsuba.cutouts` stops at such a surface with probability ``opacity`` and
passes on otherwise (camera, AO, shadow and bounce rays alike), so the expected result is the
opacity-weighted blend of the surface and what lies behind it (Enderton et al., "Stochastic
Transparency", I3D 2010, for the idea).

Mitsuba's own ``mask`` BSDF holds the same opacity but also scales its reflection by it (it
is built for integrators that treat the pass-through as a null bounce): a ray that has already
stopped on the surface by chance would be darkened twice. This BSDF reflects exactly as the
wrapped one and only reports its transmission: ``eval_null_transmission`` = 1 - opacity, with
the ``Null`` flag that tells `cutouts.has_cutouts` rays must be tested against it.

Parameters (Mitsuba properties):

============ ======= ==========================================================================
 name         type    meaning
============ ======= ==========================================================================
 opacity      Texture probability in [0, 1] that a ray stops at the surface (a ``bitmap``
                      of the opacity, or a constant)
 bsdf         BSDF    how the surface reflects where a ray stops
============ ======= ==========================================================================
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

_variant = mi.variant()  # the class below subclasses this variant's BSDF


class PresenceBSDF(mi.BSDF):
    """The wrapped ``bsdf``, present with probability ``opacity`` (module doc)."""

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        self.opacity = props["opacity"]
        self.bsdf = props["bsdf"]
        self.m_components = [self.bsdf.flags(i) for i in range(self.bsdf.component_count())] \
            + [mi.BSDFFlags.Null]
        self.m_flags = self.bsdf.flags() | mi.BSDFFlags.Null

    def sample(self, ctx, si, sample1, sample2, active=True):
        return self.bsdf.sample(ctx, si, sample1, sample2, active)

    def eval(self, ctx, si, wo, active=True):
        return self.bsdf.eval(ctx, si, wo, active)

    def pdf(self, ctx, si, wo, active=True):
        return self.bsdf.pdf(ctx, si, wo, active)

    def eval_pdf(self, ctx, si, wo, active=True):
        return self.bsdf.eval_pdf(ctx, si, wo, active)

    def eval_null_transmission(self, si, active=True):
        opacity = dr.clip(self.opacity.eval_1(si, active), 0.0, 1.0)
        return mi.Spectrum(1.0 - opacity)

    def eval_diffuse_reflectance(self, si, active=True):
        return self.bsdf.eval_diffuse_reflectance(si, active)

    def traverse(self, callback):
        pass

    def to_string(self):
        return f"PresenceBSDF[opacity={self.opacity}, bsdf={self.bsdf}]"


mi.register_bsdf("gipipe_presence", lambda props: PresenceBSDF(props))
