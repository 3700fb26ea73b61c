"""World-space geometry of a `Scene`: the `Triangles` record, every instance flattened into it,
and the world bounds computed without flattening. Both batch meshes of one shape into one
matmul. The scene model (`gipipe.scene.model`) builds on this module; it reads the `Mesh`
records by their fields only."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:   # annotations only: the model imports this module
    from gipipe.scene.model import Mesh


@dataclass(frozen=True, eq=False)
class Triangles:
    """All geometry flattened to world space (instances expanded). N = 3T corners.

    positions: (N, 3) float64 world; normals: (N, 3) float32 unit; uv, uv1: (N, 2) float32
    (zeros where a mesh has none; ``has_uv`` / ``has_uv1`` (T,) bool say which); material,
    mesh, instance: (T,) int32; double_sided: (T,) bool.
    """

    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    uv1: np.ndarray
    has_uv: np.ndarray
    has_uv1: np.ndarray
    material: np.ndarray
    mesh: np.ndarray
    instance: np.ndarray
    double_sided: np.ndarray

    @property
    def count(self) -> int:
        return len(self.material)


def _length(v: np.ndarray) -> np.ndarray:
    """|v| over the last axis (3): what np.linalg.norm(v, axis=-1) computes, to the bit, without
    its slow reduction over rows of three."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.sqrt((x * x + y * y) + z * z)


def _groups(keys: list) -> list[np.ndarray]:
    """Indices of equal keys, one array per distinct key (ascending within each)."""
    members: dict = {}
    for index, key in enumerate(keys):
        members.setdefault(key, []).append(index)
    return [np.array(v, np.int64) for v in members.values()]


def _runs(indices: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) positions in ``indices`` of runs of consecutive values."""
    breaks = np.flatnonzero(np.diff(indices) != 1) + 1
    edges = [0, *breaks.tolist(), len(indices)]
    return list(zip(edges[:-1], edges[1:]))



# Values per batched matmul in `flatten_meshes` / `world_bounds`: 2 MiB of float64 keeps the
# temporaries in cache (measured on the 1M-triangle benchmark: 1 << 22 was 1.6x slower).
BATCH_VALUES = 1 << 18


def _batches(group: np.ndarray, per_mesh: int) -> list[np.ndarray]:
    """Split a group of meshes into batches of about BATCH_VALUES values each."""
    step = max(1, BATCH_VALUES // max(per_mesh, 1))
    return [group[i:i + step] for i in range(0, len(group), step)]


def flatten_meshes(meshes: list[Mesh]) -> Triangles:
    """World-space `Triangles` of every instance.

    Meshes of one shape (triangle count, point count, instance count, UV sets) are stacked and
    transformed in one batched matmul per group, not one per mesh: a scene of thousands of small
    meshes costs a handful of numpy calls. Each instance transforms the mesh's points, then the
    corners gather them (a grid mesh has 5x fewer points than corners); a mesh with more points
    than corners transforms its corners instead. Normals go through the inverse transpose;
    instances with a mirroring transform get two corners of each triangle swapped so the
    winding still agrees with the normals.
    """
    sizes = np.array([m.triangle_count * m.instance_count for m in meshes], np.int64)
    total = int(sizes.sum())
    starts = np.concatenate([[0], np.cumsum(sizes)])
    pos = np.empty((3 * total, 3), np.float64)
    nrm = np.empty((3 * total, 3), np.float32)
    uv = np.zeros((3 * total, 2), np.float32)
    uv1 = np.zeros((3 * total, 2), np.float32)
    instance = np.empty(total, np.int32)
    live = [i for i, size in enumerate(sizes) if size]
    gather = {i: len(meshes[i].points) <= len(meshes[i].point_ids) for i in live}
    shapes = [(meshes[i].triangle_count, len(meshes[i].points) if gather[i] else 0,
               meshes[i].instance_count, meshes[i].uv is not None, meshes[i].uv1 is not None,
               meshes[i].corner_normals is None) for i in live]
    for group in _groups(shapes):
        members = np.asarray(live, np.int64)[group]
        t, n_points, k, has_uv, has_uv1, flat = shapes[int(group[0])]
        for batch in _batches(members, 3 * t * k * 3):
            group_meshes = [meshes[i] for i in batch]
            transforms = np.stack([m.transforms for m in group_meshes])      # (M, K, 4, 4)
            a = transforms[:, :, :3, :3]                                      # (M, K, 3, 3)
            source = [m.points if n_points else m.positions for m in group_meshes]
            p = np.matmul(np.stack(source)[:, None],
                          a.transpose(0, 1, 3, 2)) + transforms[:, :, None, :3, 3]
            if n_points:                                  # (M, K, P, 3) -> (M, K, 3T, 3)
                ids = np.stack([m.point_ids for m in group_meshes])          # (M, 3T)
                rows = (np.arange(len(batch) * k) * n_points).reshape(len(batch), k, 1) + \
                    ids[:, None, :]
                p = np.take(p.reshape(-1, 3), rows.ravel(), axis=0).reshape(len(batch), k, -1, 3)
            normals = [m.face_normals if flat else m.corner_normals for m in group_meshes]
            n = np.matmul(np.stack(normals).astype(np.float64)[:, None],
                          np.linalg.inv(a))                   # n^T M^-1 = (M^-T n)^T
            n /= np.maximum(_length(n), 1e-300)[..., None]    # (M, K, T or 3T, 3)
            mirrored = np.linalg.det(a) < 0                                   # (M, K)
            swap = np.arange(3 * t).reshape(t, 3)[:, [0, 2, 1]].ravel()
            if mirrored.any():
                p[mirrored] = p[mirrored][:, swap]
                if not flat:                  # a face normal is the same at every corner
                    n[mirrored] = n[mirrored][:, swap]
            uv_blocks = []
            for present, name, dst in ((has_uv, "uv", uv), (has_uv1, "uv1", uv1)):
                if present:
                    block = np.broadcast_to(np.stack([getattr(m, name) for m in group_meshes])
                                            [:, None], (len(batch), k, 3 * t, 2)).copy()
                    if mirrored.any():
                        block[mirrored] = block[mirrored][:, swap]
                    uv_blocks.append((block, dst))
            per_instance = np.repeat(np.arange(k, dtype=np.int32), t)
            for lo, hi in _runs(batch):                  # consecutive meshes: one block copy
                first, last = int(batch[lo]), int(batch[hi - 1])
                tris = slice(int(starts[first]), int(starts[last + 1]))
                corners = slice(3 * tris.start, 3 * tris.stop)
                pos[corners] = p[lo:hi].reshape(-1, 3)
                if flat:
                    nrm[corners].reshape(-1, 3, 3)[:] = n[lo:hi].reshape(-1, 1, 3)
                else:
                    nrm[corners] = n[lo:hi].reshape(-1, 3)
                for block, dst in uv_blocks:
                    dst[corners] = block[lo:hi].reshape(-1, 2)
                instance[tris] = np.tile(per_instance, hi - lo)

    def per_mesh(values, dtype):
        return np.repeat(np.asarray(values, dtype=dtype), sizes) if len(meshes) else \
            np.zeros(0, dtype)

    return Triangles(pos, nrm, uv, uv1,
                     per_mesh([m.uv is not None for m in meshes], bool),
                     per_mesh([m.uv1 is not None for m in meshes], bool),
                     per_mesh([m.material for m in meshes], np.int32),
                     per_mesh(np.arange(len(meshes)), np.int32), instance,
                     per_mesh([m.double_sided for m in meshes], bool))


def world_bounds(meshes: list[Mesh]) -> np.ndarray:
    """(2, 3) world min / max of every instance's points, without flattening the triangles.

    An instance whose transform only scales and translates (a diagonal 3x3, the common case)
    maps the box of the mesh's own bounds onto exactly the box of its transformed points: each
    world coordinate is a * x + t (the zero terms of the product add nothing), monotonic in x
    under rounding too, so no point needs transforming and the bounds are the same to the bit.
    The other instances transform their points: meshes with the same number of points and
    instances in one batched matmul.
    """
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    live = [m for m in meshes if m.instance_count and m.triangle_count]
    if not live:
        return np.stack([lo, hi])
    transforms = np.concatenate([m.transforms for m in live])               # (N, 4, 4)
    owner = np.repeat(np.arange(len(live)), [m.instance_count for m in live])
    boxes = np.stack([m.local_bounds if m.local_bounds is not None else
                      np.stack([m.points.min(axis=0), m.points.max(axis=0)]) for m in live])
    a = transforms[:, :3, :3]
    diagonal = ~np.any(a * (1 - np.eye(3)) != 0, axis=(1, 2))
    if diagonal.any():
        scale = np.einsum("nii->ni", a[diagonal])
        shift = transforms[diagonal, :3, 3]
        ends = scale[:, None, :] * boxes[owner[diagonal]] + shift[:, None, :]   # (n, 2, 3)
        lo = np.minimum(lo, ends.min(axis=(0, 1)))
        hi = np.maximum(hi, ends.max(axis=(0, 1)))
    if diagonal.all():
        return np.stack([lo, hi])
    rotated = [(live[i], transforms[(owner == i) & ~diagonal])
               for i in np.unique(owner[~diagonal]).tolist()]
    points = [m.points if m.used_points is None else m.used_points for m, _ in rotated]
    shapes = [(len(p), len(t)) for p, (_, t) in zip(points, rotated)]
    for group in _groups(shapes):
        count, k = shapes[int(group[0])]
        for batch in _batches(group, count * k * 3):
            transforms = np.stack([rotated[i][1] for i in batch])           # (M, K, 4, 4)
            w = np.matmul(np.stack([points[i] for i in batch])[:, None],
                          transforms[:, :, :3, :3].transpose(0, 1, 3, 2)) + \
                transforms[:, :, None, :3, 3]
            w = w.reshape(-1, 3)
            lo = np.minimum(lo, [w[:, c].min() for c in range(3)])   # per column: 7x faster
            hi = np.maximum(hi, [w[:, c].max() for c in range(3)])   # than min(axis=0)
    return np.stack([lo, hi])
