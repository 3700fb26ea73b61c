"""``gipipe_normalmap``: a tangent-space normal map whose diffuse light does not depend on the view.

Mitsuba 3.9's own ``normalmap`` keeps the mapped normal on the viewer's side by mirroring it
(Schüssler et al. 2017's "flip": a normal turned away from the viewer is replaced by its
reflection about the surface normal) and multiplies by Estevez et al.'s terminator term. The
flip makes a Lambertian surface's light depend on where it is seen from: a quad seen from 60
degrees read 1.07 x Lambert with the mapped normal, and a ridged map 0.47 / 1.53 x the view from
above when seen from +60 / -60 degrees (tests/test_normal_maps.py). A normal map is a shading
normal, and shading normals are not physical; what gipipe wants from one is what an engine draws
and what Blender's Cycles renders: the BSDF evaluated in the mapped frame, the view never
choosing which normal shades, and light from below the surface refused (Cycles' ``bsdf_eval``
tests the light against the geometric normal; its diffuse closure takes ``N`` as mapped). So:

* the mapped normal ``n`` is 2 c - 1 of the texture (c stored as (value + 1) / 2), normalised,
  in the interpolated shading frame (tangent = dp/du made orthogonal to the normal, as
  Mitsuba's); a zero or non-finite one is the unmapped normal;
* ``wo`` (the light) must lie on the viewer's side of the shading and the geometric surface;
  otherwise the value, pdf and sample are 0 (the guard);
* the nested BSDF sees ``wo`` in the mapped frame and ``wi`` mirrored into the mapped
  hemisphere of the viewer's side where it falls outside it (z -> at least ``MIN_WI_COSINE``):
  a diffuse lobe ignores ``wi`` beyond its side, so its value is albedo / pi * max(n . wo, 0)
  whatever the view; a glossy lobe sees the view at grazing in the mapped frame;
* the nested BSDF is wrapped here *around* ``twosided``, so the back of a double-sided sheet
  shades with -n (what the GL G-buffer draws, and the normal of the sheet's other side), not
  the mirror image (n_x, n_y, -n_z) that ``twosided(normalmap(...))`` gives;
* no terminator term (Cycles' ``bump_shadowing_term`` is another choice; without it the result
  is the plain Lambert integral every other gipipe backend computes).

Parameters: ``normalmap`` (texture, RGB = (n + 1) / 2 in the tangent frame, read raw), one
nested ``bsdf``. AO never sees the map (`gipipe.scene.effects.AO_DEFINITION`: about the mesh's
shading normal), since the AO integrator does not evaluate BSDFs.

`register()` defines and registers the plugin for the active variant (called by
`gipipe.backends.mitsuba.translate` before it loads a scene that uses it).
"""
from __future__ import annotations

PLUGIN = "gipipe_normalmap"
# The nested BSDF is handed a view at least this far (cosine) above the mapped tangent plane:
# diffuse lobes only test its side; 1e-3 keeps a glossy lobe's half vector finite.
MIN_WI_COSINE = 1e-3

_registered: set[str] = set()


def register() -> None:
    """Register ``gipipe_normalmap`` with Mitsuba's active variant (once per variant)."""
    import drjit as dr
    import mitsuba as mi

    variant = mi.variant()
    if variant in _registered:
        return

    class MappedNormalBSDF(mi.BSDF):
        """See the module doc."""

        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.nested = props["bsdf"]
            self.normalmap = props["normalmap"]
            self.m_flags = self.nested.flags()
            self.m_components = [self.nested.flags(i)
                                 for i in range(self.nested.component_count())]

        def _frame(self, si, active):
            """(the mapped frame relative to si.sh_frame, the same in world space, the side
            the viewer is on: +1 or -1 in the shading frame)."""
            c = self.normalmap.eval(si, active)
            n = mi.Vector3f(2.0 * c[0] - 1.0, 2.0 * c[1] - 1.0, 2.0 * c[2] - 1.0)
            inv_len = dr.rsqrt(dr.squared_norm(n))
            n = dr.select((inv_len > 0) & dr.isfinite(inv_len), n * inv_len,
                          mi.Vector3f(0.0, 0.0, 1.0))
            # Gram-Schmidt of the shading tangent against n (Mitsuba's convention).
            s = mi.Vector3f(1.0, 0.0, 0.0) - n * n.x
            inv_s = dr.rsqrt(dr.squared_norm(s))
            s = dr.select(dr.isfinite(inv_s), s * inv_s, mi.Vector3f(0.0, 1.0, 0.0))
            local = mi.Frame3f(s, dr.cross(n, s), n)
            world = mi.Frame3f(si.sh_frame.to_world(local.s), si.sh_frame.to_world(local.t),
                               si.sh_frame.to_world(local.n))
            side = dr.select(mi.Frame3f.cos_theta(si.wi) < 0, -1.0, 1.0)
            return local, world, side

        def _perturbed(self, si, local, world, side):
            """The interaction the nested BSDF sees: the mapped frame, and ``wi`` in it,
            mirrored into the viewer's side of the mapped hemisphere where it is outside."""
            wi = local.to_local(si.wi)
            z = side * dr.maximum(side * wi.z, MIN_WI_COSINE)
            wi = dr.normalize(mi.Vector3f(wi.x, wi.y, z))
            perturbed = mi.SurfaceInteraction3f(si)
            perturbed.sh_frame = world
            perturbed.wi = wi
            return perturbed

        @staticmethod
        def _lit_side(si, wo):
            """The guard: ``wo`` (local to si.sh_frame) on the viewer's side of the shading
            and of the geometric surface."""
            shading = mi.Frame3f.cos_theta(si.wi) * mi.Frame3f.cos_theta(wo) > 0
            geometric = dr.dot(si.n, si.to_world(si.wi)) * dr.dot(si.n, si.to_world(wo)) > 0
            return shading & geometric

        def _query(self, method, ctx, si, wo, active):
            """(active, ``method`` of the nested BSDF in the mapped frame) for ``wo``, with
            the lit-side guard; eval, pdf and eval_pdf differ only in the method."""
            local, world, side = self._frame(si, active)
            active = mi.Bool(active) & self._lit_side(si, wo)
            return active, method(ctx, self._perturbed(si, local, world, side),
                                  local.to_local(wo), active)

        def eval(self, ctx, si, wo, active=True):
            active, value = self._query(self.nested.eval, ctx, si, wo, active)
            return dr.select(active, value, 0.0)

        def pdf(self, ctx, si, wo, active=True):
            active, pdf = self._query(self.nested.pdf, ctx, si, wo, active)
            return dr.select(active, pdf, 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            active, (value, pdf) = self._query(self.nested.eval_pdf, ctx, si, wo, active)
            return dr.select(active, value, 0.0), dr.select(active, pdf, 0.0)

        def sample(self, ctx, si, sample1, sample2, active=True):
            local, world, side = self._frame(si, active)
            bs, weight = self.nested.sample(ctx, self._perturbed(si, local, world, side),
                                            sample1, sample2, active)
            bs.wo = local.to_world(bs.wo)
            valid = mi.Bool(active) & self._lit_side(si, bs.wo)
            bs.pdf = dr.select(valid, bs.pdf, 0.0)
            return bs, dr.select(valid, weight, 0.0)

        def eval_diffuse_reflectance(self, si, active=True):
            return self.nested.eval_diffuse_reflectance(si, active)

        def traverse(self, callback):
            callback.put("nested_bsdf", self.nested, mi.ParamFlags.Differentiable)

        def to_string(self):
            return f"MappedNormalBSDF[nested={self.nested}]"

    mi.register_bsdf(PLUGIN, lambda props: MappedNormalBSDF(props))
    _registered.add(variant)
