"""MaterialX: ``.mtlx`` documents composed into a stage, and MaterialX shading networks in USD.

usd-core's wheel has no ``.mtlx`` file-format plugin (usdMtlx), so a reference or payload to a
``.mtlx`` file is a composition error. `translate_mtlx_arcs` rewrites such arcs, before the stage
is composed, to point at an anonymous USD layer that `mtlx_layer` builds from the document with
the ``materialx`` package, in the layout usdMtlx itself produces:

    /MaterialX/Materials/<material>     Material, outputs:mtlx:surface -> its surface shader
    /MaterialX/Materials/<material>/<shader node>   Shader, info:id = the node's nodedef (ND_...)
    /MaterialX/Materials/<material>/<image node>    Shader ND_image_<type>, inputs:file (absolute)

So a ``.mtlx`` by reference and the same network authored as UsdShade read the same way
(`surface_shader`, `standard_surface_values`). What gipipe reads of a MaterialX surface: base
colour, emission, roughness, metallic, opacity (and an image node feeding base colour or
emission); node graphs beyond a single image node are named in a warning and their input's value
(or the nodedef default) is used.

standard_surface (Autodesk Standard Surface 1.0) -> gipipe's material:
    diffuse = base * base_color        emission = emission * emission_color
    roughness = specular_roughness     metallic = metalness      opacity = mean(opacity)
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from gipipe.errors import StageError

MTLX_SOURCE_KEY = "gipipe:materialxSource"     # customLayerData of a translated layer
MTLX_NOTES_KEY = "gipipe:materialxNotes"
PREVIEW_IDS = ("UsdPreviewSurface", "ND_UsdPreviewSurface_surfaceshader")
STANDARD_SURFACE_IDS = ("ND_standard_surface_surfaceshader",
                        "ND_standard_surface_surfaceshader_100")
IMAGE_CATEGORIES = ("image", "tiledimage")
# gipipe's material input -> the standard_surface input that carries it.
STANDARD_SURFACE_INPUTS = {"diffuseColor": "base_color", "emissiveColor": "emission_color",
                           "roughness": "specular_roughness", "metallic": "metalness",
                           "opacity": "opacity"}
_SDF_TYPES = {"float": "Float", "color3": "Color3f", "color4": "Color4f", "vector2": "Float2",
              "vector3": "Float3", "vector4": "Float4", "integer": "Int", "boolean": "Bool",
              "string": "String", "filename": "Asset"}


@lru_cache(maxsize=1)
def _standard_library():
    """MaterialX's standard data libraries (nodedefs and their defaults), loaded once."""
    import MaterialX as mx

    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    return lib


def nodedef_default(nodedef: str, name: str):
    """The default value of input ``name`` of MaterialX nodedef ``nodedef`` (Python floats or
    tuples), or None when the library has no such input."""
    nd = _standard_library().getNodeDef(nodedef)
    inp = nd.getActiveInput(name) if nd is not None else None
    value = inp.getValue() if inp is not None and inp.hasValueString() else None
    return _python(value)


def _python(value):
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return tuple(float(x) for x in value.asTuple())


def _read_document(mtlx: Path, referenced_from: str):
    import MaterialX as mx

    doc = mx.createDocument()
    try:
        mx.readFromXmlFile(doc, str(mtlx))
    except Exception as exc:  # MaterialX raises ExceptionParseError / ExceptionFileMissing
        raise StageError(referenced_from, f"MaterialX document {mtlx} cannot be read: "
                                          f"{' '.join(str(exc).split())[:200]}") from None
    return doc


def _nodedef_name(node) -> str:
    nd = node.getNodeDef()
    return nd.getName() if nd is not None else f"ND_{node.getCategory()}_{node.getType()}"


def mtlx_layer(mtlx: Path, referenced_from: str):
    """An anonymous Sdf.Layer in usdMtlx's layout for the document ``mtlx`` (module doc).

    Raises `StageError` naming ``referenced_from`` (the layer holding the arc) and the document
    when it does not parse. The layer's customLayerData names its source and lists what was
    not translated (`MTLX_NOTES_KEY`), for the loader's warnings.
    """
    import MaterialX as mx
    from pxr import Sdf

    doc = _read_document(mtlx, referenced_from)
    doc.importLibrary(_standard_library())
    layer = Sdf.Layer.CreateAnonymous(f"{mtlx.stem}.mtlx.usda")
    notes: list[str] = []
    root = Sdf.CreatePrimInLayer(layer, "/MaterialX")
    root.specifier, root.typeName = Sdf.SpecifierDef, "Scope"
    scope = Sdf.CreatePrimInLayer(layer, "/MaterialX/Materials")
    scope.specifier, scope.typeName = Sdf.SpecifierDef, "Scope"
    layer.defaultPrim = "MaterialX"

    def set_input(spec, inp) -> None:
        sdf_type = _SDF_TYPES.get(inp.getType())
        if sdf_type is None or not inp.hasValueString():
            return
        if inp.getType() not in ("filename", "string") and inp.getValue() is None:
            notes.append(f"{inp.getParent().getName()}.{inp.getName()}: value "
                         f"{inp.getValueString()!r} is not a {inp.getType()}; the default is "
                         f"used")
            return
        attr = Sdf.AttributeSpec(spec, f"inputs:{inp.getName()}",
                                 getattr(Sdf.ValueTypeNames, sdf_type))
        if inp.getType() == "filename":
            resolved = inp.getResolvedValueString()
            attr.default = Sdf.AssetPath(str((mtlx.parent / resolved).resolve())
                                         if resolved else "")
        else:
            attr.default = _python(inp.getValue())

    def upstream_image(inp):
        """The image node feeding ``inp`` directly or as a node graph's output, else None."""
        node = inp.getConnectedNode()
        if node is None and inp.getNodeGraphString():
            graph = doc.getNodeGraph(inp.getNodeGraphString())
            out = graph.getOutput(inp.getOutputString() or "out") if graph is not None else None
            node = out.getConnectedNode() if out is not None else None
        return node if node is not None and node.getCategory() in IMAGE_CATEGORIES else node

    for material in doc.getMaterialNodes():
        mat_path = Sdf.Path(f"/MaterialX/Materials/{material.getName()}")
        mat_spec = Sdf.CreatePrimInLayer(layer, mat_path)
        mat_spec.specifier, mat_spec.typeName = Sdf.SpecifierDef, "Material"
        shaders = mx.getShaderNodes(material, mx.SURFACE_SHADER_TYPE_STRING)
        if not shaders:
            notes.append(f"MaterialX material {material.getName()} has no surface shader")
            continue
        shader = shaders[0]
        sh_path = mat_path.AppendChild(shader.getName())
        sh_spec = Sdf.CreatePrimInLayer(layer, sh_path)
        sh_spec.specifier, sh_spec.typeName = Sdf.SpecifierDef, "Shader"
        Sdf.AttributeSpec(sh_spec, "info:id", Sdf.ValueTypeNames.Token,
                          variability=Sdf.VariabilityUniform).default = _nodedef_name(shader)
        out = Sdf.AttributeSpec(sh_spec, "outputs:surface", Sdf.ValueTypeNames.Token)
        mat_out = Sdf.AttributeSpec(mat_spec, "outputs:mtlx:surface", Sdf.ValueTypeNames.Token)
        mat_out.connectionPathList.explicitItems = [out.path]
        for inp in shader.getInputs():
            source = upstream_image(inp)
            if source is None:
                set_input(sh_spec, inp)
                continue
            if source.getCategory() not in IMAGE_CATEGORIES:
                notes.append(f"{shader.getName()}.{inp.getName()} is driven by a MaterialX "
                             f"{source.getCategory()} node (not read; its value or default is "
                             f"used)")
                set_input(sh_spec, inp)
                continue
            img_path = mat_path.AppendChild(source.getName())
            img_spec = layer.GetPrimAtPath(img_path)
            if img_spec is None:     # one image node may feed several inputs: written once
                img_spec = Sdf.CreatePrimInLayer(layer, img_path)
                img_spec.specifier, img_spec.typeName = Sdf.SpecifierDef, "Shader"
                Sdf.AttributeSpec(img_spec, "info:id", Sdf.ValueTypeNames.Token,
                                  variability=Sdf.VariabilityUniform).default = \
                    _nodedef_name(source)
                for image_input in source.getInputs():
                    set_input(img_spec, image_input)
                Sdf.AttributeSpec(img_spec, "outputs:out",
                                  getattr(Sdf.ValueTypeNames,
                                          _SDF_TYPES.get(source.getType(), "Color3f")))
            img_out = img_spec.attributes["outputs:out"]
            attr = Sdf.AttributeSpec(sh_spec, f"inputs:{inp.getName()}",
                                     getattr(Sdf.ValueTypeNames,
                                             _SDF_TYPES.get(inp.getType(), "Color3f")))
            attr.connectionPathList.explicitItems = [img_out.path]
    layer.customLayerData = {MTLX_SOURCE_KEY: str(mtlx), MTLX_NOTES_KEY: notes}
    return layer


# --------------------------------------------------------------------------------------------
# Rewriting .mtlx arcs before composition
# --------------------------------------------------------------------------------------------

_TRANSLATED: dict[tuple, object] = {}   # (mtlx path, mtime_ns, size) -> anonymous layer (kept)


def _translated(mtlx: Path, referenced_from: str):
    """The translation of ``mtlx``, made once per file version (the layers that point at it stay
    valid as long as the process holds them)."""
    try:
        st = mtlx.stat()
    except OSError:
        return None                     # missing: composition names it
    key = (str(mtlx), st.st_mtime_ns, st.st_size)
    if key not in _TRANSLATED:
        _TRANSLATED[key] = mtlx_layer(mtlx, referenced_from)
    return _TRANSLATED[key]


def is_mtlx(asset: str) -> bool:
    return asset.lower().endswith(".mtlx")


def translate_mtlx_arcs(layer) -> list[str]:
    """Point every reference and payload of ``layer`` (in any variant) that names a ``.mtlx``
    file at its translation (`mtlx_layer`). Edits the layer in memory only (gipipe never saves a
    layer). Returns the ``.mtlx`` files translated."""
    from pxr import Sdf

    done: list[str] = []

    def fix(items, make):
        changed, out = False, []
        for item in items:
            if is_mtlx(item.assetPath):
                mtlx = Path(layer.ComputeAbsolutePath(item.assetPath))
                translated = _translated(mtlx, layer.identifier)
                if translated is not None:
                    out.append(make(item, translated.identifier))
                    done.append(str(mtlx))
                    changed = True
                    continue
            out.append(item)
        return changed, out

    def visit(path):
        if not path.IsPrimPath() and not path.IsPrimVariantSelectionPath():
            return
        spec = layer.GetObjectAtPath(path)
        for key, make in (("references", lambda r, a: Sdf.Reference(
                               a, r.primPath, r.layerOffset, r.customData)),
                          ("payload", lambda p, a: Sdf.Payload(a, p.primPath, p.layerOffset))):
            if not spec.HasInfo(key):
                continue
            op = spec.GetInfo(key)
            fields = (("explicitItems",) if op.isExplicit else
                      ("prependedItems", "appendedItems", "deletedItems", "orderedItems",
                       "addedItems"))
            new_op, edited = type(op)(), False
            for name in fields:
                changed, items = fix(getattr(op, name), make)
                edited = edited or changed
                if items or name == "explicitItems":
                    setattr(new_op, name, items)
            if edited:
                spec.SetInfo(key, new_op)

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return sorted(set(done))


def translation_notes(stage) -> tuple[list[str], list[str]]:
    """(warnings, .mtlx files) of the translated MaterialX layers a composed stage uses."""
    warnings, sources = [], []
    for layer in stage.GetUsedLayers():
        data = layer.customLayerData if layer.anonymous else {}
        source = data.get(MTLX_SOURCE_KEY)
        if not source:
            continue
        sources.append(source)
        warnings.append(f"{source}: MaterialX document read by gipipe's own translation "
                        f"(usd-core has no .mtlx plugin): base colour, emission, roughness, "
                        f"metallic and opacity only")
        warnings.extend(f"{source}: {note}" for note in data.get(MTLX_NOTES_KEY, []))
    return warnings, sorted(set(sources))


# --------------------------------------------------------------------------------------------
# Reading MaterialX surfaces in a composed stage
# --------------------------------------------------------------------------------------------

def surface_shader(material):
    """(shader, kind) of a UsdShade material: kind "preview" (UsdPreviewSurface, also as the
    MaterialX node), "standard_surface", or (None, "") when neither is reached. The MaterialX
    render context is asked first (it falls back to the universal output), then the universal
    one."""
    for context in ("mtlx", ""):
        shader = material.ComputeSurfaceSource(context)[0]
        shader_id = (shader.GetIdAttr().Get() or "") if shader else ""
        if shader_id in PREVIEW_IDS:
            return shader, "preview"
        if shader_id in STANDARD_SURFACE_IDS:
            return shader, "standard_surface"
    return None, ""


def standard_surface_value(shader, name: str, time):
    """Input ``name`` of a standard_surface shader as authored, else the nodedef default."""
    inp = shader.GetInput(name)
    value = inp.Get(time) if inp else None
    if value is None:
        value = nodedef_default(STANDARD_SURFACE_IDS[0], name)
    return value


def standard_surface_values(shader, values: dict, time) -> dict:
    """gipipe material values from a standard_surface (module doc): ``values`` holds the
    inputs `STANDARD_SURFACE_INPUTS` read (authored, texture fallback or default)."""
    base = float(standard_surface_value(shader, "base", time))
    emission = float(standard_surface_value(shader, "emission", time))
    out = dict(values)
    out["diffuseColor"] = tuple(base * np.asarray(values["diffuseColor"], float).reshape(3))
    out["emissiveColor"] = tuple(emission * np.asarray(values["emissiveColor"], float).reshape(3))
    out["opacity"] = float(np.mean(np.asarray(values["opacity"], float)))
    return out
