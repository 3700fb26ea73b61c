"""Lightmap atlas: UV unwrap, texel rasterisation, dilation and the seam metric (docs/bake.md).

The `bake` backend stores lighting per *texel* of one atlas shared by every mesh instance. This
module owns the geometry side of that:

- `build_atlas`: lightmap UVs for every triangle of ``scene.triangles()``, from the stage's
  lightmap UV set (``primvars:st1``, or the primvar named by ``gipipe:bake:uvPrimvar``; loaded by
  `gipipe.scene` as ``Mesh.uv1``) repacked by xatlas at the requested texel density, or generated
  by xatlas (Young, "xatlas", github.com/jpcy/xatlas) when a mesh has none. Every instance gets
  its own charts: instances of one mesh are lit differently. On a stage with instancing, each
  mesh is unwrapped once (`_prototype_charts`) and every instance is packed with that chart
  layout (xatlas charts it from the UV islands, which costs a fraction of unwrapping), and the
  chart count is known before packing: the density is chosen from the surface area and the
  charts' padding overhead before the atlas is packed, padding is lowered (to 1 texel, what
  bilinear filtering needs) when the charts alone would not fit, and a stage whose charts
  cannot fit at one texel each is refused at once, naming the file.
- `rasterize_texels`: every triangle rasterised into UV space with *conservative* coverage
  (Hasselgren et al., "Conservative Rasterization", GPU Gems 2 ch. 42): a texel belongs to a
  triangle when its square overlaps it, so thin triangles and chart borders still get texels. A
  texel whose centre lies inside a triangle always wins over one that only touches it.
- `dilate`: fills empty texels from their filled neighbours, ``margin`` rings deep (Blender's
  bake margin, 16 by default), so bilinear lookups at chart borders never read black.
- `seam_edges` / `seam_error`: for each mesh edge the unwrap cut (same welded points, different
  lightmap UVs on its two triangles), the lightmap is sampled along both copies of the edge; the
  mean and max absolute difference is the seam error.

Conventions: texel (i, j) is column i, row j of a (H, W) array; it covers u in [i, i+1] / W and
v in [j, j+1] / H, its centre is at ((i + 0.5) / W, (j + 0.5) / H), exactly what an OpenGL
texture uploaded from that array samples (row 0 at t = 0). Lightmap EXR files are written with
row 0 at the top (v = 1), USD's st convention; see `gipipe.backends.mitsuba.bake`.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from gipipe.errors import GipipeError

DEFAULT_PADDING = 4          # texels between charts (xatlas PackOptions.padding)
DEFAULT_MAX_SIZE = 2048      # atlas size cap per side, texels
DEFAULT_MARGIN = 16          # dilation rings, texels (Blender's default bake margin)
PACKING_EFFICIENCY = 0.6     # charts + padding cover about this fraction of an xatlas atlas
FULL_PACKING = 0.8           # ... at best (2400 one-texel charts filled 82 % of a 216^2 atlas)
CHART_BORDER = 2             # texels xatlas adds around a chart for bilinear filtering (1 a side)
CREASE_COS = 0.999           # shading normals this close (about 2.6 deg) count as continuous
SEAM_SAMPLES_PER_EDGE = 8    # points sampled along each cut edge by the seam metric
INSET_TEXELS = 1.0 / 64.0   # sample points stay this far inside their triangle, in texels


# --------------------------------------------------------------------------------------------
# The atlas
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class LightmapAtlas:
    """Lightmap UVs and the world-space sample point of every texel. T triangles, N = 3T corners.

    uv: (N, 2) float32 lightmap UV per corner of ``scene.triangles()``, in [0, 1];
    texel_triangle: (H, W) int32 triangle covering each texel, -1 where empty;
    texel_position: (H, W, 3) float64 world position of the texel's sample point;
    texel_normal: (H, W, 3) float32 unit interpolated shading normal;
    texel_face_normal: (H, W, 3) float32 unit geometric normal of the texel's triangle;
    texels_per_unit: texels per world unit actually used (after the size cap);
    source: "uv1" (the stage's lightmap UVs, repacked) or "xatlas" (generated).
    """

    width: int
    height: int
    uv: np.ndarray
    texel_triangle: np.ndarray
    texel_position: np.ndarray
    texel_normal: np.ndarray
    texel_face_normal: np.ndarray
    texels_per_unit: float
    source: str
    padding: int
    chart_count: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def filled(self) -> np.ndarray:
        """(H, W) bool: texels that belong to a triangle (before dilation)."""
        return self.texel_triangle >= 0

    @property
    def texel_count(self) -> int:
        return int(np.count_nonzero(self.filled))

    def digest(self) -> str:
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.uv).tobytes())
        h.update(repr((self.width, self.height)).encode())
        return h.hexdigest()


def _blocks(tri) -> list[tuple[int, int, int, int]]:
    """(first_triangle, end_triangle, mesh, instance) of each contiguous mesh instance."""
    key = tri.mesh.astype(np.int64) * (1 << 32) + tri.instance.astype(np.int64)
    if len(key) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], len(key)]
    return [(int(s), int(e), int(tri.mesh[s]), int(tri.instance[s])) for s, e in zip(starts, ends)]


def _triangle_areas(p: np.ndarray) -> np.ndarray:
    t = p.reshape(-1, 3, 3)
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def _uv_areas(uv: np.ndarray) -> np.ndarray:
    t = uv.reshape(-1, 3, 2).astype(np.float64)
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _weld(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique rows and, per input row, the index of its unique row."""
    unique, inverse = np.unique(rows, axis=0, return_inverse=True)
    return unique, inverse.reshape(-1)


def build_atlas(scene, texels_per_unit: float, *, max_size: int = DEFAULT_MAX_SIZE,
                padding: int = DEFAULT_PADDING) -> LightmapAtlas:
    """Unwrap (or repack the stage's lightmap UVs), pack, and rasterise every texel.

    texels_per_unit: texel density, texels per world unit (> 0); lowered, with a note, when the
    atlas would exceed ``max_size`` texels per side. padding: texels between charts.
    Conservative coverage gives every chart at least one texel, however far below one texel it
    is; a mesh instance left without any texel (xatlas dropped its faces) is named in a warning.
    """
    import xatlas

    if not (texels_per_unit > 0 and math.isfinite(texels_per_unit)):
        raise GipipeError(f"bake: texels per unit must be positive, got {texels_per_unit}")
    tri = scene.triangles()
    notes: list[str] = []
    blocks = _blocks(tri)
    authored = [bool(tri.has_uv1[s]) for s, _, _, _ in blocks]
    use_uv1 = bool(blocks) and all(authored)
    if any(authored) and not use_uv1:
        notes.append("some meshes author lightmap UVs and some do not; xatlas unwrapped all")
    # xatlas works in float32 and has absolute epsilons: give it every mesh instance in its own
    # frame, recentred on its own bounds centre in float64 (translation does not change charts),
    # in units of the smallest instance's diagonal: the smallest mesh is unit-sized, far above
    # xatlas' area epsilon (FLT_EPSILON), and a float32 keeps every mesh's relative precision.
    # xatlas' texels_per_unit is the density in those units.
    local = [tri.positions[3 * s:3 * e] - 0.5 * (tri.positions[3 * s:3 * e].min(axis=0)
                                                 + tri.positions[3 * s:3 * e].max(axis=0))
             for s, e, _, _ in blocks]
    block_area = np.array([_triangle_areas(p).sum() for p in local])
    sizes = [float(np.linalg.norm(np.ptp(p, axis=0))) for p in local]
    unit = min([d for d in sizes if d > 0], default=1.0)

    area = float(block_area.sum())
    shared = None
    density = texels_per_unit
    if not use_uv1 and any(m.instance_count > 1 for m in scene.meshes):
        shared, charts = _prototype_charts(tri, blocks, local, unit)
        padding = _fit_padding(scene, charts, len(blocks), max_size, padding, notes)
        # Charts of equal area are the worst case for a given total (Cauchy-Schwarz): side
        # sqrt(A / C) d + CHART_BORDER + padding each, C of them filling the usable atlas.
        usable = math.sqrt(PACKING_EFFICIENCY) * max_size - math.sqrt(charts) * (
            CHART_BORDER + padding)
        fitted = max(usable, 0.0) / math.sqrt(area) if area > 0 else texels_per_unit
        if fitted < density:
            density = max(fitted, 1e-3 * texels_per_unit)
            notes.append(f"texel density lowered from {texels_per_unit:.6g} to {density:.6g} "
                         f"texels/unit to fit {charts} charts ({padding} texel padding) of "
                         f"{len(blocks)} mesh instances in the {max_size}-texel atlas cap "
                         f"(surface area {area:.6g} units^2)")
    else:
        if len(blocks) * (1 + CHART_BORDER + 1) ** 2 > FULL_PACKING * max_size ** 2:
            raise GipipeError(f"bake: {scene.path}: {len(blocks)} mesh instances cannot fit a "
                              f"{max_size}x{max_size} lightmap atlas even at one texel each; "
                              f"raise max_atlas_size (at most 16384)")
        side = math.sqrt(area / PACKING_EFFICIENCY) * texels_per_unit
        if side > max_size:
            density = texels_per_unit * max_size / side
            notes.append(f"texel density lowered from {texels_per_unit:.6g} to {density:.6g} "
                         f"texels/unit to fit the {max_size}-texel atlas cap (surface area "
                         f"{area:.6g} units^2, scene diagonal {scene.diagonal:.6g} units)")

    for attempt in range(6):
        atlas = xatlas.Atlas()
        for index, (s, e, _, _) in enumerate(blocks):
            p = local[index] / unit
            if use_uv1 or shared is not None:
                uv1 = (tri.uv1[3 * s:3 * e] if shared is None
                       else shared[blocks[index][2]]).astype(np.float64)
                # Charts come from the authored UV islands; scale them so UV area = world area
                # (in xatlas units), which makes xatlas' texels_per_unit a density per unit.
                uv_area = _uv_areas(uv1).sum()
                world_area = _triangle_areas(p).sum()
                k = math.sqrt(world_area / uv_area) if uv_area > 0 else 1.0
                rows = np.concatenate([p, uv1], axis=1)
                unique, inverse = _weld(rows)
                atlas.add_mesh(unique[:, :3].astype(np.float32),
                               inverse.reshape(-1, 3).astype(np.uint32),
                               uvs=(unique[:, 3:] * k).astype(np.float32))
            else:
                unique, inverse = _weld(p)
                atlas.add_mesh(unique.astype(np.float32), inverse.reshape(-1, 3).astype(np.uint32))
        chart_options = xatlas.ChartOptions()
        chart_options.use_input_mesh_uvs = use_uv1 or shared is not None
        pack = xatlas.PackOptions()
        pack.texels_per_unit = float(density * unit)
        pack.padding = int(padding)
        pack.bilinear = True
        pack.max_chart_size = int(max_size)
        atlas.generate(chart_options, pack)
        w, h = int(atlas.width), int(atlas.height)
        if atlas.atlas_count <= 1 and max(w, h) <= max_size:
            break
        shrink = max(max(w, h) / max_size, 1.0) * (1.1 if atlas.atlas_count > 1 else 1.02)
        density /= shrink
        notes.append(f"atlas {w}x{h} (pages {atlas.atlas_count}) over the cap; density "
                     f"lowered to {density:.6g} texels/unit")
    else:
        raise GipipeError(f"bake: {scene.path}: cannot fit the lightmap atlas into "
                          f"{max_size}x{max_size} texels; raise max_atlas_size or lower "
                          f"texels_per_unit")

    uv = np.zeros((3 * tri.count, 2), np.float32)
    for index, (s, e, _, _) in enumerate(blocks):
        vmapping, indices, uvs = atlas[index]
        if len(indices) != e - s:
            raise GipipeError(f"bake: xatlas returned {len(indices)} faces for "
                              f"{e - s} triangles of {scene.meshes[blocks[index][2]].path}")
        uv[3 * s:3 * e] = uvs[indices.reshape(-1)]
    if w > 0 and h > 0:
        texel_triangle, bary = rasterize_texels(uv, w, h)
    else:
        w = h = 1                              # xatlas packed nothing: one empty texel
        uv[:] = 0.5
        texel_triangle, bary = np.full((1, 1), -1, np.int32), np.zeros((1, 1, 3))
    per_block = np.bincount(np.searchsorted([s for s, _, _, _ in blocks],
                                            texel_triangle[texel_triangle >= 0], side="right") - 1,
                            minlength=len(blocks)) if blocks else np.zeros(0, np.int64)
    bare = [scene.meshes[blocks[i][2]].path for i in np.flatnonzero(per_block == 0)]
    if bare:
        notes.append(f"warning: {len(bare)} of {len(blocks)} mesh instance(s) got no lightmap "
                     f"texels at {density:.6g} texels/unit (the view shades them with whatever "
                     f"texel their UVs land on): {_listed_paths(bare)}")
    position, normal, face_normal = _texel_geometry(tri, texel_triangle, bary)
    return LightmapAtlas(w, h, uv, texel_triangle, position, normal, face_normal, float(density),
                         "uv1" if use_uv1 else "xatlas", int(padding), int(atlas.chart_count),
                         notes)


def _prototype_charts(tri, blocks, local, unit) -> tuple[dict[int, np.ndarray], int]:
    """Each mesh unwrapped once by xatlas, in its first instance's frame: {mesh index: (3T, 2)
    per-corner UVs whose islands are its charts}, and the chart count over every instance."""
    import xatlas

    shared: dict[int, np.ndarray] = {}
    charts_of: dict[int, int] = {}
    for index, (s, e, mesh, _) in enumerate(blocks):
        if mesh in shared:
            continue
        unique, inverse = _weld(local[index] / unit)
        atlas = xatlas.Atlas()
        atlas.add_mesh(unique.astype(np.float32), inverse.reshape(-1, 3).astype(np.uint32))
        pack = xatlas.PackOptions()
        pack.padding = 1
        pack.resolution = 1024     # only the charts matter here: any packing keeps the islands
        atlas.generate(xatlas.ChartOptions(), pack)
        _, indices, uvs = atlas[0]
        shared[mesh] = uvs[indices.reshape(-1)].astype(np.float32)
        charts_of[mesh] = int(atlas.chart_count)
    charts = sum(charts_of[mesh] for _, _, mesh, _ in blocks)
    return shared, charts


def _fit_padding(scene, charts: int, instances: int, max_size: int, padding: int,
                 notes: list[str]) -> int:
    """The padding (<= the requested one, >= 1) at which ``charts`` charts of one texel take at
    most half of a ``max_size`` atlas; refuse the stage (naming its file) when even 1 texel of
    padding does not fit them (each such chart takes (1 + CHART_BORDER + 1)^2 texels)."""
    budget = PACKING_EFFICIENCY * max_size ** 2
    chosen = None
    for p in range(int(padding), 0, -1):
        if charts * (1 + CHART_BORDER + p) ** 2 <= 0.5 * budget:
            chosen = p
            break
    if chosen is None and charts * (2 + CHART_BORDER) ** 2 <= FULL_PACKING * max_size ** 2:
        chosen = 1
    if chosen is None:
        raise GipipeError(
            f"bake: {scene.path}: {charts} lightmap charts over {instances} mesh instances "
            f"cannot fit a {max_size}x{max_size} atlas even at one texel each (they need at "
            f"least {charts * (2 + CHART_BORDER) ** 2} texels with 1 texel of padding); raise "
            f"max_atlas_size (at most 16384)")
    if chosen < padding:
        notes.append(f"chart padding lowered from {padding} to {chosen} texel(s): {charts} "
                     f"charts over {instances} mesh instances")
    return chosen


def _listed_paths(paths: list[str], shown: int = 3) -> str:
    unique = list(dict.fromkeys(paths))
    more = f" and {len(unique) - shown} more" if len(unique) > shown else ""
    return ", ".join(unique[:shown]) + more


# --------------------------------------------------------------------------------------------
# Conservative rasterisation into UV space
# --------------------------------------------------------------------------------------------

def _edge_functions(a, b, cx, cy, sign):
    """Edge function of a->b at (cx, cy), positive inside, and its gradient's L1 norm and L2."""
    gx = -(b[:, 1] - a[:, 1]) * sign
    gy = (b[:, 0] - a[:, 0]) * sign
    e = gx * (cx - a[:, 0]) + gy * (cy - a[:, 1])
    return e, np.abs(gx) + np.abs(gy), np.hypot(gx, gy)


def rasterize_texels(uv: np.ndarray, width: int, height: int, *, half_size: float = 0.5,
                     chunk: int = 1 << 22) -> tuple[np.ndarray, np.ndarray]:
    """Which triangle covers each texel, and the barycentrics of the texel's sample point.

    uv: (3T, 2) corner UVs in [0, 1]; half_size: half the side of the square tested against each
    triangle, in texels (0.5: the texel itself, conservative coverage). Returns
    (texel_triangle (H, W) int32, -1 where empty; bary (H, W, 3) float64, >= 0, summing to 1).
    A texel's sample point is its centre when that lies in the triangle, else the centre's
    barycentrics clamped onto the triangle. Vectorised, ``chunk`` candidate texels at a time.
    """
    t = uv.reshape(-1, 3, 2).astype(np.float64) * np.array([width, height], np.float64)
    best_score = np.full(width * height, -np.inf)
    best_tri = np.full(width * height, -1, np.int64)
    best_bary = np.zeros((width * height, 3))
    signed = (t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1]) - \
             (t[:, 2, 0] - t[:, 0, 0]) * (t[:, 1, 1] - t[:, 0, 1])
    live = np.flatnonzero(np.abs(signed) > 1e-12)
    # Texel i's square [i + 0.5 - half, i + 0.5 + half] strictly overlaps the triangle's box.
    lo = np.floor(t[live].min(axis=1) - 0.5 - half_size).astype(np.int64) + 1
    hi = np.ceil(t[live].max(axis=1) + half_size - 0.5).astype(np.int64) - 1  # inclusive
    lo = np.clip(lo, 0, [width - 1, height - 1])
    hi = np.clip(hi, 0, [width - 1, height - 1])
    nx = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    ny = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    counts = nx * ny
    start = 0
    while start < len(live):
        stop = start + max(1, int(np.searchsorted(np.cumsum(counts[start:]), chunk)))
        sel = slice(start, min(stop, len(live)))
        start = sel.stop
        tris = live[sel]
        c = counts[sel]
        owner = np.repeat(np.arange(len(tris)), c)
        local = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        ix = lo[sel][owner, 0] + local % nx[sel][owner]
        iy = lo[sel][owner, 1] + local // nx[sel][owner]
        cx, cy = ix + 0.5, iy + 0.5
        tt = t[tris][owner]
        sign = np.sign(signed[tris][owner])
        e0, l0, n0 = _edge_functions(tt[:, 1], tt[:, 2], cx, cy, sign)  # opposite corner 0
        e1, l1, n1 = _edge_functions(tt[:, 2], tt[:, 0], cx, cy, sign)
        e2, l2, n2 = _edge_functions(tt[:, 0], tt[:, 1], cx, cy, sign)
        # Separating-axis test of the square against the three edge lines (the bounding box
        # axes were already tested by the candidate range).
        overlap = (e0 + half_size * l0 > 0) & (e1 + half_size * l1 > 0) & \
                  (e2 + half_size * l2 > 0)
        score = np.minimum(np.minimum(e0 / n0, e1 / n1), e2 / n2)  # signed distance, >0 inside
        area2 = np.abs(signed[tris][owner])
        bary = np.stack([e0, e1, e2], axis=1) / area2[:, None]
        key = iy * width + ix
        key, score, bary, tri_of = key[overlap], score[overlap], bary[overlap], tris[owner][overlap]
        if not len(key):
            continue
        order = np.lexsort((-score, key))
        key, score, bary, tri_of = key[order], score[order], bary[order], tri_of[order]
        first = np.r_[True, key[1:] != key[:-1]]
        key, score, bary, tri_of = key[first], score[first], bary[first], tri_of[first]
        better = score > best_score[key]
        k = key[better]
        best_score[k] = score[better]
        best_tri[k] = tri_of[better]
        best_bary[k] = bary[better]
    filled = best_tri >= 0
    # Keep every sample point INSET_TEXELS inside its triangle: a point exactly on an edge
    # where two walls meet lies on the other wall's plane, and its rays leak through the crack
    # (AO 1 along every concave corner). lambda_k >= inset / altitude_k, capped for slivers.
    tri_of = best_tri[filled]
    corners = t[tri_of]
    edge_len = np.stack([np.linalg.norm(corners[:, 2] - corners[:, 1], axis=1),
                         np.linalg.norm(corners[:, 0] - corners[:, 2], axis=1),
                         np.linalg.norm(corners[:, 1] - corners[:, 0], axis=1)], axis=1)
    altitude = np.abs(signed[tri_of])[:, None] / np.maximum(edge_len, 1e-300)
    floor = np.minimum(INSET_TEXELS / np.maximum(altitude, 1e-300), 0.25)
    b = np.maximum(best_bary[filled], floor)
    b /= np.maximum(b.sum(axis=1, keepdims=True), 1e-300)
    best_bary[filled] = b
    return (best_tri.reshape(height, width).astype(np.int32),
            best_bary.reshape(height, width, 3))


def _texel_geometry(tri, texel_triangle, bary):
    h, w = texel_triangle.shape
    position = np.zeros((h, w, 3))
    normal = np.zeros((h, w, 3), np.float32)
    face_normal = np.zeros((h, w, 3), np.float32)
    filled = texel_triangle >= 0
    t = texel_triangle[filled].astype(np.int64)
    b = bary[filled]
    corners = 3 * t[:, None] + np.arange(3)
    p = tri.positions[corners]                                   # (n, 3, 3) float64
    position[filled] = np.einsum("nk,nkc->nc", b, p)
    n = np.einsum("nk,nkc->nc", b, tri.normals[corners].astype(np.float64))
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 1e-12, n / np.maximum(length, 1e-300), fn)
    normal[filled] = n.astype(np.float32)
    face_normal[filled] = fn.astype(np.float32)
    return position, normal, face_normal


def crease_insets(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far each triangle's points must stay off its edges and corners where other surfaces
    meet them, in units of the points' ray offset (`rays.inset_texel_points`).

    positions: (3T, 3) float64 world corners (``scene.triangles().positions``). Returns
    (edge, corner), (T, 3) float64 each, >= 0:
    - edge[:, k], for the edge opposite corner k: cot(angle / 2), the angle the smallest
      between the triangle and another triangle sharing that edge (both measured perpendicular
      to it, in their planes; pi, so 0, where none does or the neighbour continues the plane).
      A point that far off the line leaves a wall at that angle in front of its offset origin by
      about the offset itself (`rays` module doc: texel points).
    - corner[:, k]: the distance from corner k that keeps a point that far off every crease
      edge touching the corner but not the triangle (its coplanar sibling's crease, seen from the
      vertex they share): cot(angle / 2) / sin(beta), beta the angle between that crease edge
      and the nearer of the triangle's own edges at the corner (sin(beta) read as 1 from 90
      degrees: the crease then leaves the corner away from the triangle).
    Shared means corners equal to 2^-30 of the largest coordinate, across meshes and instances;
    a wall standing on a face's interior (a T-junction) shares no edge and is not seen.
    """
    t = positions.reshape(-1, 3, 3).astype(np.float64)
    edge_factor = np.zeros((len(t), 3))
    corner_factor = np.zeros((len(t), 3))
    if not len(t):
        return edge_factor, corner_factor
    grid = max(float(np.abs(t).max()), 1e-300) * 2.0 ** -30
    _, ids = _weld(np.round(t.reshape(-1, 3) / grid).astype(np.int64))
    ids = ids.reshape(-1, 3)
    tri = np.repeat(np.arange(len(t)), 3)
    k = np.tile(np.arange(3), len(t))
    a, b = ids[tri, (k + 1) % 3], ids[tri, (k + 2) % 3]
    pairs = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    pairs, tri, k = pairs[order], tri[order], k[order]
    same = (pairs[1:] == pairs[:-1]).all(axis=1)
    if not same.any():
        return edge_factor, corner_factor
    # Every two copies of an edge (consecutive in the sort; an edge shared by more than two
    # triangles, rare, has its copies paired all with all).
    starts = np.flatnonzero(np.r_[True, ~same])
    sizes = np.diff(np.r_[starts, len(pairs)])
    first, second = [np.flatnonzero(same)], [np.flatnonzero(same) + 1]
    for start, size in zip(starts[sizes > 2], sizes[sizes > 2]):
        i, j = np.triu_indices(size, 1)
        first.append(start + i)
        second.append(start + j)
    first, second = np.concatenate(first), np.concatenate(second)
    rows = np.arange(len(t))

    def inward(m):
        """Unit vector in triangle tri[m]'s plane, perpendicular to its edge k[m], into it."""
        corners = t[tri[m]]
        start = corners[np.arange(len(m)), (k[m] + 1) % 3]
        along = corners[np.arange(len(m)), (k[m] + 2) % 3] - start
        along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-300)
        side = corners[np.arange(len(m)), k[m]] - start
        side -= np.einsum("ij,ij->i", side, along)[:, None] * along
        return side / np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-300)

    cos = np.clip(np.einsum("ij,ij->i", inward(first), inward(second)), -1.0, 1.0)
    half = 0.5 * np.arccos(cos)
    # cot(angle / 2); a flat neighbour's (angle pi, up to rounding) is 0, a fold's unbounded.
    cot = np.divide(np.cos(half), np.sin(half), out=np.full_like(half, np.inf),
                    where=np.sin(half) > 0)
    cot[cos < -1.0 + 1e-12] = 0.0
    for m in (first, second):
        np.maximum.at(edge_factor, (tri[m], k[m]), cot)
    # Crease edges (welded end ids, world ends, factor), each once per direction, by start id.
    crease = cot > 0
    if not crease.any():
        return edge_factor, corner_factor
    ends = pairs[first[crease]]
    ends = np.concatenate([ends, ends[:, ::-1]])
    factor = np.tile(cot[crease], 2)
    where = np.concatenate([first[crease], first[crease]])
    local = [(k[where] + 1) % 3, (k[where] + 2) % 3]
    points = t[tri[where]]
    end_points = np.stack([points[np.arange(len(where)), local[0]],
                           points[np.arange(len(where)), local[1]]], axis=1)
    flip = ids[tri[where], local[0]] != ends[:, 0]      # this copy's first end is the other id
    end_points[flip] = end_points[flip][:, ::-1]
    direction = end_points[:, 1] - end_points[:, 0]
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
    by_start = np.argsort(ends[:, 0], kind="stable")
    sorted_start = ends[by_start, 0]
    for c in range(3):
        vertex = ids[:, c]
        lo = np.searchsorted(sorted_start, vertex, "left")
        hi = np.searchsorted(sorted_start, vertex, "right")
        count = hi - lo
        if not count.any():
            continue
        owner = np.repeat(rows, count)
        edge = by_start[np.repeat(lo, count) + np.arange(int(count.sum()))
                        - np.repeat(np.cumsum(count) - count, count)]
        other = ends[edge, 1]
        # The triangle's own edges at this corner are the edge factors' business.
        foreign = (other != ids[owner, (c + 1) % 3]) & (other != ids[owner, (c + 2) % 3])
        owner, edge = owner[foreign], edge[foreign]
        if not len(owner):
            continue
        sines = []
        for nxt in ((c + 1) % 3, (c + 2) % 3):
            side = t[owner, nxt] - t[owner, c]
            side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-300)
            # A point along this side, r from the corner, is r sin(beta) off the crease's
            # line, or r off the crease itself where that leaves the corner away from it.
            along = np.einsum("ij,ij->i", side, direction[edge])
            sines.append(np.where(along > 0, np.linalg.norm(np.cross(side, direction[edge]),
                                                            axis=1), 1.0))
        sine = np.minimum(sines[0], sines[1])
        need = np.divide(factor[edge], sine, out=np.full_like(sine, np.inf), where=sine > 0)
        np.maximum.at(corner_factor[:, c], owner, need)
    return edge_factor, corner_factor


def footprint_texels(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) bool: every texel a bilinear lookup inside some triangle can read.

    A bilinear lookup at a point reads the four texels whose centres lie within one texel of it
    (L-infinity), so this is conservative coverage with a square of half side 1.
    """
    tri, _ = rasterize_texels(uv, width, height, half_size=1.0)
    return tri >= 0


# --------------------------------------------------------------------------------------------
# Dilation
# --------------------------------------------------------------------------------------------

def dilate(values: np.ndarray, filled: np.ndarray, margin: int = DEFAULT_MARGIN):
    """Fill empty texels from their 8 neighbours, one ring per step, ``margin`` steps.

    values: (H, W) or (H, W, C); filled: (H, W) bool. Each newly filled texel gets the mean of
    its already-filled neighbours. Returns (values, filled) as new arrays.
    """
    out = np.array(values, dtype=np.float32, copy=True)
    scalar = out.ndim == 2
    if scalar:
        out = out[..., None]
    mask = np.array(filled, dtype=bool, copy=True)
    h, w = mask.shape
    for _ in range(int(margin)):
        if mask.all():
            break
        pv = np.pad(out * mask[..., None], ((1, 1), (1, 1), (0, 0)))
        pm = np.pad(mask.astype(np.float32), 1)
        total = np.zeros_like(out)
        count = np.zeros((h, w), np.float32)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dx == 0 and dy == 0:
                    continue
                total += pv[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                count += pm[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        grow = (~mask) & (count > 0)
        if not grow.any():
            break
        out[grow] = total[grow] / count[grow][:, None]
        mask |= grow
    return (out[..., 0] if scalar else out), mask


# --------------------------------------------------------------------------------------------
# Bilinear lookup (what GL_LINEAR with clamp-to-edge returns) and the seam metric
# --------------------------------------------------------------------------------------------

def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample an (H, W[, C]) texel array at (n, 2) UVs in [0, 1] like GL_LINEAR, clamp to edge."""
    h, w = image.shape[:2]
    x = np.clip(uv[:, 0].astype(np.float64) * w - 0.5, 0, w - 1)
    y = np.clip(uv[:, 1].astype(np.float64) * h - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    if image.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


@dataclass(frozen=True)
class SeamEdges:
    """Cut edges: (E, 2, 2) UVs of the edge's two endpoints on side A and side B (matched)."""

    side_a: np.ndarray
    side_b: np.ndarray
    cut_edges: int          # edges cut by the unwrap with continuous shading normals (measured)
    crease_edges: int       # cut edges across a crease (normals differ): not measured
    shared_edges: int       # welded edges with exactly two triangles


def seam_edges(scene, atlas: LightmapAtlas) -> SeamEdges:
    """Edges shared by two triangles of one mesh instance whose lightmap UVs differ.

    Points are welded by `Mesh.point_ids` (the source point of each corner); gprims, whose
    corners are not shared, are welded by identical positions in the mesh's own space.
    """
    tri = scene.triangles()
    side_a, side_b = [], []
    cut = crease = shared = 0
    for s, e, m, _ in _blocks(tri):
        mesh = scene.meshes[m]
        ids = mesh.point_ids.astype(np.int64)
        if len(np.unique(ids)) == len(ids):      # not welded (gprims): weld by position
            _, ids = _weld(mesh.positions)
        corners = np.arange(3 * s, 3 * e).reshape(-1, 3)
        # flatten_meshes swaps corners 1 and 2 under a mirroring transform: follow the world
        # order.
        if np.linalg.det(mesh.transforms[tri.instance[s]][:3, :3]) < 0:
            ids = ids.reshape(-1, 3)[:, [0, 2, 1]].reshape(-1)
        pid = ids.reshape(-1, 3)
        a = np.concatenate([corners[:, [0, 1]], corners[:, [1, 2]], corners[:, [2, 0]]])
        pa = np.concatenate([pid[:, [0, 1]], pid[:, [1, 2]], pid[:, [2, 0]]])
        swap = pa[:, 0] > pa[:, 1]
        pa_sorted = np.where(swap[:, None], pa[:, ::-1], pa)
        a_sorted = np.where(swap[:, None], a[:, ::-1], a)  # corners ordered like the point ids
        key = pa_sorted[:, 0] * (int(pa.max()) + 1) + pa_sorted[:, 1]
        order = np.argsort(key, kind="stable")
        key, a_sorted = key[order], a_sorted[order]
        uniq, start, count = np.unique(key, return_index=True, return_counts=True)
        pairs = start[count == 2]
        shared += len(pairs)
        ca, cb = a_sorted[pairs], a_sorted[pairs + 1]
        uv_a, uv_b = atlas.uv[ca], atlas.uv[cb]                     # (E, 2, 2)
        is_cut = np.abs(uv_a - uv_b).max(axis=(1, 2)) > 1e-7
        na, nb = tri.normals[ca], tri.normals[cb]
        smooth = (np.sum(na * nb, axis=2) >= CREASE_COS).all(axis=1)
        crease += int(np.count_nonzero(is_cut & ~smooth))
        keep = is_cut & smooth
        cut += int(np.count_nonzero(keep))
        side_a.append(uv_a[keep])
        side_b.append(uv_b[keep])
    empty = np.zeros((0, 2, 2), np.float32)
    return SeamEdges(np.concatenate(side_a) if side_a else empty,
                     np.concatenate(side_b) if side_b else empty, cut, crease, shared)


def seam_error(lightmap: np.ndarray, seams: SeamEdges,
               samples: int = SEAM_SAMPLES_PER_EDGE) -> dict[str, float]:
    """Mean and max |difference| of a (dilated) lightmap sampled along both sides of cut edges.

    Colour lightmaps use the mean over channels. Returns {"mean", "p99", "max", "edges"} (p99:
    the 99th percentile over sample points, which a single texel under interpenetrating
    geometry cannot move); all 0 when no edge is cut.
    """
    if not len(seams.side_a):
        return {"mean": 0.0, "p99": 0.0, "max": 0.0, "edges": 0}
    s = (np.arange(samples) + 0.5) / samples
    def along(side):
        p = side[:, :1] * (1 - s[None, :, None]) + side[:, 1:] * s[None, :, None]
        return p.reshape(-1, 2)
    va, vb = bilinear(lightmap, along(seams.side_a)), bilinear(lightmap, along(seams.side_b))
    diff = np.abs(va - vb)
    if diff.ndim == 2:
        diff = diff.mean(axis=1)
    return {"mean": float(diff.mean()), "p99": float(np.percentile(diff, 99)),
            "max": float(diff.max()), "edges": int(len(seams.side_a))}


# --------------------------------------------------------------------------------------------
# Optional denoising in texel space
# --------------------------------------------------------------------------------------------

DENOISE_RADIUS = 2            # texels: a 5 x 5 neighbourhood
DENOISE_SIGMA_POSITION = 1.0  # texels of world distance (Gaussian sigma)
DENOISE_SIGMA_NORMAL = 0.05   # 1 - cos of the normal angle (exponential falloff)


def denoise(values: np.ndarray, variance: np.ndarray | None, atlas: LightmapAtlas,
            radius: int = DENOISE_RADIUS):
    """Edge-aware (cross-bilateral) filter of baked texels, guided by world position and normal.

    Tomasi & Manduchi's bilateral filter with the weights taken from the G-buffer-like guides a
    lightmap has (as in Unity's lightmap denoising "A-Trous" guides): neighbours in UV space
    count only when they are close in *world* space (sigma DENOISE_SIGMA_POSITION texels, so
    texels of other charts that happen to be adjacent in the atlas get ~0 weight) and face the
    same way. values/variance: (H, W[, C]) on the atlas; returns both filtered (variance as
    sum w^2 var / (sum w)^2, the variance of the weighted mean of independent texels).
    """
    scalar = values.ndim == 2
    v = values[..., None] if scalar else values
    var = None if variance is None else (variance[..., None] if scalar else variance)
    filled = atlas.filled
    h, w = filled.shape
    texel_world = 1.0 / max(atlas.texels_per_unit, 1e-300)
    inv_two_sigma2 = 1.0 / (2.0 * (DENOISE_SIGMA_POSITION * texel_world) ** 2)
    pos, nrm = atlas.texel_position, atlas.texel_normal.astype(np.float64)
    r = int(radius)

    def pad(a):
        return np.pad(a, [(r, r), (r, r)] + [(0, 0)] * (a.ndim - 2))

    pv, pvar, pp, pn, pf = pad(v), None if var is None else pad(var), pad(pos), pad(nrm), pad(filled)
    total = np.zeros_like(v, dtype=np.float64)
    total_var = None if var is None else np.zeros_like(var, dtype=np.float64)
    weight_sum = np.zeros((h, w))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            sl = (slice(r + dy, r + dy + h), slice(r + dx, r + dx + w))
            d2 = np.sum((pp[sl] - pos) ** 2, axis=2)
            cos = np.sum(pn[sl] * nrm, axis=2)
            wgt = np.exp(-d2 * inv_two_sigma2 - (1.0 - cos) / DENOISE_SIGMA_NORMAL) * pf[sl]
            wgt *= filled
            total += wgt[..., None] * pv[sl]
            if total_var is not None:
                total_var += (wgt ** 2)[..., None] * pvar[sl]
            weight_sum += wgt
    safe = np.where(filled, weight_sum, 1.0)[..., None]   # a filled texel weighs itself 1
    out = np.where(filled[..., None], total / safe, v).astype(np.float32)
    out_var = None
    if total_var is not None:
        out_var = np.where(filled[..., None], total_var / safe ** 2, var).astype(np.float32)
    if scalar:
        out = out[..., 0]
        out_var = None if out_var is None else out_var[..., 0]
    return out, out_var
