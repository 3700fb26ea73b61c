"""Reading UsdGeom.Mesh prims and tessellated gprims: the loader's `MeshReader`.

`MeshReader.read_mesh` reads and validates one mesh's arrays into a `_RawMesh`;
`MeshReader.build_meshes` then does the numeric work (triangulation, culling, normals, primvar
expansion) for all meshes at once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import UsdGeom, UsdLux, UsdShade, Vt

from gipipe.errors import StageError
from gipipe.scene.geometry import (Topology, cull_zero_area, expand_primvar, fan_triangulate,
                                   normalise, read_primvar, split_by_material)
from gipipe.scene.gprims import tessellate_gprim
from gipipe.scene.light_prims import read_light_inputs
from gipipe.scene.lights import LightInputs, radiometric
from gipipe.scene.model import Mesh, repeat_per_corner

# What a mesh's points may be authored as (point3f[] in the schema; double and half read too).
POINT_ARRAYS = (Vt.Vec3fArray, Vt.Vec3dArray, Vt.Vec3hArray)
# Applied API schemas that cannot make a mesh a light (so the two HasAPI calls are skipped).
NOT_LIGHT_SCHEMAS = frozenset({"MaterialBindingAPI", "GeomModelAPI", "MotionAPI",
                               "SkelBindingAPI"})


@dataclass
class _RawMesh:
    """What `MeshReader.read_mesh` reads of one UsdGeom.Mesh; turned into a `Mesh` in one batch."""

    path: str
    points: np.ndarray          # (P, 3) as usd-core returns them (float32 for point3f[])
    counts: np.ndarray          # (F,) int32
    indices: np.ndarray         # (FV,) int32
    material: int
    left_handed: bool
    double_sided: bool
    smooth: bool                # subdivisionScheme != none: computed normals are smooth
    normals: tuple | None       # (values, indices, interpolation) or None
    uv: tuple | None
    uv1: tuple | None
    light_inputs: LightInputs | None
    # (F,) int32 material index per source face where GeomSubsets of family materialBind bind
    # other materials to some faces (`MeshReader._face_materials`); None: one material.
    face_materials: np.ndarray | None = None
    # GeomSubset path of each material index that ``face_materials`` holds (the piece's name).
    subset_paths: dict | None = None
    uv_name: str = "st"         # the primvar ``uv`` was read from (`MaterialBindings.uv_primvar`)


class MeshReader:
    """Reads the meshes and gprims of one load, and counts what it fixed or skipped.

    The loader owns one: `read_mesh` and `gprim_mesh` read one prim each (the loader and its
    instancing share the results between instances); `build_meshes` then turns every
    `_RawMesh` of the loader's list into `Mesh` fields at once. The counts (zero-area
    triangles, bad normals, subdivision meshes, empty meshes, unread features) become the
    loader's counted warnings.

    time: Usd.TimeCode to read at; file: the stage (named in errors); warnings: the load's
    list; bindings: the load's `MaterialBindings`; lightmap_uv_primvar: the second UV set.
    """

    def __init__(self, time, file, warnings: list[str], bindings, lightmap_uv_primvar: str):
        self.time, self.file, self.warnings = time, file, warnings
        self.bindings = bindings
        self.lightmap_uv_primvar = str(lightmap_uv_primvar)
        # Arguments for attribute.Get: none for the default time, which saves usd-core's Python
        # binding a TimeCode conversion per call (a few us per mesh).
        self._at = () if time.IsDefault() else (time,)
        self.zero_area = 0
        self.bad_normals = 0
        self.subdivided = 0
        self.empty_meshes: list[str] = []      # paths, reported as one counted warning
        self.unread_features: dict[str, list[str]] = {}   # feature -> mesh paths (one warning)

    def read_mesh(self, prim, material: int, path: str | None = None,
                  names=None) -> _RawMesh | None:
        """The arrays and flags of a UsdGeom.Mesh, validated; the numeric work comes later.

        names: the prim's authored property names, when the caller has them. Attributes that
        are not authored are not read: they have their schema fallbacks (rightHanded, single
        sided, catmullClark).
        """

        path = str(prim.GetPath()) if path is None else path
        authored = set(prim.GetAuthoredPropertyNames() if names is None else names)
        t = self.time
        at = self._at
        points = prim.GetAttribute("points").Get(*at)
        counts = prim.GetAttribute("faceVertexCounts").Get(*at)
        fvi = prim.GetAttribute("faceVertexIndices").Get(*at)
        if points is None or counts is None or fvi is None:
            self.empty_meshes.append(path)
            return None
        if not isinstance(points, POINT_ARRAYS):    # usd-core returns whatever type is authored
            raise StageError(self.file, f"points are not 3-vectors (read as "
                                        f"{type(points).__name__})", path)
        if not (isinstance(counts, Vt.IntArray) and isinstance(fvi, Vt.IntArray)):
            raise StageError(self.file, "invalid topology: faceVertexIndices / faceVertexCounts "
                                        "are not int arrays", path)
        if len(points) == 0 or len(counts) == 0:
            self.empty_meshes.append(path)
            return None
        array = np.asarray(points)                  # a view of usd-core's array, no copy
        # The rest of UsdGeom.Mesh.ValidateTopology runs over all meshes at once (`build_meshes`).
        normals = read_primvar(prim, "normals", t, authored)
        if normals is None and "normals" in authored:
            attr = UsdGeom.Mesh(prim).GetNormalsAttr()
            if attr.HasAuthoredValue():
                values = attr.Get(t)
                if values is not None:
                    normals = (values, None, UsdGeom.Mesh(prim).GetNormalsInterpolation())
        light_inputs = None
        schemas = prim.GetAppliedSchemas()
        if "primvars:skel:jointIndices" in authored or "SkelBindingAPI" in schemas:
            self.unread_features.setdefault("UsdSkel skinning (the rest pose is drawn)",
                                            []).append(path)
        if {"creaseIndices", "cornerIndices", "holeIndices"} & authored:
            self.unread_features.setdefault("subdivision creases, corners or holes",
                                            []).append(path)
        if not NOT_LIGHT_SCHEMAS.issuperset(schemas) and (
                prim.HasAPI(UsdLux.MeshLightAPI) or prim.HasAPI(UsdLux.LightAPI)):
            light_inputs = read_light_inputs(prim, self.time, self.file)

        def token(name, fallback):
            return prim.GetAttribute(name).Get(*at) if name in authored else fallback

        face_materials, subset_paths = self._face_materials(prim, path, material, len(counts))
        uv_name = self.bindings.uv_primvar(material)
        if face_materials is not None:
            others = sorted({self.bindings.uv_primvar(m)
                             for m in np.unique(face_materials).tolist()} - {uv_name})
            if others:
                self.warnings.append(f"{path}: GeomSubset materials' textures read "
                                     f"{', '.join('primvars:' + o for o in others)}; every face "
                                     f"uses primvars:{uv_name}, which the mesh's material reads")
        return _RawMesh(
            path, array, np.asarray(counts), np.asarray(fvi), material,
            left_handed=token("orientation", "rightHanded") == UsdGeom.Tokens.leftHanded,
            double_sided=bool(token("doubleSided", False)),
            smooth=token("subdivisionScheme", "catmullClark") != UsdGeom.Tokens.none,
            normals=normals, uv=read_primvar(prim, uv_name, t, authored), uv_name=uv_name,
            uv1=read_primvar(prim, self.lightmap_uv_primvar, t, authored),
            light_inputs=light_inputs,
            face_materials=face_materials, subset_paths=subset_paths)

    def _face_materials(self, prim, path: str, material: int, face_count: int):
        """Per-face materials of a mesh from its ``UsdGeom.Subset`` children of family
        ``materialBind`` (elementType face), each resolved with ``ComputeBoundMaterial`` (a
        subset without its own binding inherits the mesh's). Returns ((F,) int32 material per
        face, {material: subset path}), or (None, None) when every face has ``material``.
        Faces in no subset keep the mesh's material; a subset index outside the mesh is refused.
        """
        if not prim.GetChildrenNames():
            return None, None
        subsets = UsdGeom.Subset.GetGeomSubsets(UsdGeom.Imageable(prim), UsdGeom.Tokens.face,
                                                UsdShade.Tokens.materialBind)
        if not subsets:
            return None, None
        faces = np.full(face_count, material, np.int32)
        names: dict[int, str] = {}
        for subset in subsets:
            sub_path = str(subset.GetPath())
            indices = subset.GetIndicesAttr().Get(self.time)
            if indices is None or len(indices) == 0:
                continue
            indices = np.asarray(indices, np.int64)
            outside = indices[(indices < 0) | (indices >= face_count)]
            if len(outside):
                raise StageError(self.file, f"GeomSubset face index {int(outside[0])} is outside "
                                            f"the mesh's {face_count} faces", sub_path)
            bound, _ = UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()
            index = self.bindings.bound_material(subset.GetPrim(), bound) if bound else material
            faces[indices] = index
            names.setdefault(index, sub_path)
        if np.all(faces == material):
            return None, None
        return faces, names

    def build_meshes(self, meshes: list) -> None:
        """Turn every `_RawMesh` of ``meshes`` (in place) into `Mesh` fields: all meshes
        concatenated, one numpy pass.

        A mesh whose triangles all have zero area becomes None (skipped). The `Mesh` records are
        made by the loader's `finish_instances`, once the transforms are known.
        """
        slots = [i for i, m in enumerate(meshes) if isinstance(m, _RawMesh)]
        if not slots:
            return
        raws = [meshes[i] for i in slots]
        r_count = len(raws)
        n_points = np.array([len(r.points) for r in raws], np.int64)
        n_faces = np.array([len(r.counts) for r in raws], np.int64)
        n_fv = np.array([len(r.indices) for r in raws], np.int64)
        pt_off, face_off, fv_off = (np.concatenate([[0], np.cumsum(n)]) for n in
                                    (n_points, n_faces, n_fv))
        points = np.concatenate([r.points for r in raws], dtype=np.float64)
        counts = np.concatenate([r.counts for r in raws], dtype=np.int64)
        if counts.min() < 3:
            bad = int(np.searchsorted(face_off, np.argmax(counts < 3), side="right")) - 1
            raise StageError(self.file, "invalid topology: a face has fewer than 3 vertices",
                             raws[bad].path)
        fv_local = np.concatenate([r.indices for r in raws], dtype=np.int32)
        self._check_topology(raws, counts, fv_local, face_off, fv_off, n_fv, n_points)
        if not np.isfinite(points).all():
            finite = np.isfinite(points).all(axis=1)
            bad = int(np.searchsorted(pt_off, np.argmin(finite), side="right")) - 1
            raise StageError(self.file, "points contain NaN or Inf", raws[bad].path)
        fv_points = fv_local + np.repeat(pt_off[:-1], n_fv)
        face_mesh = np.repeat(np.arange(r_count), n_faces)

        tri_fv, tri_face = fan_triangulate(counts)          # global face-vertex / face ids
        tri_mesh = face_mesh[tri_face]
        left_handed = np.array([r.left_handed for r in raws])
        if left_handed.any():
            left = left_handed[tri_mesh]
            tri_fv[left] = tri_fv[left][:, [0, 2, 1]]
        corner_points = np.take(fv_points, tri_fv.ravel())

        # Zero-area triangles carry no surface: drop them (and count them) before anything else.
        cross, area2, keep = cull_zero_area(points, corner_points)
        if not keep.all():
            self.zero_area += int((~keep).sum())
            tri_fv, tri_face, tri_mesh = tri_fv[keep], tri_face[keep], tri_mesh[keep]
            cross, area2 = cross[:, keep], area2[keep]
            corner_points = np.take(fv_points, tri_fv.ravel())
        tri_start = np.concatenate([[0], np.cumsum(np.bincount(tri_mesh, minlength=r_count))])

        # Computed normals: flat (the triangle's) or smooth (polygon vector areas per point).
        # Flat ones are unit already (area2 > 0 after the cull); only smooth and authored
        # corners need normalising, with the face normal as the fallback for degenerate ones.
        unit = cross / area2                                          # (3, T)
        face_normals = np.ascontiguousarray(unit.T, dtype=np.float32)  # (T, 3)
        smooth = np.array([r.smooth and r.normals is None for r in raws])
        per_corner = smooth | np.array([r.normals is not None for r in raws])
        # Corner normals only where some mesh needs them (smooth or authored); flat-shaded
        # meshes keep their face normals.
        normals = repeat_per_corner(face_normals) if per_corner.any() else None
        unit_face = np.ascontiguousarray(unit.T) if per_corner.any() else None  # (T, 3) f64
        if smooth.any():
            fv_face = np.repeat(np.arange(len(counts)), counts)
            face_n = np.stack([np.bincount(tri_face, weights=cross[c], minlength=len(counts))
                               for c in range(3)], axis=1)
            point_n = np.stack([np.bincount(fv_points, weights=face_n[fv_face, c],
                                            minlength=len(points)) for c in range(3)], axis=1)
            corner_smooth = np.repeat(smooth[tri_mesh], 3)
            smooth_n, bad = normalise(point_n[corner_points[corner_smooth]],
                                       np.repeat(unit_face, 3, axis=0)[corner_smooth])
            normals[corner_smooth] = smooth_n
            self.bad_normals += bad
            self.subdivided += int(smooth.sum())
        uvs: dict[int, tuple] = {}
        for r, raw in enumerate(raws):
            if raw.normals is None and raw.uv is None and raw.uv1 is None:
                continue
            tris = slice(tri_start[r], tri_start[r + 1])
            local_fv = tri_fv[tris].ravel() - fv_off[r]
            topo = Topology(int(n_points[r]), int(n_faces[r]), int(n_fv[r]), local_fv,
                             tri_face[tris] - face_off[r], raw.indices[local_fv])
            if raw.normals is not None:
                authored, bad = normalise(
                    expand_primvar(*raw.normals, topo, 3, self.file, raw.path, "normals"),
                    np.repeat(unit_face[tris], 3, axis=0))
                normals[3 * tris.start:3 * tris.stop] = authored
                self.bad_normals += bad
            uvs[r] = (self._uv(raw.uv, topo, raw.uv_name, raw.path),
                      self._uv(raw.uv1, topo, self.lightmap_uv_primvar, raw.path))
        used = np.zeros(len(points), bool)
        used[corner_points] = True
        point_mesh = np.repeat(np.arange(r_count), n_points)
        all_used = np.bincount(point_mesh[~used], minlength=r_count) == 0
        # Each mesh's own bounds over its used points (for `world_bounds`), all at once.
        low, high = (points, points) if all_used.all() else (
            np.where(used[:, None], points, np.inf), np.where(used[:, None], points, -np.inf))
        local_bounds = np.stack([np.minimum.reduceat(low, pt_off[:-1]),
                                 np.maximum.reduceat(high, pt_off[:-1])])
        # Per-mesh ids, converted once for all meshes (local to each mesh's own arrays).
        point_ids = np.take(fv_local, tri_fv.ravel())
        face_ids = (tri_face - face_off[:-1][tri_mesh]).astype(np.int32)

        starts, point_starts = tri_start.tolist(), pt_off.tolist()
        for r, (slot, raw) in enumerate(zip(slots, raws)):
            lo, hi = starts[r], starts[r + 1]
            if lo == hi:
                self.warnings.append(f"{raw.path}: every triangle has zero area; mesh skipped")
                meshes[slot] = None
                continue
            corners = slice(3 * lo, 3 * hi)
            light_radiance = None
            if raw.light_inputs is not None:
                area = float(area2[lo:hi].sum() / 2)
                light_radiance = radiometric("rect", raw.light_inputs, area=area)["radiance"]
            uv, uv1 = uvs.get(r, (None, None))
            own = points[point_starts[r]:point_starts[r + 1]]
            record = dict(
                path=raw.path, points=own,
                corner_normals=normals[corners] if per_corner[r] else None,
                face_normals=None if per_corner[r] else face_normals[lo:hi],
                point_ids=point_ids[corners], face_ids=face_ids[lo:hi],
                material=raw.material, uv=uv, uv1=uv1, double_sided=raw.double_sided,
                light_radiance=light_radiance,
                used_points=own if all_used[r] else own[used[point_starts[r]:point_starts[r + 1]]],
                local_bounds=local_bounds[:, r])
            meshes[slot] = record if raw.face_materials is None else \
                split_by_material(record, raw.face_materials, raw.subset_paths)

    def _check_topology(self, raws, counts, fv_local, face_off, fv_off, n_fv, n_points):
        """What `UsdGeom.Mesh.ValidateTopology` checks, in its words, for every mesh at once:
        the vertex counts sum to the number of face-vertex indices, and every index names a
        point (counts below 3 are refused before). The first mesh that fails is named."""
        sums = np.add.reduceat(counts, face_off[:-1])
        wrong = np.flatnonzero(sums != n_fv)
        if len(wrong):
            r = int(wrong[0])
            raise StageError(self.file, f"invalid topology: Sum of faceVertexCounts "
                                        f"[{int(sums[r])}] != size of faceVertexIndices "
                                        f"[{int(n_fv[r])}].", raws[r].path)
        low = np.minimum.reduceat(fv_local, fv_off[:-1])
        high = np.maximum.reduceat(fv_local, fv_off[:-1])
        outside = np.flatnonzero((low < 0) | (high >= n_points))
        if len(outside):
            r = int(outside[0])
            index = int(low[r]) if low[r] < 0 else int(high[r])
            raise StageError(self.file, f"invalid topology: Out of range face vertex index "
                                        f"{index}: Vertex must be in the range "
                                        f"[0,{int(n_points[r])}).", raws[r].path)

    def _uv(self, pv, topo: Topology, name: str, path: str):
        if pv is None:
            return None
        uv = expand_primvar(*pv, topo, 2, self.file, path, f"primvars:{name}")
        if not np.all(np.isfinite(uv)):
            raise StageError(self.file, f"primvars:{name} contains NaN or Inf", path)
        return uv.astype(np.float32)

    def gprim_mesh(self, prim, material: int) -> Mesh | None:
        """A gprim (Cube, Sphere, ...) tessellated into a `Mesh` in its own space, without
        instances yet; None when every triangle has zero area."""
        positions, normals = tessellate_gprim(prim, self.time, self.file)
        cross, area2, keep = cull_zero_area(positions)
        if not keep.all():                 # a gprim too thin for its tessellation
            self.zero_area += int((~keep).sum())
            positions = positions.reshape(-1, 3, 3)[keep].reshape(-1, 3)
            normals = normals.reshape(-1, 3, 3)[keep].reshape(-1, 3)
            cross, area2 = cross[:, keep], area2[keep]
        if not len(positions):
            self.warnings.append(f"{prim.GetPath()}: every triangle has zero area; gprim skipped")
            return None
        face = np.repeat((cross / area2).T, 3, axis=0)
        normals, bad = normalise(normals, face)
        self.bad_normals += bad
        t = len(positions) // 3
        return Mesh(path=str(prim.GetPath()), points=positions,
                    corner_normals=normals.astype(np.float32),
                    point_ids=np.arange(3 * t, dtype=np.int32),
                    face_ids=np.arange(t, dtype=np.int32), material=material,
                    transforms=np.zeros((0, 4, 4)), instance_paths=(),
                    double_sided=bool(UsdGeom.Gprim(prim).GetDoubleSidedAttr().Get(self.time)))
