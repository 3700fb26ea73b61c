"""USD stage -> `Scene` (the model: `gipipe.scene.model`; docs/scene-model.md).

`load_stage` opens the stage (`gipipe.scene.layers`), reads its units and settings
(`gipipe.scene.settings`), runs one `_Loader` traversal over the composed stage, then chooses the
camera (`gipipe.scene.cameras`). The traversal holds the readers it hands each prim to: a
`MeshReader` (`gipipe.scene.meshes`), the `MaterialBindings` (`gipipe.scene.bound_materials`)
and `read_light` (`gipipe.scene.light_prims`); its base class `Instancing`
(`gipipe.scene.instancing`) keeps the mesh table and reads instanceable prims and
PointInstancers into it.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
from pxr import Tf, Usd, UsdGeom, UsdLux, UsdShade

from gipipe.errors import StageError
from gipipe.scene.lights import Light, range_problem
from gipipe.scene.materialx import translation_notes
from gipipe.scene.bound_materials import MaterialBindings
from gipipe.scene.cameras import choose_camera, make_camera
from gipipe.scene.geometry import GPRIM_TYPES, MAX_COORDINATE
from gipipe.scene.instancing import Instancing
from gipipe.scene.layers import captured_stderr, open_stage, tf_message
from gipipe.scene.light_prims import read_light
from gipipe.scene.meshes import MeshReader
from gipipe.scene.model import Material, Scene
from gipipe.scene.settings import (conform_policy, effect_plan, gipipe_attributes, read_settings,
                                   render_resolution, render_settings_prim, stage_units)
from gipipe.scene.world import world_bounds
from gipipe.shot import animates_shadows


def _listed(paths: list[str], shown: int = 3) -> str:
    """The first few of many paths, for a warning that counts them."""
    more = f" (and {len(paths) - shown} more)" if len(paths) > shown else ""
    return ", ".join(paths[:shown]) + more


def _classify(prim, type_name: str) -> tuple[str, bool]:
    """(kind, is imageable) of a prim type: mesh, gprim, camera, instancer, light, unsupported
    (another gprim type) or other. Depends on the type only, so the loader caches it."""

    imageable = prim.IsA(UsdGeom.Imageable)
    if prim.IsA(UsdGeom.Camera):
        return "camera", imageable
    if prim.IsA(UsdGeom.PointInstancer):
        return "instancer", imageable
    if prim.IsA(UsdGeom.Mesh):
        return "mesh", imageable
    if type_name in GPRIM_TYPES:
        return "gprim", imageable
    if prim.IsA(UsdGeom.Gprim):
        return "unsupported", imageable
    if prim.IsA(UsdLux.BoundableLightBase) or prim.IsA(UsdLux.NonboundableLightBase):
        return "light", imageable
    return "other", imageable


class _Loader(Instancing):
    """One pass over a composed stage. Kept as a class so the per-stage caches live together.

    Per prim it only reads what usd-core returns (arrays, a few tokens), and only what is
    authored: one ``GetAuthoredPropertyNames`` call says which of visibility, purpose,
    orientation, doubleSided, subdivisionScheme and the primvars need reading at all (the rest
    keep their schema fallbacks). Material bindings are resolved in one ``ComputeBoundMaterials``
    batch (`MaterialBindings`). Instances of a prototype are read once: the prototype's meshes
    are listed once and each instance only adds its proxies' world transforms (the
    `Instancing` base class: `read_instance`). The numeric work (triangulation, zero-area
    culling, normals, primvar expansion, transform checks) runs once over all meshes
    concatenated, in `MeshReader.build_meshes` and `finish_instances`.
    """

    def __init__(self, stage, file: Path, time, warnings: list[str], lightmap_uv_primvar: str):

        super().__init__()                     # the mesh table and the prototype caches
        self.stage, self.file, self.warnings = stage, file, warnings
        self.time = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
        # Arguments for attribute.Get: none for the default time, which saves usd-core's Python
        # binding a TimeCode conversion per call (a few us per prim).
        self._at = () if time is None else (self.time,)
        self.xform_cache = UsdGeom.XformCache(self.time)
        self.bindings = MaterialBindings(self.time, file, warnings)
        self.materials: list[Material] = self.bindings.materials   # the same list, grown by it
        self.mesh_reader = MeshReader(self.time, file, warnings, self.bindings,
                                      lightmap_uv_primvar)
        self.lights: list[Light] = []
        self.cameras: list = []
        self.unsupported: dict[str, int] = {}
        self._kinds: dict[str, tuple[str, bool]] = {}   # type name -> (kind, imageable)
        # The traversal's queue, which `Instancing.read_instance` extends too:
        self.work: list[tuple] = []            # (kind, prim or path, extra) in traversal order
        self.binding_prims: list = []          # prims bound in one ComputeBoundMaterials call

    # -- traversal ---------------------------------------------------------------------------
    def run(self):

        it = iter(Usd.PrimRange(self.stage.GetPseudoRoot(), Usd.PrimDefaultPredicate))
        for prim in it:
            if prim.IsPseudoRoot():
                continue
            names = self.visit(prim, it, proxy=False)
            if names is not None and prim.IsInstance():
                self.read_instance(prim, names)
        bound = UsdShade.MaterialBindingAPI.ComputeBoundMaterials(self.binding_prims)[0] \
            if self.binding_prims else []
        for kind, prim, extra in self.work:
            if kind == "instancer":
                self.read_point_instancer(prim)
            elif kind == "instance":
                self.read_instance_meshes(prim, extra, bound)
            else:
                binding, names, proxy = extra
                material = self.bindings.bound_material(prim, bound[binding])
                if kind == "mesh":
                    self._mesh(prim, material, names, proxy)
                else:
                    self._gprim(prim, material)
        reader = self.mesh_reader
        reader.build_meshes(self.meshes)
        self.finish_instances()
        if reader.zero_area:
            self.warnings.append(f"{reader.zero_area} zero-area triangle(s) dropped")
        if reader.empty_meshes:
            self.warnings.append(f"{len(reader.empty_meshes)} empty mesh(es) skipped: "
                                 + _listed(reader.empty_meshes))
        if reader.bad_normals:
            self.warnings.append(f"{reader.bad_normals} zero-length or NaN normal(s) replaced by "
                                 "the face normal")
        for feature, paths in sorted(reader.unread_features.items()):
            self.warnings.append(f"{feature} not read on {len(paths)} mesh(es): {_listed(paths)}")
        if reader.subdivided:
            self.warnings.append(f"{reader.subdivided} subdivision-surface mesh(es) rendered as "
                                 "their control cage with smooth normals")
        for name, count in sorted(self.unsupported.items()):
            self.warnings.append(f"{count} {name} prim(s) ignored (not supported)")
        self._draw_modes()

    def _draw_modes(self) -> None:
        """One warning for the models whose ``model:drawMode`` asks a viewer to draw a stand-in
        (cards, bounds, origin) where gipipe renders their full geometry. Only model prims
        can carry it (UsdGeomModelAPI), so only the model hierarchy is walked."""
        stand_ins: dict[str, list[str]] = {}
        predicate = Usd.PrimIsModel & Usd.PrimDefaultPredicate
        for prim in Usd.PrimRange(self.stage.GetPseudoRoot(), predicate):
            attribute = prim.GetAttribute("model:drawMode")
            mode = attribute.Get() if attribute and attribute.HasAuthoredValue() else None
            if mode not in (None, "default", "inherited"):
                stand_ins.setdefault(str(mode), []).append(str(prim.GetPath()))
        for mode, paths in sorted(stand_ins.items()):
            self.warnings.append(f"model:drawMode {mode!r} not read on {len(paths)} model(s): "
                                 f"{_listed(paths)}; their full geometry is rendered")

    def kind(self, prim) -> tuple[str, bool]:
        """(kind, is imageable) of a prim (`_classify`, cached per type name)."""
        type_name = prim.GetTypeName()
        known = self._kinds.get(type_name)
        if known is None:
            known = self._kinds[type_name] = _classify(prim, type_name)
        return known

    def hidden(self, prim, names) -> bool:
        """Invisible, or purpose guide / proxy (unauthored: the fallbacks, visible / default)."""
        if "visibility" in names and \
                prim.GetAttribute("visibility").Get(*self._at) == UsdGeom.Tokens.invisible:
            return True
        return "purpose" in names and prim.GetAttribute("purpose").Get() in (
            UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy)

    def visit(self, prim, it, proxy: bool):
        """Queue or record one prim; returns its authored property names (a list, empty for a
        non-imageable prim), or None when it is hidden (its subtree is pruned from ``it``)."""

        kind, imageable = self.kind(prim)
        names = prim.GetAuthoredPropertyNames() if imageable else []
        if imageable and self.hidden(prim, names):
            it.PruneChildren()
            return None
        if kind == "mesh" or kind == "gprim":
            self.work.append((kind, prim, (len(self.binding_prims), names, proxy)))
            self.binding_prims.append(prim)
            if kind == "gprim" and prim.HasAPI(UsdLux.LightAPI):
                self._light(prim)
        elif kind == "camera":
            self.cameras.append(prim)
        elif kind == "instancer":
            self.work.append(("instancer", prim, None))
            it.PruneChildren()
        elif kind == "light":
            self._light(prim)
        elif kind == "unsupported":
            type_name = prim.GetTypeName()
            self.unsupported[type_name] = self.unsupported.get(type_name, 0) + 1
        elif prim.HasAPI(UsdLux.LightAPI):   # LightAPI applied to an untyped/other prim
            self._light(prim)
        return names

    def _mesh(self, prim, material: int, names, proxy: bool):
        """A mesh prim (instance proxies of one prototype mesh share its geometry)."""
        path = str(prim.GetPath())
        source = str(prim.GetPrimInPrototype().GetPath()) if proxy else path
        self.add_instance((source, material), path,
                          self.xform_cache.GetLocalToWorldTransform(prim),
                          lambda: self.mesh_reader.read_mesh(prim, material, path, names))

    def _gprim(self, prim, material: int):
        source = prim.GetPrimInPrototype() if prim.IsInstanceProxy() else prim
        self.add_instance(("gprim:" + str(source.GetPath()), material), str(prim.GetPath()),
                          self.xform_cache.GetLocalToWorldTransform(prim),
                          lambda: self.mesh_reader.gprim_mesh(prim, material))

    def _light(self, prim) -> None:
        light = read_light(prim, self.xform_cache, self.time, self.file, self.warnings)
        if light is not None:
            self.lights.append(light)


def _dependencies(stage) -> tuple[str, ...]:
    deps = []
    for layer in stage.GetUsedLayers():
        real = layer.realPath
        if real:
            deps.append(real)
    return tuple(sorted(set(deps)))


# What a backend can hold: world coordinates within float32's range (`MAX_COORDINATE`); light
# quantities are bounded by `gipipe.scene.lights.range_problem`.


def _check_range(values: np.ndarray, file: Path, what: str, prim: str | None = None) -> None:
    """Refuse coordinates that are not finite or do not fit in float32."""
    values = np.asarray(values, np.float64)
    if not np.all(np.isfinite(values)):
        raise StageError(file, f"{what} is not finite", prim)
    largest = float(np.abs(values).max()) if values.size else 0.0
    if largest > MAX_COORDINATE:
        raise StageError(file, f"{what} reaches {largest:.3g} stage units, beyond float32's "
                               f"{MAX_COORDINATE:.3g}", prim)


def _check_lights(lights: list[Light], file: Path) -> None:
    """Every light's position and size in range and its radiometric quantities within what
    renderers hold (`range_problem`: ``exposure = 200`` is 2^200, finite in float64, inf in
    float32)."""
    for light in lights:
        if light.type != "mesh":
            _check_range(np.concatenate([light.position, light.axis_u, light.axis_v,
                                         [light.radius]]), file,
                         "light position or size", light.path)
        problem = range_problem(light)
        if problem:
            raise StageError(file, problem, light.path)


MAX_USD_DIAGNOSTICS = 5  # usd-core messages kept as warnings (the rest are counted)


def _run_loader(loader: "_Loader", file: Path) -> None:
    """Run the traversal with usd-core's stderr diagnostics captured (they become warnings, so
    gipipe's own stderr stays one line) and its exceptions turned into one-line errors."""
    diagnostics: list[str] = []
    try:
        with captured_stderr(diagnostics):
            loader.run()
    except Tf.ErrorException as exc:
        raise StageError(file, f"usd-core error while reading: {tf_message(exc)}") from None
    for line in diagnostics[:MAX_USD_DIAGNOSTICS]:
        loader.warnings.append(f"usd-core: {line[:300]}")
    if len(diagnostics) > MAX_USD_DIAGNOSTICS:
        loader.warnings.append(f"usd-core: {len(diagnostics) - MAX_USD_DIAGNOSTICS} more "
                               "diagnostic line(s)")


def _mesh_lights(loader: _Loader) -> None:
    """Add a "mesh" `Light` for every emitting mesh: a MeshLightAPI mesh (its radiance from the
    light's inputs) or a mesh whose material emits."""
    emits = [mat.emits for mat in loader.materials]
    for index, m in enumerate(loader.meshes):
        mat = loader.materials[m.material]
        # A textured emission's radiance is the texture's mean (scale and bias applied): what
        # backends that light with a constant use, and what `gipipe info` shows; renderers that
        # sample textures read the texture itself.
        radiance = m.light_radiance if m.light_radiance is not None else (
            None if not emits[m.material] else np.clip(mat.emission_texture.mean_rgb, 0, None)
            if mat.emission_texture is not None else mat.emission)
        if radiance is not None:
            loader.lights.append(Light(m.path, "mesh", radiance=np.asarray(radiance, float),
                                       mesh_index=index))


def load_stage(path: str | os.PathLike, *, time: float | None = None, camera: str | None = None,
               resolution: tuple[int, int] | None = None, require_camera: bool = True) -> Scene:
    """Load a USD stage into a `Scene` (see the module doc and docs/scene-model.md).

    time: time code to evaluate (default: the start time code of an animated stage);
    camera: camera prim path (wins over the RenderSettings camera); resolution: (w, h)
    (wins over the RenderSettings resolution; default 512x512).
    require_camera: when False (inspection: ``gipipe info``, ``gipipe preview``), a stage with
    no camera at all loads with ``scene.camera = None`` and a warning instead of an error; an
    ambiguous or broken camera is still an error. Rendering always requires a camera.
    Raises `gipipe.errors.StageError` (one line naming the file and prim) on bad input.
    """

    file = Path(path)
    stage = open_stage(file)
    warnings, mtlx_files = translation_notes(stage)
    if time is None and stage.HasAuthoredTimeCodeRange():
        time = stage.GetStartTimeCode()
    if time is not None and not math.isfinite(time):
        raise StageError(file, f"time code {time} is not finite")

    if stage.GetRootLayer().HasDefaultPrim() and not stage.GetDefaultPrim():
        warnings.append(f"defaultPrim {stage.GetRootLayer().defaultPrim!r} does not exist (a "
                        "reference to this file without a prim path would fail)")
    meters_per_unit, up_axis = stage_units(stage, file, warnings)

    rs = render_settings_prim(stage)
    rs_path = str(rs.GetPath()) if rs is not None else None
    attributes = gipipe_attributes(rs.GetPrim()) if rs is not None else {}

    loader = _Loader(stage, file, time, warnings,
                     lightmap_uv_primvar=attributes.get("gipipe:bake:uvPrimvar", "st1"))
    try:
        _run_loader(loader, file)
        if not loader.meshes:
            raise StageError(file, "empty stage: no renderable geometry (Mesh or gprim)")
        bounds = world_bounds(loader.meshes)    # `Scene.triangles()` flattens lazily, once
    except MemoryError as exc:  # a stage too large for this machine: still one line
        raise StageError(file, f"out of memory while loading ({' '.join(str(exc).split())})") \
            from None
    _check_range(bounds, file, "world-space geometry")
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    settings = read_settings(attributes, rs_path, diagonal, file)

    _mesh_lights(loader)
    _check_lights(loader.lights, file)
    plan = effect_plan(settings, loader.lights, file)

    res = render_resolution(rs, resolution, file)
    policy = conform_policy(rs)

    if not require_camera and camera is None and not loader.cameras and not (
            rs is not None and rs.GetCameraRel().GetTargets()):
        cam = None
        warnings.append("no camera: the stage can be inspected but not rendered (add a "
                        "UsdGeom.Camera, or point a RenderSettings camera at one)")
    else:
        cam_prim = choose_camera(stage, loader.cameras, rs, camera, file)
        cam = make_camera(cam_prim, loader.time, res, policy, file, warnings)
        _check_range(cam.camera_to_world[:3, 3], file, "the camera position", cam.path)

    scene = Scene(path=file, name=file.stem, meshes=loader.meshes, materials=loader.materials,
                  lights=loader.lights, camera=cam, settings=settings, effects=plan,
                  meters_per_unit=meters_per_unit, up_axis=up_axis,
                  time=None if time is None else float(time), bounds=bounds, warnings=warnings,
                  dependencies=tuple(sorted({*_dependencies(stage), *mtlx_files})),
                  animates_shadows=time is not None and animates_shadows(stage))
    return scene
