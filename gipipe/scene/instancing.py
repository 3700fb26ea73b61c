"""Instancing: instanceable prims (a prototype read once, one transform per instance proxy) and
PointInstancers, and the loader's mesh table they share with plain meshes; `finish_instances`
attaches every instance's transform to its mesh."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdLux, Vt

from gipipe.errors import StageError
from gipipe.scene.geometry import GPRIM_TYPES, check_transforms, gf_matrix, world_matrix
from gipipe.scene.model import Mesh

MATERIAL_BINDING = "material:binding"   # prefix of direct and collection binding properties


@dataclass
class _PrototypePlan:
    """The meshes of an instance prototype, read once and reused for every instance of it.

    relative_paths: each visible mesh's path below the prototype root ("/Part0"), in traversal
    order; sources: the prototype meshes' paths (the key instances share geometry by);
    materials: per mesh (material index, displayColor varied), filled at the first instance;
    relatives: per mesh its transform relative to the instance prim (Gf.Matrix4d, the same for
    every instance, since proxies read the prototype's opinions), filled at the first instance;
    None when a mesh resets the transform stack (each proxy then asks the XformCache).
    """

    relative_paths: list[str]
    sources: list[str]
    binding_start: int = -1     # where the first instance's proxies sit in the binding batch
    materials: list | None = None
    relatives: list | None = None


class Instancing:
    """The loader's base class: its mesh table and the reading of instances into it.

    The table: ``meshes`` (a `Mesh`, a `_RawMesh` until `MeshReader.build_meshes`, or None when
    skipped), ``shared`` (the geometry key each mesh was read for) and ``pending_instances``
    (each mesh's instance transforms until `finish_instances`). `add_instance` adds one
    instance of a geometry, reading it the first time; `read_instance`,
    `read_instance_meshes` and `read_point_instancer` read instanceable prims and
    PointInstancers.

    The subclass (`gipipe.scene.loader`'s traversal) provides the stage and what it reads at
    (``stage``, ``file``, ``time``, ``warnings``, ``xform_cache``), its readers (``bindings``:
    `MaterialBindings`, ``mesh_reader``: `MeshReader`) and its traversal: ``visit``, ``kind``,
    ``hidden``, the ``work`` queue and the ``binding_prims`` batch.
    """

    def __init__(self):
        self.meshes: list = []                 # Mesh, or _RawMesh until build_meshes
        self.shared: dict[tuple, int] = {}     # (prototype mesh path, material) -> mesh index
        # mesh index -> ([world matrix, ...], [instance path, ...]); a world matrix is a
        # Gf.Matrix4d (converted in one batch by `finish_instances`) or a numpy (4, 4).
        self.pending_instances: dict[int, tuple[list, list]] = {}
        self._plans: dict = {}                 # prototype path -> _PrototypePlan or None
        self._bindings_above: dict = {}        # prim path -> it or an ancestor binds a material

    def read_instance(self, prim, names):
        """An instanceable prim: its proxies, the same as traversing them one by one.

        Fast path: a prototype of plain meshes (no lights, cameras, gprims, instancers or
        nested instances) under an instance with no material binding on it or above it. Then
        everything but the world transform is the same for every instance (proxies read the
        prototype's opinions, and a binding can only come from the prim or its ancestors), so
        the prototype is listed once and each instance costs one transform per mesh. Anything
        else takes the general path: the proxies are traversed like ordinary prims.
        """
        plan = self._prototype_plan(prim.GetPrototype())
        path = str(prim.GetPath())
        if plan is None or self._binding_above(prim, names):
            proxies = iter(Usd.PrimRange(prim, Usd.TraverseInstanceProxies(
                Usd.PrimDefaultPredicate)))
            next(proxies)                       # the instance prim itself: visited already
            for proxy in proxies:
                self.visit(proxy, proxies, proxy=True)
            return
        if plan.materials is None and plan.binding_start < 0:
            plan.binding_start = len(self.binding_prims)    # bound through this instance
            self.binding_prims.extend(self.stage.GetPrimAtPath(path + relative)
                                       for relative in plan.relative_paths)
        self.work.append(("instance", prim, plan))

    def _prototype_plan(self, prototype) -> _PrototypePlan | None:
        """The visible meshes of a prototype, or None when it needs the general path."""
        key = prototype.GetPath()
        if key in self._plans:
            return self._plans[key]
        root = str(key)
        relative, sources = [], []
        it = iter(Usd.PrimRange(prototype))
        next(it)                                # the root stands for the instance prim
        plan = _PrototypePlan(relative, sources)
        for prim in it:
            kind, imageable = self.kind(prim)
            if imageable and self.hidden(prim, prim.GetAuthoredPropertyNames()):
                it.PruneChildren()
                continue
            if prim.IsInstance() or kind not in ("mesh", "other") or (
                    kind == "other" and prim.HasAPI(UsdLux.LightAPI)):
                plan = None
                break
            if kind == "mesh":
                source = str(prim.GetPath())
                sources.append(source)
                relative.append(source[len(root):])
        self._plans[key] = plan
        return plan

    def _binding_above(self, prim, names) -> bool:
        """Whether the prim or one of its ancestors authors a material binding property."""
        if any(name.startswith(MATERIAL_BINDING) for name in names):
            return True
        parent = prim.GetPath().GetParentPath()
        chain = []
        found = False
        while parent != Sdf.Path.absoluteRootPath:
            known = self._bindings_above.get(parent)
            if known is not None:
                found = known
                break
            chain.append(parent)
            ancestor = self.stage.GetPrimAtPath(parent)
            if any(name.startswith(MATERIAL_BINDING)
                   for name in ancestor.GetAuthoredPropertyNames()):
                found = True
                break
            parent = parent.GetParentPath()
        for path in chain:                      # cache the answer for every prim walked
            self._bindings_above[path] = found
        return found

    def read_instance_meshes(self, prim, plan: _PrototypePlan, bound):
        """One fast-path instance (see `read_instance`): each prototype mesh's proxy.

        The first instance of a prototype resolves the meshes' materials and their transforms
        relative to the instance; every later one costs one world transform (the instance's)
        and a matrix product per mesh, without looking its proxies up.
        """
        path = str(prim.GetPath())
        first = plan.materials is None          # resolve the materials through this one
        if first:
            plan.materials, relatives = [], []
            for j, relative in enumerate(plan.relative_paths):
                proxy = self.stage.GetPrimAtPath(path + relative)
                # in traversal order, like one proxy at a time (same warning order)
                plan.materials.append(self.bindings.material_of(proxy,
                                                                bound[plan.binding_start + j]))
                matrix, resets = self.xform_cache.ComputeRelativeTransform(proxy, prim)
                relatives.append(None if resets else matrix)
            plan.relatives = None if None in relatives else relatives
        instance_world = self.xform_cache.GetLocalToWorldTransform(prim)
        for j, (relative, source) in enumerate(zip(plan.relative_paths, plan.sources)):
            proxy_path = path + relative
            material, varying = plan.materials[j]
            if varying:
                self.warnings.append(f"{proxy_path}: varying displayColor averaged")
            if plan.relatives is not None:      # Gf row vectors: local * parent's world
                world = plan.relatives[j] * instance_world
            else:
                world = self.xform_cache.GetLocalToWorldTransform(
                    self.stage.GetPrimAtPath(proxy_path))
            index = self.shared.get((source, material))
            if index is not None:               # `add_instance`, inlined for the common case
                worlds, paths = self.pending_instances[index]
                worlds.append(world)
                paths.append(proxy_path)
                continue
            self.add_instance((source, material), proxy_path, world,
                              lambda: self.mesh_reader.read_mesh(
                                  self.stage.GetPrimAtPath(proxy_path), material, proxy_path))

    def add_instance(self, key, path: str, world, make):
        """Add one instance of the geometry ``key``, reading it with ``make()`` the first time.

        world: Gf.Matrix4d (checked and converted with all others in `finish_instances`).
        """
        index = self.shared.get(key)
        if index is not None:
            worlds, paths = self.pending_instances[index]
            worlds.append(world)
            paths.append(path)
            return
        geometry = make()
        if geometry is None:
            return
        self.shared[key] = len(self.meshes)
        self.pending_instances[len(self.meshes)] = ([world], [path])
        self.meshes.append(geometry)

    def read_point_instancer(self, prim):
        """Each prototype's meshes, instanced by the instancer's per-instance transforms."""

        path = str(prim.GetPath())
        instancer = UsdGeom.PointInstancer(prim)
        targets = instancer.GetPrototypesRel().GetTargets()
        proto_indices = instancer.GetProtoIndicesAttr().Get(self.time)
        if not targets or proto_indices is None or len(proto_indices) == 0:
            self.warnings.append(f"{path}: PointInstancer without prototypes or instances skipped")
            return
        proto_indices = np.asarray(proto_indices, dtype=np.int64)
        if proto_indices.min() < 0 or proto_indices.max() >= len(targets):
            raise StageError(self.file, "protoIndices refer to a prototype that does not exist", path)
        # usd-core does not check these lengths (a short orientations array is read past its
        # end), so gipipe does: each authored per-instance array needs one value per instance.
        for attr in (instancer.GetPositionsAttr(), instancer.GetOrientationsAttr(),
                     instancer.GetOrientationsfAttr(), instancer.GetScalesAttr(),
                     instancer.GetVelocitiesAttr(), instancer.GetAngularVelocitiesAttr()):
            values = attr.Get(self.time) if attr.HasAuthoredValue() else None
            if values is not None and len(values) != len(proto_indices):
                raise StageError(self.file, f"{attr.GetName()} has {len(values)} values for "
                                            f"{len(proto_indices)} instances", path)
        xforms = instancer.ComputeInstanceTransformsAtTime(self.time, self.time)
        if xforms is None or len(xforms) != len(proto_indices):
            raise StageError(self.file, "instance transforms could not be computed (positions, "
                                        "orientations or scales of the wrong length)", path)
        inst = np.array(xforms, dtype=np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
        instancer_world = world_matrix(self.xform_cache, prim, self.file)
        predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
        for p_index, target in enumerate(targets):
            proto = self.stage.GetPrimAtPath(target)
            if not proto:
                raise StageError(self.file, f"prototype {target} does not exist", path)
            chosen = inst[proto_indices == p_index]
            if len(chosen) == 0:
                continue
            # The instance transforms include the prototype root's own transform
            # (ComputeInstanceTransformsAtTime's default, IncludeProtoXform), so each mesh is
            # placed relative to the root itself, not to the root's parent.
            for child in Usd.PrimRange(proto, predicate):
                is_mesh = child.IsA(UsdGeom.Mesh)
                if not (is_mesh or child.GetTypeName() in GPRIM_TYPES):
                    continue
                own = gf_matrix(self.xform_cache.ComputeRelativeTransform(child, proto)[0])
                material = self.bindings.bound_material(child)
                mesh = (self.mesh_reader.read_mesh(child, material) if is_mesh
                        else self.mesh_reader.gprim_mesh(child, material))
                if mesh is None:
                    continue
                index = len(self.meshes)
                self.meshes.append(mesh)
                worlds = instancer_world @ chosen @ own
                self.pending_instances[index] = (
                    list(worlds), [f"{path}[{i}]{child.GetPath()}" for i in range(len(worlds))])

    def finish_instances(self):
        """Attach the instance transforms (converted and checked in one batch), making the
        `Mesh` records and dropping skipped meshes."""
        live = [i for i, m in enumerate(self.meshes) if m is not None]
        worlds = [w for i in live for w in self.pending_instances[i][0]]
        paths = [p for i in live for p in self.pending_instances[i][1]]
        stacked = np.empty((len(worlds), 4, 4))
        gf = [j for j, w in enumerate(worlds) if not isinstance(w, np.ndarray)]
        if gf:   # Gf.Matrix4d (row vectors) -> column vectors, all at once
            rows = np.asarray(Vt.Matrix4dArray([worlds[j] for j in gf]), dtype=np.float64)
            stacked[gf] = rows.transpose(0, 2, 1)
        if len(gf) < len(worlds):
            numeric = [j for j, w in enumerate(worlds) if isinstance(w, np.ndarray)]
            stacked[numeric] = np.stack([worlds[j] for j in numeric])
        if len(worlds):
            check_transforms(stacked, paths, self.file)
        kept, remap, offset = [], {}, 0
        for index in live:
            m = self.meshes[index]
            count = len(self.pending_instances[index][0])
            transforms = stacked[offset:offset + count]
            instance_paths = tuple(paths[offset:offset + count])
            offset += count
            remap[index] = len(kept)
            if isinstance(m, Mesh):              # a tessellated gprim
                kept.append(dataclasses.replace(m, transforms=transforms,
                                                instance_paths=instance_paths))
            else:                                # a mesh, or its pieces of one material each
                kept += [Mesh(transforms=transforms, instance_paths=instance_paths, **piece)
                         for piece in (m if isinstance(m, list) else [m])]
        self.meshes = kept
        self.shared = {key: remap[i] for key, i in self.shared.items() if i in remap}
