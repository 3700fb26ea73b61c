"""UsdPreviewSurface -> `gipipe.scene.Material` (constants, or UsdUVTexture read with OpenImageIO).

Below the loader: it fills the scene model's records (`gipipe.scene.model`), and the loader's
parts (`gipipe.scene.bound_materials`, `.light_prims`) call it."""
from __future__ import annotations

import numpy as np

from gipipe.errors import StageError
from gipipe.scene.materialx import (STANDARD_SURFACE_INPUTS, standard_surface_value,
                                    standard_surface_values, surface_shader)
from gipipe.scene.model import Material, Texture
from gipipe.scene.textures import open_image

MAX_TEXTURE_FACTOR = 1e30   # |scale|, |bias| of a UsdUVTexture: products stay finite in float32
# Inputs whose textures are read but not sampled per pixel: the material takes the mean.
UNSAMPLED_TEXTURE_INPUTS = ("roughness", "metallic")
# UsdPreviewSurface inputs gipipe does not read, with their spec defaults: one connected, or
# authored with another value, is named in a warning.
IGNORED_INPUTS = {"occlusion": 1.0, "displacement": 0.0, "clearcoat": 0.0,
                  "clearcoatRoughness": 0.01, "specularColor": (0.0, 0.0, 0.0),
                  "useSpecularWorkflow": 0, "ior": 1.5}
PREVIEW_DEFAULTS = {"diffuseColor": (0.18, 0.18, 0.18), "emissiveColor": (0.0, 0.0, 0.0),
                    "roughness": 0.5, "metallic": 0.0, "opacity": 1.0, "opacityThreshold": 0.0}
# Texture nodes read like a UsdUVTexture (inputs:file): USD's own and MaterialX's image nodes.
TEXTURE_IDS = ("UsdUVTexture", "ND_image_color3", "ND_image_color4", "ND_image_float",
               "ND_tiledimage_color3", "ND_tiledimage_color4", "ND_tiledimage_float")


def _srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def read_texture_file(path: str, color_space: str, file, prim: str):
    """(h, w, c) float32 linear image, colour unassociated (not multiplied by alpha), alpha
    kept as the last channel; one-line `StageError` when it cannot be read."""
    import OpenImageIO as oiio

    # Colour is read unassociated: OpenImageIO premultiplies a PNG's (or TGA's) colour by its
    # alpha by default, but UsdUVTexture's rgb is the colour as stored, and alpha a separate
    # output (opacity). Formats that store premultiplied colour (EXR) are unchanged by the hint.
    buf = open_image(path, file, prim, {"oiio:UnassociatedAlpha": 1})
    spec = buf.spec()
    pixels = buf.get_pixels(oiio.FLOAT)
    if pixels is None or buf.has_error:
        raise StageError(file, f"texture {path} cannot be decoded", prim)
    image = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    is_8bit = spec.format in (oiio.UINT8, oiio.UINT16)
    if color_space == "sRGB" or (color_space in ("auto", "") and is_8bit):
        # The transfer function encodes colour only: alpha (coverage) is linear as stored.
        alpha = spec.alpha_channel if spec.alpha_channel >= 0 else (
            spec.nchannels - 1 if spec.nchannels in (2, 4) else -1)
        colour = [c for c in range(spec.nchannels) if c != alpha]
        image[..., colour] = _srgb_to_linear(image[..., colour])
    return np.nan_to_num(image, nan=0.0, posinf=0.0, neginf=0.0)


def _mean(texture) -> float:
    """A scalar texture's mean value (the connected channel, scale and bias applied)."""
    return float(np.mean(texture.mean_rgb))


def _source_shader(inp):
    """The shader (and output name) an input is connected to, or (None, None)."""
    from pxr import UsdShade

    if not inp.HasConnectedSource():
        return None, None
    sources = inp.GetConnectedSources()[0]
    if not sources:
        return None, None
    info = sources[0]
    if info.source.GetPrim().IsA(UsdShade.NodeGraph):   # MaterialX: through the graph's output
        produced = inp.GetValueProducingAttributes(shaderOutputsOnly=True)
        if not produced:
            return None, None
        output = UsdShade.Output(produced[0])
        return UsdShade.Shader(output.GetPrim()), str(output.GetBaseName())
    return UsdShade.Shader(info.source.GetPrim()), str(info.sourceName)


def _shader_id(shader) -> str:
    value = shader.GetIdAttr().Get() if shader else None
    return str(value) if value else ""


def _texture(shader, output: str, time, file, warnings):
    from pxr import UsdShade

    prim = str(shader.GetPath())
    file_input = shader.GetInput("file")
    asset = file_input.Get(time) if file_input else None
    if asset is None or not asset.path:
        warnings.append(f"{prim}: UsdUVTexture without a file; its fallback is used")
        return None
    resolved = asset.resolvedPath
    if not resolved:
        warnings.append(f"{prim}: texture {asset.path} not found; the material constant is used")
        return None
    cs = shader.GetInput("sourceColorSpace")
    color_space = str(cs.Get(time)) if cs and cs.Get(time) else "auto"
    tagged = file_input.GetAttr().GetColorSpace() if file_input.GetAttr().HasColorSpace() else ""
    if color_space not in ("auto", "raw", "sRGB", "") or (
            tagged and tagged.lower() not in ("raw", "srgb", "srgb_texture", "lin_srgb",
                                              "linear", "lin_rec709")):
        warnings.append(f"{prim}: texture colour space {tagged or color_space} is not "
                        "converted (only sRGB and raw/linear are); read as linear Rec.709")
    image = read_texture_file(resolved, color_space, file, prim)

    def vec4(name, default):
        i = shader.GetInput(name)
        v = i.Get(time) if i else None
        if v is None:
            return default
        values = tuple(float(x) for x in v)
        if not all(np.isfinite(values)) or max(abs(x) for x in values) > MAX_TEXTURE_FACTOR:
            raise StageError(file, f"UsdUVTexture {name} {values} is not finite or beyond "
                                   f"{MAX_TEXTURE_FACTOR:.0e}", prim)
        return values

    def token(name, default):
        i = shader.GetInput(name)
        v = i.Get(time) if i else None
        return str(v) if v else default

    uv_primvar = "st"
    st = shader.GetInput("st")
    if st:
        reader, _ = _source_shader(st)
        if reader and _shader_id(reader).startswith("UsdPrimvarReader"):
            var = reader.GetInput("varname")
            if var and var.Get(time):
                uv_primvar = str(var.Get(time))
    wrap = {"useMetadata": "repeat"}
    return Texture(path=resolved, image=image, scale=vec4("scale", (1, 1, 1, 1)),
                   bias=vec4("bias", (0, 0, 0, 0)),
                   wrap_s=wrap.get(token("wrapS", "repeat"), token("wrapS", "repeat")),
                   wrap_t=wrap.get(token("wrapT", "repeat"), token("wrapT", "repeat")),
                   uv_primvar=uv_primvar, output=output if output in ("r", "g", "b", "a") else "rgb")


def read_preview_surface(material, time, file, warnings: list[str]):
    """A `Material` from the UsdPreviewSurface a material's surface output reaches."""
    path = str(material.GetPath())
    shader, kind = surface_shader(material)
    if shader is None:
        warnings.append(f"{path}: no UsdPreviewSurface or MaterialX standard_surface; a grey "
                        f"diffuse material is used")
        return Material(path=path)
    values, textures, readers = {}, {}, {}
    normal_input = shader.GetInput("normal")
    normal_source, normal_output = _source_shader(normal_input) if normal_input else (None, None)
    if normal_source is not None and _shader_id(normal_source) == "UsdUVTexture":
        textures["normal"] = _texture(normal_source, normal_output, time, file, warnings)
    for name, default in IGNORED_INPUTS.items():
        inp = shader.GetInput(name)
        if not inp:
            continue
        value = inp.Get(time) if inp.GetAttr().HasAuthoredValue() else None
        if inp.HasConnectedSource() or (value is not None and not np.allclose(
                np.asarray(value, np.float64), np.asarray(default, np.float64))):
            warnings.append(f"{shader.GetPath()}: UsdPreviewSurface {name} is not read")
    for name, default in PREVIEW_DEFAULTS.items():
        if kind == "standard_surface" and name not in STANDARD_SURFACE_INPUTS:
            values[name] = default       # no standard_surface twin (opacityThreshold)
            continue
        if kind == "standard_surface":
            inp = shader.GetInput(STANDARD_SURFACE_INPUTS[name])
            default = standard_surface_value(shader, STANDARD_SURFACE_INPUTS[name], time)
        else:
            inp = shader.GetInput(name)
        value = default
        if inp:
            source, output = _source_shader(inp)
            if source is not None and _shader_id(source).startswith("UsdPrimvarReader_"):
                reader = _primvar_reader(source, name, default, time, file)
                readers[name] = reader[0]
                value = reader[1]
            elif source is not None and _shader_id(source) in TEXTURE_IDS:
                textures[name] = _texture(source, output, time, file, warnings)
                if name in UNSAMPLED_TEXTURE_INPUTS and textures[name] is not None:
                    warnings.append(f"{shader.GetPath()}: {name} texture not sampled; "
                                    f"{name} is its mean {_mean(textures[name]):.3g}")
                    value = _mean(textures[name])
                fallback = source.GetInput("fallback")
                fb = fallback.Get(time) if fallback else None
                if fb is not None:
                    value = tuple(fb)[:3] if isinstance(default, tuple) else float(tuple(fb)[0])
            elif source is None and inp.Get(time) is not None:
                value = inp.Get(time)
        values[name] = value
    if kind == "standard_surface":
        values = standard_surface_values(shader, values, time)
        textures = weighted_textures(shader, textures, time)
    diffuse = np.asarray(values["diffuseColor"], dtype=np.float64).reshape(3)
    emission = np.asarray(values["emissiveColor"], dtype=np.float64).reshape(3)
    scalars = [float(values[k]) for k in ("roughness", "metallic", "opacity", "opacityThreshold")]
    if not (np.all(np.isfinite(diffuse)) and np.all(np.isfinite(emission))
            and all(np.isfinite(scalars))):
        raise StageError(file, "UsdPreviewSurface inputs contain NaN or Inf", str(shader.GetPath()))
    return Material(path=path, diffuse=np.clip(diffuse, 0.0, None),
                    emission=np.clip(emission, 0.0, None), roughness=scalars[0],
                    metallic=scalars[1], opacity=scalars[2],
                    opacity_threshold=float(np.clip(scalars[3], 0.0, 1.0)),
                    opacity_texture=textures.get("opacity"),
                    normal_texture=textures.get("normal"),
                    diffuse_texture=textures.get("diffuseColor"),
                    emission_texture=textures.get("emissiveColor"),
                    primvar_inputs=tuple(sorted(readers.items())))


def weighted_textures(shader, textures: dict, time) -> dict:
    """standard_surface's ``base`` and ``emission`` weights applied to the textures feeding
    base_color and emission_color (their scale and bias), as `standard_surface_values` applies
    them to constant colours: diffuse = base * base_color wherever base_color comes from."""
    import dataclasses

    out = dict(textures)
    for name, weight_input in (("diffuseColor", "base"), ("emissiveColor", "emission")):
        texture = out.get(name)
        if texture is None:
            continue
        weight = float(standard_surface_value(shader, weight_input, time))
        scale = tuple(weight * v for v in texture.scale[:3]) + tuple(texture.scale[3:])
        bias = tuple(weight * v for v in texture.bias[:3]) + tuple(texture.bias[3:])
        out[name] = dataclasses.replace(texture, scale=scale, bias=bias)
    return out


def _primvar_reader(shader, input_name: str, default, time, file):
    """(primvar name, fallback value) of a UsdPrimvarReader_* feeding ``input_name``.

    The value itself is per mesh: the scene loader reads the primvar on each bound mesh
    (`apply_primvar_inputs`); the fallback (the reader's ``inputs:fallback``, else the
    UsdPreviewSurface default) is what a mesh without the primvar gets.
    """
    prim = str(shader.GetPath())
    varname = shader.GetInput("varname")
    name = str(varname.Get(time)) if varname and varname.Get(time) else ""
    fallback_input = shader.GetInput("fallback")
    fallback = fallback_input.Get(time) if fallback_input else None
    value = default
    if fallback is not None:
        flat = np.asarray(fallback, np.float64).reshape(-1)
        if not np.all(np.isfinite(flat)):
            raise StageError(file, f"{input_name}'s primvar reader fallback is not finite", prim)
        value = tuple(np.resize(flat, 3)) if isinstance(default, tuple) else float(flat[0])
    return name, value


def apply_primvar_inputs(material, values: dict):
    """``material`` with its primvar-read inputs set from one mesh's ``values`` (input name ->
    (3,) or scalar, already averaged over the mesh); inputs missing from ``values`` keep their
    fallback. Returns a new `Material` without primvar inputs."""
    import dataclasses

    changes = {}
    fields = {"diffuseColor": "diffuse", "emissiveColor": "emission", "roughness": "roughness",
              "metallic": "metallic", "opacity": "opacity"}
    for name, value in values.items():
        field = fields[name]
        if field in ("diffuse", "emission"):
            changes[field] = np.clip(np.resize(np.asarray(value, np.float64), 3), 0.0, None)
        else:
            changes[field] = float(np.asarray(value, np.float64).reshape(-1)[0])
    return dataclasses.replace(material, primvar_inputs=(), **changes)
