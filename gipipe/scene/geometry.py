"""Per-mesh geometry helpers of the loader, all vectorised: transforms, fan triangulation,
normals, zero-area culling, primvar expansion, and the split of a mesh by its GeomSubsets."""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from pxr import UsdGeom

from gipipe.errors import StageError


# The largest world coordinate or size a stage may have: every backend ends in float32.
MAX_COORDINATE = float(np.finfo(np.float32).max)

GPRIM_TYPES = ("Cube", "Sphere", "Cylinder", "Cone", "Capsule", "Plane")


def gf_matrix(m) -> np.ndarray:
    """Gf.Matrix4d (row vectors) -> numpy (4, 4) float64 (column vectors)."""
    return np.array(m, dtype=np.float64).reshape(4, 4).T


def check_transform(xf: np.ndarray, file, prim) -> None:
    """Refuse a (4, 4) local-to-world matrix that is not finite or is singular (one line
    naming ``prim``)."""
    if not np.all(np.isfinite(xf)):
        raise StageError(file, "transform is not finite (NaN or Inf)", prim)
    s = np.linalg.svd(xf[:3, :3], compute_uv=False)
    if s[-1] <= 1e-12 * max(s[0], 1e-300) or s[0] == 0:
        raise StageError(file, "transform is singular (a zero scale collapses the geometry)", prim)


def world_matrix(xform_cache, prim, file) -> np.ndarray:
    """The checked (4, 4) local-to-world matrix of ``prim`` from a UsdGeom.XformCache (lights,
    cameras, instancers): a one-line `StageError` when it is not finite or singular."""
    xf = gf_matrix(xform_cache.GetLocalToWorldTransform(prim))
    check_transform(xf, file, str(prim.GetPath()))
    return xf


def check_transforms(transforms: np.ndarray, prims: list[str], file) -> None:
    """`check_transform` for (K, 4, 4) matrices at once; the error names the first bad prim.

    Singular: |det A| <= 1e-12 * |a1| |a2| |a3| (Hadamard's bound, so scale-invariant).
    """
    finite = np.isfinite(transforms).all(axis=(1, 2))
    if not finite.all():
        raise StageError(file, "transform is not finite (NaN or Inf)",
                         prims[int(np.argmin(finite))])
    a = transforms[:, :3, :3]
    bound = np.prod(np.linalg.norm(a, axis=1), axis=1)
    singular = (np.abs(np.linalg.det(a)) <= 1e-12 * bound) | (bound == 0)
    if singular.any():
        raise StageError(file, "transform is singular (a zero scale collapses the geometry)",
                         prims[int(np.argmax(singular))])


def fan_triangulate(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate faces with ``counts`` vertices each (all >= 3).

    Returns (tri_fv (T, 3) int64 indices into the face-vertex list, tri_face (T,) int64).
    Face f with n vertices gives triangles (v0, v_k+1, v_k+2), k = 0 .. n-3.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if len(counts) and counts.min() == counts.max():   # one polygon size (all quads, ...)
        n, faces = int(counts[0]), len(counts)
        k = np.arange(n - 2)
        fan = np.stack([np.zeros_like(k), k + 1, k + 2], axis=1)           # (n - 2, 3)
        tri = ((np.arange(faces) * n)[:, None, None] + fan).reshape(-1, 3)
        return tri, np.repeat(np.arange(faces), n - 2)
    starts = np.cumsum(counts) - counts
    per_face = counts - 2
    tri_face = np.repeat(np.arange(len(counts)), per_face)
    first_tri = np.cumsum(per_face) - per_face
    k = np.arange(len(tri_face)) - np.repeat(first_tri, per_face)
    base = starts[tri_face]
    return np.stack([base, base + k + 1, base + k + 2], axis=1), tri_face


def normalise(n: np.ndarray, fallback: np.ndarray) -> tuple[np.ndarray, int]:
    """Unit normals; zero-length or non-finite ones are replaced by ``fallback`` (counted)."""
    length = np.sqrt(np.einsum("ij,ij->i", n, n))
    bad = ~np.isfinite(length) | (length <= 1e-30)
    if bad.any():
        n = np.where(bad[:, None], fallback, n)
        length = np.sqrt(np.einsum("ij,ij->i", n, n))
    return n / np.maximum(length, 1e-300)[:, None], int(bad.sum())


def _length2(v: list[np.ndarray]) -> np.ndarray:
    """Squared length of vectors given as 3 component arrays. Summed as (x + z) + y, the order
    np.einsum("ij,ij->i") uses on (n, 3) rows (as this code once did), so the results, and the
    normals divided by them, stay the same to the bit."""
    return (v[0] * v[0] + v[2] * v[2]) + v[1] * v[1]


def _cross(a: list[np.ndarray], b: list[np.ndarray]) -> list[np.ndarray]:
    """a x b for vectors given as 3 component arrays (np.cross without its per-call overhead)."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


# Triangles per chunk in `cull_zero_area`: the temporaries stay in cache (2x faster than one
# pass over 400k triangles, measured on the load benchmark).
CULL_CHUNK = 16384


def cull_zero_area(points: np.ndarray, corners: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e1 x e2 (3, T) float64, |e1 x e2| (T,), keep (T,) bool) of triangles whose corners are
    ``points[corners]`` (3T corner indices; None: ``points`` are the (3T, 3) corners), with e1,
    e2 the edges from corner 0. Corners are gathered a chunk at a time, never all at once.

    A triangle is kept when twice its area exceeds 1e-12 times its longest squared edge, a
    scale-free test. Worked per component on 1-D views (x0 y0 z0 x1 ... z2 of each triangle),
    which numpy runs far faster than (T, 3) rows of three, in chunks that stay in cache.
    """
    count = (len(points) if corners is None else len(corners)) // 3
    cross, area2, keep = np.empty((3, count)), np.empty(count), np.empty(count, bool)
    for start in range(0, count, CULL_CHUNK):
        if corners is None:
            corner = points[3 * start:3 * (start + CULL_CHUNK)].reshape(-1, 9)
        else:
            corner = np.take(points, corners[3 * start:3 * (start + CULL_CHUNK)],
                             axis=0).reshape(-1, 9)
        e1 = [corner[:, 3 + c] - corner[:, c] for c in range(3)]
        e2 = [corner[:, 6 + c] - corner[:, c] for c in range(3)]
        normal = _cross(e1, e2)
        area = np.sqrt(_length2(normal))
        for c in range(3):
            cross[c, start:start + CULL_CHUNK] = normal[c]
        area2[start:start + CULL_CHUNK] = area
        # |e3|^2 <= 2 (|e1|^2 + |e2|^2), so clearing this bound (with a margin for rounding)
        # keeps a triangle; only the few that do not take the exact longest-edge test.
        sure = area > 2.001e-12 * (_length2(e1) + _length2(e2))
        doubtful = np.flatnonzero(~sure)
        if len(doubtful):
            d1 = [v[doubtful] for v in e1]
            d2 = [v[doubtful] for v in e2]
            d3 = [b - a for a, b in zip(d1, d2)]
            edge2 = np.maximum(np.maximum(_length2(d1), _length2(d2)), _length2(d3))
            sure[doubtful] = area[doubtful] > 1e-12 * np.maximum(edge2, 1e-300)
        keep[start:start + CULL_CHUNK] = sure
    return cross, area2, keep


@dataclass
class Topology:
    """Triangulation of one mesh: what primvar expansion needs."""

    n_points: int
    n_faces: int
    n_face_vertices: int
    tri_fv: np.ndarray     # (3T,) indices into the face-vertex list
    tri_face: np.ndarray   # (T,) source face
    point_ids: np.ndarray  # (3T,) source point


def expand_primvar(values, indices, interpolation: str, topo: Topology, width: int, file, prim,
            name: str) -> np.ndarray:
    """Primvar values -> per-corner (3T, width) float64, checking the length per interpolation.

    ``values`` must be a Vt array of ``width``-vectors (float, double or half): usd-core reads a
    scalar ``point3f normals`` or an ``int[] normals`` without complaint, gipipe refuses them.
    """
    kind = type(values).__name__
    if not re.fullmatch(rf"Vec{width}[dfh]Array", kind):
        shown = {"Vec3f": "a single 3-vector", "Vec2f": "a single 2-vector"}.get(kind, kind)
        raise StageError(file, f"{name} is {shown}, expected an array of {width}-vectors", prim)
    try:
        data = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise StageError(file, f"{name} has values of an unusable type", prim) from None
    if data.ndim == 1 and width > 1:
        if data.size % width:
            raise StageError(file, f"{name} values are not {width}-vectors", prim)
        data = data.reshape(-1, width)
    data = data.reshape(len(data), -1)
    if data.shape[1] != width:
        raise StageError(file, f"{name} values have {data.shape[1]} components, expected {width}",
                         prim)
    if indices is not None and len(indices):
        idx = np.asarray(indices, dtype=np.int64)
        if idx.min() < 0 or idx.max() >= len(data):
            raise StageError(file, f"{name} indices point outside its {len(data)} values", prim)
        data = data[idx]
    expected = {"constant": 1, "uniform": topo.n_faces, "vertex": topo.n_points,
                "varying": topo.n_points, "faceVarying": topo.n_face_vertices}.get(interpolation)
    if expected is None:
        raise StageError(file, f"{name} has unknown interpolation {interpolation!r}", prim)
    if len(data) != expected:
        raise StageError(file, f"{name} has {len(data)} values but {interpolation} interpolation "
                               f"needs {expected}", prim)
    if interpolation == "constant":
        return np.broadcast_to(data[0], (len(topo.tri_fv), width)).copy()
    if interpolation == "uniform":
        return np.repeat(data[topo.tri_face], 3, axis=0)
    if interpolation in ("vertex", "varying"):
        return data[topo.point_ids]
    return data[topo.tri_fv]


def read_primvar(prim, name: str, time, authored: set[str] | None = None):
    """(values, indices, interpolation) of an authored primvar, or None.

    authored: the prim's authored property names, when the caller has them (saves a lookup).
    """
    if authored is not None and f"primvars:{name}" not in authored:
        return None
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    if not pv or not pv.HasAuthoredValue():
        return None
    values = pv.Get(time)
    if values is None:
        return None
    indices = pv.GetIndices(time) if pv.IsIndexed() else None
    return values, indices, pv.GetInterpolation()


def split_by_material(record: dict, face_materials: np.ndarray, subset_paths: dict) -> list:
    """One `Mesh` record per material of a mesh with per-face materials (GeomSubsets).

    Every piece keeps the whole mesh's points (the same array) and bounds and takes its own
    triangles' corners; the piece of the mesh's own material keeps the mesh's path, the others
    are named by their GeomSubset. Every backend draws, translates and bakes meshes, each with
    one material, so splitting here is what honours the subsets everywhere.
    """
    tri_material = face_materials[record["face_ids"]]
    pieces = []
    for material in np.unique(tri_material).tolist():
        tris = np.flatnonzero(tri_material == material)
        corners = (3 * tris[:, None] + np.arange(3)).ravel()
        piece = dict(record, material=int(material),
                     path=record["path"] if material == record["material"]
                     else subset_paths.get(material, record["path"]),
                     point_ids=record["point_ids"][corners], face_ids=record["face_ids"][tris])
        for name in ("corner_normals", "uv", "uv1"):
            if record[name] is not None:
                piece[name] = record[name][corners]
        if record["face_normals"] is not None:
            piece["face_normals"] = record["face_normals"][tris]
        pieces.append(piece)
    return pieces
