"""Spawning secondary rays without self-intersection, at any scale (Dr.Jit, vectorised).

Wächter & Binder, "A Fast and Robust Method for Avoiding Self-Intersection", Ray Tracing Gems
(2019), chapter 6. The hit point is pushed off the surface along the geometric normal by a fixed
number of float ulps per component (an offset that grows with the magnitude of the coordinate,
like the rounding error of the hit point does), and by a small absolute distance for components
near zero, where counting ulps would give almost no offset.

Why gipipe does this itself: Mitsuba 3.9.1's ``si.spawn_ray`` offsets by about
``8.9e-5 * (1 + max|p|)``, an absolute epsilon that is far too big for a small scene (AO between
planes 1e-3 apart reads 0.168 instead of 0.25) and that rounds away for a scene far from the
origin. The reference traces in a camera-relative frame measured in AO radii
(`gipipe.backends.mitsuba.translate`): the ulp offsets are scale-free, and the absolute term
below is 2^-20 AO radii, far below anything AO resolves.

The algorithm is the paper's (Listing 6-1); two of its constants are tightened (chosen when the
frame was the bounds centre and diagonal, where every coordinate is at most ~0.5 and the rounding
error of a hit point is a few ulps of 0.5; the camera-relative frame keeps them, re-measured
below):
    ORIGIN = 1/32          components with |p| below this use the absolute offset (paper)
    FLOAT_SCALE = 2^-20    absolute offset near the origin (paper: 1/65536); in the camera-
                           relative frame, 2^-20 AO radii around the eye
    INT_SCALE = 32         ulps per unit of normal elsewhere (paper: 256)
Tuned against: stages/parallel_planes.usda (gap = 1/283 of the diagonal), where the paper's
1/65536 lifts every AO ray origin by 0.4% of the gap and reads 0.2473 instead of 0.25 (9.6
standard errors at 48x48x1024); these constants read 0.2493 +- 0.0003 (0.2494 +- 0.0003, whole
image, in the camera-relative frame), and a rotated lone plane
at scales 1e-4..1e4, up to 1e5 sizes from the origin, keeps AO exactly 1 (no self-hit in 147k
rays per case), as it did down to FLOAT_SCALE = 2^-23, INT_SCALE = 2.

Those offsets scale with the hit point's own coordinates, but a hit point's rounding error
scales with its triangle's vertex coordinates: Mitsuba computes ``si.p = b0 p0 + b1 p1 + b2 p2``
in float32, and the ray-triangle test that must then miss the triangle the ray leaves from works
on ``p_i - o``. A triangle 100 AO radii across hit near the eye (the origin of the camera-relative
frame) has |p| ~ 0.3 but |p_i| ~ 50: its hit points are off the plane by ~1e-5, the ulp offset
of |p| ~ 0.3 is ~1e-6, and AO between two 200 x 200 quads under a rotated parent read 0.07
instead of 0.25 (the rotation makes every component of the error non-zero; unrotated, the
error along the normal is exactly 0). So every spawned ray also moves along the normal by
pbrt-v4's bound on that error (Pharr, Jakob, Humphreys, "Physically Based Rendering", 4th ed.,
section 6.8.6, ``OffsetRayOrigin``: ``d = dot(|n|, pError)``), with the error taken from the
vertices:
    pError_j = VERTEX_ERROR_GAMMA * max_i |p_ij|       (`triangle_error`, `hit_error`)
pbrt's own bound, gamma(7) * sum_i |b_i p_ij|, assumes pbrt's intersector; Embree's (which
Mitsuba's LLVM variants use) measures ``t`` from ``p0 - o``, whose error grows with the largest
vertex even for a hit at a small vertex, so the maximum replaces the barycentric sum (at most
3x larger, and no barycentrics needed: bake texels are not ray hits). VERTEX_ERROR_GAMMA is
gamma(7) = 7u / (1 - 7u), u = 2^-24, with a measured margin of 4: on a lone 200 x 200 quad (two
triangles) under a rotated parent, R = 2, camera 0.2 above it, the share of 24 x 24 pixels
with a self-hit (AO < 1 at 64 spp) is 100% without the term, 99% at 1/16 of it, 15% at 1/8,
0 from 1/4 up (and no baked texel below 1). On a triangle L AO radii across the offset is
~4e-7 L radii: occluders closer than ~1e-6 of the triangle's size are out of reach.

Both offsets move the origin off the surface the ray leaves from, and only off that one. A hit
point on a crease, where two surfaces meet (a floor and a wall of a closed box), lies in the
other surface's plane too, and after rounding on either side of it: the floor's offset runs
along the wall (a right angle) or into it (an acute one), so rays towards the wall start on it
or behind it and pass (AO 1.0 at a crease whose true AO is 0.5; 0.0 with Embree's robust mode,
which then sees the wall's back). A camera ray hits a crease exactly wherever a pixel centre
lies on one, as on the image diagonals of a box seen from its symmetry plane
(stages/cornell_box.usda at 96x72: 23 crease pixels read ~1.0 among neighbours near 0.5). What
is known to be free space there is the segment the ray arrived along. So a hit point that knows
its arrival (``back``: the vector from the hit to the arriving ray's origin, ``-ray.d * si.t``)
leaves from a point on that segment instead: moved back along it by the step that lifts it off
its own surface as far as the offsets above do (their lift along ``ng`` / the cosine of the
arrival), so a flat surface's rays start exactly as high as before and only the way there
changes. Two caps: half the arriving segment, and CREASE_BACKOFF times the largest per-axis
offset plus error bound; a ray arriving too grazingly for that gets the rest of its lift from
the offsets above (scaled down). Only rays leaving to the side the ray came from take it; the
bake's texel points arrive along no ray and keep the plain offsets (texel points, below).

Measured on wedges (two 40 x 40 or 400 x 400 quads meeting at an interior angle, randomly
rotated; camera rays from 0.3 .. 5 AO radii aimed at random crease points; AO rays uniform over
the hemisphere; a ray is wrong when it is occluded inside the free wedge or escapes into a wall;
3 runs of 24.5k rays per angle). Wrong without the move: 100 % at 10 .. 45 degrees, 11 .. 25 %
at 90, none from 135. With it: none from 10 to 160 degrees at CREASE_BACKOFF = 64; at 16, 0
.. 1.3 % at 10 degrees (the cap binding) and none from 20; at 4, 0.04 .. 21 % at 45 and 15 ..
96 % below. An
earlier form that moved back by a fixed 16 times the offset after the full normal offset left
1.6 % wrong at 45 degrees and 4.9 % at 20, and its extra lift moved two 200 x 200 parallel
quads (tests/test_ray_offsets.py) from AO 0.2471 to 0.2468; this form reads 0.2471 (same random
numbers; exact 0.25, SE 0.0011). Ten more runs per angle (tests/test_reference_creases.py,
which checks two of them): none wrong from 5 to 175 degrees on 40- and 400-unit quads, 0.02 %
on 4000-unit ones (there the vertices round by ~1e-3, as much as the grazing band of 1e-3 the
judge leaves out, so a few grazing rays count).

Texel points: a bake texel's sample point lies on its triangle and arrived along no ray, so
there is no free segment to leave from; where the atlas clamps it onto (or near) an edge that
a wall meets, the offset starts its rays behind that wall. With h the most the offsets move it
(`offset_reach`, either side), a point d from the edge of a wall at interior angle a starts
d sin(a) - h cos(a) in front of the wall's plane (with the offset along the normal), at least
h when d >= h cot(a / 2). So `inset_texel_points` moves each point that much off every edge
(`atlas.crease_insets`: cot(a / 2) of the smallest angle to a triangle sharing the edge, 0 where
none does or it continues the plane) and off every corner that a crease edge of a coplanar
sibling touches (the distance that keeps points near the corner that far off that crease), each
capped at CREASE_INSET_CAP of the altitude. A point already far enough inside stays bit for bit.
In the 10-degree prism of tests/test_bake_creases.py, 3000 sizes from the camera (h ~7e-3 of its
size), 260 of 9360 texels read the sun's direct light through the crease before (the wall's
crease row, 195, and 65 lid texels along the lid's 85-degree crease); with the inset none do,
and 1102 points move, by at most 0.16 of the size (at the corner of the wall's other triangle,
whose diagonal leaves the crease at 45 degrees); the other 8258 bake ao, irradiance_direct and
irradiance_indirect bit for bit as before, and the moved ones' AO (R = 0.1 of the size) falls
from a mean of 0.515 (up to 1.0, through the crack) to 0.168. The
ordinary stages' offsets are far below the atlas's own 1/64-texel inset: no point of the
Cornell box, the hallway or the wall foot moves, 4 of 40706 of two_rooms (<= 0.17 texel, corners
of thin triangles), 275 of 14521 of the forest (<= 0.1 texel). Not seen: a wall standing on a
face's interior (a T-junction) shares no edge, and a triangle smaller than the inset (the cap).
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

ORIGIN = 1.0 / 32.0
FLOAT_SCALE = 2.0 ** -20
INT_SCALE = 32.0
# A shadow ray to a point on a light shape stops this fraction of its length short of it (as
# Mitsuba's own ShadowEpsilon). The llvm_ad variants intersect spheres in float32, where the
# quadratic loses up to sqrt(u) ~ 2.4e-4 of the distance for a ray grazing the sphere; with
# 1e-6, 5 / 30 / 55 % of the shadow rays to a sphere light 20 / 60 / 200 of its radii away hit
# the light itself, and the bake's direct irradiance there read 7..14 % low.
SHADOW_SHORTEN = 1e-3
# How far back along its arriving ray a hit point's origin may move, in units of its largest
# per-axis offset plus error: the cap only binds for rays arriving within ~1/64 rad of grazing
# (module doc, creases: measured on wedges of 10 .. 160 degrees).
CREASE_BACKOFF = 64.0
# A bake texel's point is kept off a crease edge by its rays' offset reach times cot(angle / 2)
# (module doc: texel points), but by at most this barycentric share per edge (as the atlas's
# own inset): a sliver or a triangle smaller than the inset keeps its points nearer its edges.
CREASE_INSET_CAP = 0.25
UNIT_ROUNDOFF = 2.0 ** -24                       # float32
VERTEX_ERROR_GAMMA = 7 * UNIT_ROUNDOFF / (1 - 7 * UNIT_ROUNDOFF)   # pbrt-v4's gamma(7)


def triangle_error(p0, p1, p2):
    """Bound on the rounding error of a float32 point on the triangle (p0, p1, p2), per axis
    (module doc): VERTEX_ERROR_GAMMA * max_i |p_i|. Arguments and result: mi.Point3f /
    mi.Vector3f (Dr.Jit) or (n, 3) numpy arrays, Mitsuba space (as the mesh holds them)."""
    if isinstance(p0, dr.ArrayBase):
        return mi.Vector3f(VERTEX_ERROR_GAMMA * dr.maximum(dr.maximum(dr.abs(p0), dr.abs(p1)),
                                                           dr.abs(p2)))
    import numpy as np
    largest = np.maximum(np.maximum(np.abs(p0), np.abs(p1)), np.abs(p2))
    return (VERTEX_ERROR_GAMMA * largest.astype(np.float64)).astype(np.float32)


def hit_error(si, active=True):
    """`triangle_error` of the triangle each ``si`` (mi.SurfaceInteraction3f) hit: mi.Vector3f,
    zero for misses and for shapes that are not meshes (sphere light shapes compute their point
    by reprojection onto the sphere, whose error the ulp offset already covers)."""
    on_mesh = mi.Bool(active) & si.is_valid() & si.shape.is_mesh()
    mesh = mi.MeshPtr(si.shape)
    face = mesh.face_indices(si.prim_index, on_mesh)
    corners = [mesh.vertex_position(face[k], on_mesh) for k in range(3)]
    return dr.select(on_mesh, triangle_error(*corners), mi.Vector3f(0.0))


def offset_ray_origin(p, ng, p_error=None, back=None):
    """``p`` moved off its surface to the side ``ng`` points to (Listing 6-1, constants above),
    then further along ``ng`` by pbrt's ``dot(|ng|, p_error)`` when ``p_error`` is given; with
    ``back`` on that side, the point as high on the arriving segment instead (module doc:
    creases).

    p: mi.Point3f hit points (float32, Mitsuba space); ng: mi.Vector3f geometric normals (unit)
    on the side the new ray leaves from; p_error: mi.Vector3f per-axis bound on the rounding
    error of ``p`` (`hit_error`, `triangle_error`) or None; back: mi.Vector3f from ``p`` to the
    origin of the ray that found it (free space), or None. Returns an mi.Point3f.
    """
    out = []
    for axis in range(3):
        pa, na = p[axis], ng[axis]
        # of_i = int(int_scale * n): a C cast, i.e. truncation toward zero.
        of_i = mi.Int32(INT_SCALE * na)
        bits = dr.reinterpret_array(mi.Int32, pa)
        # Moving away from zero adds ulps to the bit pattern; for negative p that means subtracting.
        p_i = dr.reinterpret_array(mi.Float, bits + dr.select(pa < 0, -of_i, of_i))
        out.append(dr.select(dr.abs(pa) < ORIGIN, dr.fma(FLOAT_SCALE, na, pa), p_i))
    origin = mi.Point3f(out[0], out[1], out[2])
    if p_error is not None:
        # pbrt rounds p + d n away from the surface with NextFloatUp/Down; here the ulp offset
        # just applied is already >= INT_SCALE ulps along the normal, far more than that rounding.
        origin = dr.fma(dr.dot(dr.abs(ng), p_error), ng, origin)
    if back is None:
        return origin
    # Leave from the arriving segment (free space) at the point as high above the surface as
    # ``origin``; what a capped step leaves short of that lift comes from ``offset``, scaled.
    offset = origin - p
    lift = dr.dot(offset, ng)
    moved = dr.abs(offset) + (p_error if p_error is not None else 0.0)
    reach = dr.maximum(dr.maximum(moved.x, moved.y), moved.z)
    length = dr.norm(back)
    wi = back / length
    cos_in = dr.dot(wi, ng)
    usable = (cos_in > 0) & (length > 0) & dr.isfinite(length) & (lift > 0)
    step = dr.minimum(dr.minimum(lift / cos_in, CREASE_BACKOFF * reach), 0.5 * length)
    rest = dr.maximum(0.0, 1.0 - step * cos_in / lift)
    return dr.select(usable, p + step * wi + rest * offset, origin)


def spawn_ray(p, ng, d, maxt=dr.inf, p_error=None, back=None):
    """A ray leaving the surface at ``p`` in direction ``d``, bounded by ``maxt``.

    p: mi.Point3f; ng: mi.Vector3f geometric normal (either orientation: the origin is offset to
    the side ``d`` leaves to); d: mi.Vector3f unit direction; maxt: mi.Float or float, Mitsuba-space
    length; p_error: the rounding-error bound of ``p`` (`hit_error`), or None; back: the vector
    from ``p`` to the origin of the ray that hit it (``-ray.d * si.t``: creases, module doc),
    or None. Returns an mi.Ray3f.
    """
    side = dr.select(dr.dot(d, ng) >= 0, 1.0, -1.0)
    origin = offset_ray_origin(p, ng * side, p_error, back)
    return mi.Ray3f(origin, d, mi.Float(maxt), mi.Float(0.0), dr.zeros(mi.Color0f))


def spawn_ray_to(p, ng, target, target_n=None, p_error=None):
    """A shadow ray from the surface at ``p`` towards ``target``, stopping SHADOW_SHORTEN of
    its length short of it.

    target: mi.Point3f; target_n: mi.Vector3f normal of the surface ``target`` lies on (e.g. a
    sampled point on an area light), or None for a point in empty space. Both ends are offset,
    so neither surface is hit by its own shadow ray. p_error: as `spawn_ray`.
    """
    if target_n is not None:
        toward = dr.select(dr.dot(target_n, p - target) >= 0, 1.0, -1.0)
        target = offset_ray_origin(target, target_n * toward)
    d = target - p
    side = dr.select(dr.dot(d, ng) >= 0, 1.0, -1.0)
    origin = offset_ray_origin(p, ng * side, p_error)
    d = target - origin
    dist = dr.norm(d)
    return mi.Ray3f(origin, d / dist, dist * (1.0 - SHADOW_SHORTEN), mi.Float(0.0),
                    dr.zeros(mi.Color0f))


def spawn_shadow_ray(p, ng, ds, p_error=None, back=None):
    """The shadow ray of a sampled light direction ``ds`` (mi.DirectionSample3f) from ``p``.

    Lights at a finite distance (area, point) get a segment that stops short of the offset
    light sample; lights at infinity (directional, constant: ``ds.dist`` is inf) an
    unbounded ray along ``ds.d``. p_error, back: as `spawn_ray`.
    """
    finite = dr.isfinite(ds.dist)
    side = dr.select(dr.dot(ds.d, ng) >= 0, 1.0, -1.0)
    origin = offset_ray_origin(p, ng * side, p_error, back)
    toward = dr.select(dr.dot(ds.n, p - ds.p) >= 0, 1.0, -1.0)
    target = offset_ray_origin(ds.p, ds.n * toward)
    d = target - origin
    dist = dr.norm(d)
    direction = dr.select(finite, d / dist, ds.d)
    maxt = dr.select(finite, dist * (1.0 - SHADOW_SHORTEN), dr.inf)
    return mi.Ray3f(origin, direction, maxt, mi.Float(0.0), dr.zeros(mi.Color0f))


def offset_reach(p, ng, p_error):
    """How far `offset_ray_origin` moves ``p`` to either side of ``ng``, at most: (n,) float64.

    numpy twin of its ulp and absolute offsets (bit for bit on the float32 point) plus the
    rounding-error term. p: (n, 3) float32 points, ng: (n, 3) float32 unit normals, p_error:
    (n, 3) float32 `triangle_error` bounds; all Mitsuba space."""
    import numpy as np

    p = np.asarray(p, np.float32)
    ng = np.asarray(ng, np.float32)
    reach = np.zeros(len(p))
    for side in (1.0, -1.0):
        n = (side * ng).astype(np.float32)
        of_i = np.trunc(np.float32(INT_SCALE) * n).astype(np.int32)
        bits = p.view(np.int32)
        stepped = (bits + np.where(p < 0, -of_i, of_i)).view(np.float32)
        near = p.astype(np.float64) + FLOAT_SCALE * n.astype(np.float64)
        moved = np.where(np.abs(p) < ORIGIN, near, stepped.astype(np.float64))
        offset = np.linalg.norm(moved - p, axis=1)
        reach = np.maximum(reach, offset)
    return reach + np.einsum("ij,ij->i", np.abs(ng.astype(np.float64)),
                             np.asarray(p_error, np.float64))


def inset_texel_points(p, v0, v1, v2, reach, edge_factor, corner_factor):
    """Bake texel points moved into their triangles: off edge k by ``reach * edge_factor[:, k]``
    and off corner k by ``reach * corner_factor[:, k]`` (`atlas.crease_insets`), each share
    capped at CREASE_INSET_CAP (module doc: texel points). A point already that far inside is
    returned exactly as it was.

    p: (n, 3) float64 points on the triangles (v0, v1, v2) ((n, 3) float64 each), Mitsuba
    space; reach: (n,) `offset_reach` of the points; edge_factor, corner_factor: (n, 3), for
    edge k opposite corner k and for corner k. Returns ((n, 3) float64 points, (n,) bool: which
    moved)."""
    import numpy as np

    corners = np.stack([v0, v1, v2], axis=1)                     # (n, 3 corners, 3)
    normal = np.cross(v1 - v0, v2 - v0)
    area2 = np.linalg.norm(normal, axis=1)
    live = area2 > 0
    # Barycentrics: the sub-triangle opposite each corner over the whole.
    unit = np.divide(normal, area2[:, None], out=np.zeros_like(normal), where=live[:, None])
    b = np.stack([np.einsum("ij,ij->i", np.cross(corners[:, (k + 1) % 3] - p,
                                                 corners[:, (k + 2) % 3] - p), unit)
                  for k in range(3)], axis=1)
    b = np.divide(b, area2[:, None], out=np.zeros_like(b), where=live[:, None])
    edge = np.stack([np.linalg.norm(corners[:, (k + 2) % 3] - corners[:, (k + 1) % 3], axis=1)
                     for k in range(3)], axis=1)
    altitude = np.divide(area2[:, None], edge, out=np.zeros_like(edge), where=edge > 0)

    def share(distance):
        """A distance from edge k (or corner k, beyond the parallel to edge k) as a share of
        the altitude onto edge k, capped."""
        return np.minimum(np.divide(distance, altitude, out=np.full_like(edge, np.inf),
                                    where=altitude > 0), CREASE_INSET_CAP)

    floor = np.where(edge_factor > 0, share(reach[:, None] * edge_factor), 0.0)
    ceiling = 1.0 - np.where(corner_factor > 0, share(reach[:, None] * corner_factor), 0.0)
    raised, lowered = b < floor, b > ceiling
    moved = live & (raised | lowered).any(axis=1)
    # First off the corners: a share above its ceiling gives its surplus to the other two in
    # proportion to their shares (raising them breaks no floor). Then off the edges: a share
    # below its floor takes the shortfall from the others, in proportion to their excess over
    # their floors (lowering them breaks no ceiling; the floors sum to <= 3 CREASE_INSET_CAP
    # < 1, which leaves enough).
    surplus = np.where(lowered, b - ceiling, 0.0).sum(axis=1, keepdims=True)
    rest = np.where(lowered, 0.0, b)
    b = np.where(lowered, ceiling,
                 b + surplus * rest / np.maximum(rest.sum(axis=1, keepdims=True), 1e-300))
    raised = b < floor
    excess = np.where(raised, 0.0, b - floor)
    deficit = np.where(raised, floor - b, 0.0).sum(axis=1, keepdims=True)
    total = np.maximum(excess.sum(axis=1, keepdims=True), 1e-300)
    inset = np.where(raised, floor, b - deficit * excess / total)
    out = np.array(p, np.float64, copy=True)
    out[moved] = np.einsum("nk,nkc->nc", inset[moved], corners[moved])
    return out, moved
