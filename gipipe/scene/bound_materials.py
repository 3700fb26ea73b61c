"""Material bindings: the bound UsdPreviewSurface of a prim (read once per material), its
displayColor fallback, and materials whose inputs a UsdPrimvarReader feeds per mesh."""
from __future__ import annotations

import numpy as np
from pxr import UsdGeom, UsdShade

from gipipe.scene.materials import apply_primvar_inputs, read_preview_surface
from gipipe.scene.model import Material


class MaterialBindings:
    """The materials of one load, each read once, and the index a prim's binding resolves to.

    The loader owns one; its mesh and instancing readers ask it for material indices
    (`bound_material`, `material_of`) and for the UV primvar a material's textures read
    (`uv_primvar`). ``materials`` grows as bindings are resolved and becomes `Scene.materials`.
    """

    def __init__(self, time, file, warnings: list[str]):
        self.time, self.file, self.warnings = time, file, warnings
        self.materials: list[Material] = []
        self._index: dict[str, int] = {}       # material path, or its variant's key -> index
        self._uv_names: dict[int, str] = {}    # material index -> primvar its textures read

    def bound_material(self, prim, material=None) -> int:
        """Index into ``materials`` of the prim's bound material (``material`` when the caller
        already computed the binding), else of its displayColor fallback."""
        index, varying = self.material_of(prim, material)
        if varying:
            self.warnings.append(f"{prim.GetPath()}: varying displayColor averaged")
        return index

    def material_of(self, prim, material=None) -> tuple[int, bool]:
        """(`bound_material`'s index, whether a varying displayColor was averaged)."""

        if material is None:
            material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        if material:
            key = str(material.GetPath())
            if key not in self._index:
                self._index[key] = len(self.materials)
                self.materials.append(self._read_material(material))
            index = self._index[key]
            if self.materials[index].primvar_inputs:
                index = self._with_primvars(prim, index)
            return index, False
        # No material: primvars:displayColor (constant, or averaged) as the diffuse colour.
        color, varying = np.full(3, 0.5), False
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
        if pv and pv.HasAuthoredValue():
            values = pv.ComputeFlattened(self.time)
            try:
                data = np.asarray(values, dtype=np.float64).reshape(-1, 3)
            except (TypeError, ValueError):
                data = np.zeros((0, 3))
            if len(data) and np.all(np.isfinite(data)):
                color = data.mean(axis=0)
                varying = bool(len(data) > 1 and np.ptp(data, axis=0).max() > 1e-6)
        key = "displayColor:" + ",".join(f"{c:.6g}" for c in color)
        if key not in self._index:
            self._index[key] = len(self.materials)
            self.materials.append(Material(path=key, diffuse=np.clip(color, 0, None)))
        return self._index[key], varying

    def _with_primvars(self, prim, index: int) -> int:
        """Index of the material ``index`` with its UsdPrimvarReader inputs read on ``prim``
        (constant, or averaged with a warning when it varies; inherited from an ancestor as
        constant primvars are). Meshes with equal values share one material."""
        base = self.materials[index]
        api = UsdGeom.PrimvarsAPI(prim)
        values = {}
        for input_name, primvar in base.primvar_inputs:
            pv = api.FindPrimvarWithInheritance(primvar) if primvar else None
            if not pv or not pv.HasAuthoredValue():
                continue
            try:
                data = np.asarray(pv.ComputeFlattened(self.time), dtype=np.float64)
            except (TypeError, ValueError):
                data = np.zeros(0)
            width = 3 if input_name in ("diffuseColor", "emissiveColor") else 1
            if data.size == 0 or data.size % width or not np.all(np.isfinite(data)):
                self.warnings.append(f"{prim.GetPath()}: primvars:{primvar} is not a finite "
                                     f"{'colour' if width == 3 else 'float'}; {input_name} "
                                     "takes the reader's fallback")
                continue
            data = data.reshape(-1, width)
            if len(data) > 1 and np.ptp(data, axis=0).max() > 1e-6:
                self.warnings.append(f"{prim.GetPath()}: varying primvars:{primvar} averaged "
                                     f"for {input_name} of {base.path}")
            values[input_name] = data.mean(axis=0)
        key = base.path + "|" + ";".join(f"{k}=" + ",".join(f"{x:.6g}" for x in np.ravel(v))
                                         for k, v in sorted(values.items()))
        if key not in self._index:
            self._index[key] = len(self.materials)
            self.materials.append(apply_primvar_inputs(base, values))
        return self._index[key]

    def uv_primvar(self, material: int) -> str:
        """The primvar the textures of material ``material`` read their coordinates from: the
        ``varname`` of the UsdPrimvarReader_float2 feeding their ``st`` (`Texture.uv_primvar`),
        "st" for a material without textures. A mesh has one UV set (`Mesh.uv`), so when the
        textures of one material name different primvars the first of diffuse, emission,
        opacity and normal wins, with a warning."""
        known = self._uv_names.get(material)
        if known is not None:
            return known
        mat = self.materials[material]
        names = [tex.uv_primvar for tex in (mat.diffuse_texture, mat.emission_texture,
                                             mat.opacity_texture, mat.normal_texture)
                 if tex is not None]
        name = names[0] if names else "st"
        if len(set(names)) > 1:
            self.warnings.append(f"{mat.path}: textures read different primvars "
                                 f"({', '.join(sorted(set(names)))}); all read primvars:{name}")
        self._uv_names[material] = name
        return name

    def _read_material(self, material) -> Material:
        return read_preview_surface(material, self.time, self.file, self.warnings)
