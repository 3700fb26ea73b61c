"""Hostile input: a corpus of malformed or hostile stages, run through the real CLI.

Every case is built here, in a temporary folder, by a small Python builder listed in `CASES`
(name, what it stresses, builder, expected outcome), so the corpus is visible and reviewable.
Each case runs ``gipipe info --json STAGE`` in a subprocess with a wall-clock timeout and an
address-space cap (``RLIMIT_AS``), and must either

- exit 0 with finite output (every number in the JSON finite; when the stage has a camera, also
  ``gipipe render --backend raster --resolution 16x16``, whose EXR layers must be finite, or
  which is refused in one line like below), or
- exit 2 with exactly ONE stderr line, ``gipipe: error: ...``, naming the file;

never a traceback, a hang, a crash (signal) or an out-of-memory death. The expected outcome of
each case is asserted too, so a stage that used to be refused cannot silently start loading.
The cases run two at a time (the build machine has 2 cores); the terminal summary counts them.

The second part, "a USD file is data", watches the stage's folder and a decoy folder with
inotify while gipipe reads a stage that names files outside its folder in every way a stage
can (references, sublayers, payloads, textures, shader source assets, customData): gipipe opens
only the layers its composition resolves and the textures its materials use, and nothing a stage
contains is executed.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import json
import math
import os
import struct
import subprocess
import sys
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from conftest import stage_text

TIMEOUT_S = 60                  # per subprocess; every case takes about a second
MEMORY_CAP = 4 * 2**30          # RLIMIT_AS of each subprocess, bytes
WORKERS = 2                     # subprocesses at a time

# --------------------------------------------------------------------------------------------
# Stage text helpers
# --------------------------------------------------------------------------------------------

QUAD_POINTS = "[(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)]"
SUN = 'def DistantLight "Sun"\n{\n    float inputs:intensity = 3\n}\n'


def mesh(name="M", *, points=QUAD_POINTS, counts="[4]", indices="[0, 1, 2, 3]",
         points_decl="point3f[] points", counts_decl="int[] faceVertexCounts",
         indices_decl="int[] faceVertexIndices", extra="", material: str | None = None) -> str:
    """A quad (by default) Mesh prim, bound to ``material`` when given."""
    if material:
        head = f'def Mesh "{name}" (prepend apiSchemas = ["MaterialBindingAPI"])'
        extra += f"\n    rel material:binding = <{material}>"
    else:
        head = f'def Mesh "{name}"'
    return (f'{head}\n{{\n    {counts_decl} = {counts}\n'
            f'    {indices_decl} = {indices}\n    {points_decl} = {points}\n'
            f'    uniform token subdivisionScheme = "none"\n    {extra}\n}}\n')


def stage(body: str = "", *, quad=True, camera=True, light=True, meta=None) -> str:
    """A /World stage: ``body``, plus a quad mesh (bound to /World/Mat when ``body`` defines
    it), a DistantLight (so the raster backend has something to draw) and the conftest camera
    unless turned off."""
    bound = "/World/Mat" if 'def Material "Mat"' in body else None
    return stage_text((mesh(material=bound) if quad else "") + (SUN if light else "") + body,
                      camera=camera, meta=meta)


def write(folder: Path, name: str, content: str | bytes) -> Path:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    return path


def usdc_bytes(folder: Path, text: str) -> bytes:
    """A crate (.usdc) file's bytes for a .usda text (through usd-core)."""
    from pxr import Sdf

    src = write(folder, "_src.usda", text)
    dst = folder / "_src.usdc"
    Sdf.Layer.FindOrOpen(str(src)).Export(str(dst))
    data = dst.read_bytes()
    src.unlink()
    dst.unlink()
    return data


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header declares width x height RGBA8 and whose data is one tiny zlib block:
    an image that claims to be huge without being huge on disk."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
            + chunk(b"IEND", b""))


def textured(file_asset: str) -> str:
    """A material on the quad whose diffuseColor reads a UsdUVTexture of ``file_asset``."""
    return f"""
def Material "Mat"
{{
    token outputs:surface.connect = </World/Mat/Surface.outputs:surface>
    def Shader "Surface"
    {{
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor.connect = </World/Mat/Tex.outputs:rgb>
        token outputs:surface
    }}
    def Shader "Tex"
    {{
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @{file_asset}@
        float3 outputs:rgb
    }}
}}
"""


def nested_xforms(depth: int) -> str:
    """A .usda with ``depth`` nested Xforms and a quad at the bottom (plus light and camera)."""
    opening = "".join(f'def Xform "X{i}" {{\n' for i in range(depth))
    return stage(opening + mesh("Deep") + "}\n" * depth, quad=False)


def mesh_usdc(path: Path, counts: np.ndarray, indices: np.ndarray, points: np.ndarray) -> Path:
    """A .usdc stage with one mesh of exactly these arrays (no text round trip), a light and the
    conftest camera."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    head = write(path.parent, "_head.usda", stage("", quad=False))
    layer = Sdf.Layer.FindOrOpen(str(head))
    layer.Export(str(path))
    head.unlink()
    layer = Sdf.Layer.FindOrOpen(str(path))
    usd = Usd.Stage.Open(layer)
    m = UsdGeom.Mesh.Define(usd, "/World/Big")
    m.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
    m.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(indices.astype(np.int32)))
    m.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    m.GetSubdivisionSchemeAttr().Set("none")
    layer.Save()
    return path


def instancer(positions: str, orientations: str, proto_indices: str) -> str:
    return f"""
def PointInstancer "Scatter"
{{
    rel prototypes = [</World/Scatter/Protos/Leaf>]
    int[] protoIndices = {proto_indices}
    point3f[] positions = {positions}
    quath[] orientations = {orientations}
    def Scope "Protos"
    {{
{mesh("Leaf")}
    }}
}}
"""


def network(surface_inputs: str, extra_shaders: str = "") -> str:
    return f"""
def Material "Mat"
{{
    token outputs:surface.connect = </World/Mat/Surface.outputs:surface>
    def Shader "Surface"
    {{
        uniform token info:id = "UsdPreviewSurface"
        {surface_inputs}
        token outputs:surface
    }}
{extra_shaders}
}}
"""


def camera(attrs: str) -> str:
    return f'def Camera "Camera"\n{{\n    {attrs}\n}}\n'


def render_settings(attrs: str) -> str:
    return (f'def RenderSettings "Settings"\n{{\n    rel camera = </World/Camera>\n'
            f'    {attrs}\n}}\n')


# --------------------------------------------------------------------------------------------
# Builders that need more than one file (or bytes) -> (stage path, extra CLI arguments)
# --------------------------------------------------------------------------------------------

def build_truncated_usdc(d: Path):
    data = usdc_bytes(d, stage())
    return write(d, "truncated.usdc", data[: len(data) // 2]), []


def build_cyclic_references(d: Path):
    write(d, "b.usda", '#usda 1.0\n(\n    defaultPrim = "B"\n)\n'
                       'def Xform "B" (references = @./a.usda@) {}\n')
    return write(d, "a.usda", stage('def Xform "Loop" (references = @./b.usda@) {}\n')), []


def build_cyclic_sublayers(d: Path):
    write(d, "b.usda", '#usda 1.0\n(\n    subLayers = [@./a.usda@]\n)\n')
    meta = 'defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "Y"\n' \
           '    subLayers = [@./b.usda@]'
    return write(d, "a.usda", stage(meta=meta)), []


def build_reference_to_directory(d: Path):
    (d / "asset.usda").mkdir()
    return write(d, "stage.usda", stage('def Xform "A" (references = @./asset.usda@) {}\n')), []


def build_reference_to_fifo(d: Path):
    os.mkfifo(d / "pipe.usda")
    return write(d, "stage.usda", stage('def Xform "A" (references = @./pipe.usda@) {}\n')), []


def build_expression_reference_to_fifo(d: Path):
    os.mkfifo(d / "pipe.usda")
    meta = 'defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "Y"\n' \
           '    expressionVariables = {\n        string NAME = "pipe"\n    }'
    return write(d, "stage.usda", stage('def Xform "A" (references = @`"./${NAME}.usda"`@) {}\n',
                                        meta=meta)), []


def build_sublayer_to_dev_zero(d: Path):
    (d / "zero.usdc").symlink_to("/dev/zero")
    meta = 'defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "Y"\n' \
           '    subLayers = [@./zero.usdc@]'
    return write(d, "stage.usda", stage(meta=meta)), []


def build_stage_is_fifo(d: Path):
    path = d / "pipe.usda"
    os.mkfifo(path)
    return path, []


def build_sparse_10gb(d: Path):
    path = d / "sparse.usdc"
    with open(path, "wb") as f:
        f.truncate(10 * 2**30)           # sparse: no disk space used
    return path, []


def build_texture_directory(d: Path):
    (d / "tex.png").mkdir()
    return write(d, "stage.usda", stage(textured("./tex.png"))), []


def build_texture_fifo(d: Path):
    os.mkfifo(d / "tex.png")
    return write(d, "stage.usda", stage(textured("./tex.png"))), []


def build_texture_not_image(d: Path):
    write(d, "tex.png", "this is not a PNG\n" * 10)
    return write(d, "stage.usda", stage(textured("./tex.png"))), []


def build_texture_huge(d: Path):
    write(d, "tex.png", png_header_only(60000, 60000))
    return write(d, "stage.usda", stage(textured("./tex.png"))), []


def build_texture_outside(d: Path):
    return write(d, "stage.usda", stage(textured("/etc/passwd"))), []


def build_mesh_1e7_faces_3_indices(d: Path):
    counts = np.full(10**7, 3)
    return mesh_usdc(d / "big.usdc", counts, np.arange(3), np.eye(3)), []


def build_mesh_1e7_faces_out_of_range(d: Path):
    counts = np.full(10**7, 3)
    indices = np.arange(3 * 10**7) % 10**7
    return mesh_usdc(d / "big.usdc", counts, indices, np.eye(3)), []


def build_triangles_4e6(d: Path):
    count = 4 * 10**6
    return mesh_usdc(d / "big.usdc", np.full(count, 3), np.tile(np.arange(3), count),
                     np.eye(3)), []


def build_empty_meshes_1e5(d: Path):
    body = "".join(f'def Mesh "E{i}" {{}}\n' for i in range(10**5))
    return write(d, "empty_meshes.usda", stage(body)), []


def build_odd_file_name(d: Path):
    return write(d, "stäge ☃ 'q' $(x) ;.usda", stage()), []


def build_newline_in_file_name(d: Path):
    return write(d, "bad\nname.usda", "#usda 1.0\ndef Mesh {\n"), []


def flags(*args: str, body: str = "", **kw):
    """A builder of a good stage (plus ``body``) run with extra CLI flags."""
    def build(d: Path):
        return write(d, "stage.usda", stage(body, **kw)), list(args)
    return build


def text(content: str | Callable[[], str], name: str = "stage.usda"):
    def build(d: Path):
        return write(d, name, content() if callable(content) else content), []
    return build


def raw(content: bytes, name: str):
    def build(d: Path):
        return write(d, name, content), []
    return build


# --------------------------------------------------------------------------------------------
# The corpus
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Case:
    name: str
    stresses: str
    build: Callable[[Path], tuple[Path, list[str]]]
    expect: str                 # "loads" (exit 0, finite) or "refused" (exit 2, one line)
    message: str = ""           # in the error line (refused) or in the warnings (loads)
    render: bool = True         # also render it when it loads (off only where that is slow)
    memory_cap: int = MEMORY_CAP


L, R = "loads", "refused"
RNG_BYTES = np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes()
GOOD = stage()

CASES = [
    # -- files that are not (whole) USD -----------------------------------------------------------
    Case("empty_file", "a zero-byte .usda", raw(b"", "empty.usda"), R,
         'is not a valid usda layer'),
    Case("comment_only", "a layer with only its header and a comment",
         text("#usda 1.0\n# nothing here\n"), R,
         'empty stage'),
    Case("truncated_usda", "text cut in the middle of a prim", text(GOOD[: len(GOOD) // 2]), R,
         'cannot be read'),
    Case("truncated_usdc", "a crate file cut in half", build_truncated_usdc, R,
         'crate file corrupt'),
    Case("garbage_usda", "random bytes named .usda", raw(RNG_BYTES, "garbage.usda"), R,
         'is not a valid usda layer'),
    Case("garbage_usdz", "random bytes named .usdz", raw(RNG_BYTES, "garbage.usdz"), R,
         'cannot be read'),
    Case("text_named_usdc", "usda text named .usdc", raw(GOOD.encode(), "text.usdc"), R,
         'crate bootstrap section corrupt'),
    Case("sparse_10gb_usdc", "a 10 GiB sparse file named .usdc", build_sparse_10gb, R,
         'cannot be read'),
    Case("stage_is_fifo", "the stage path is a named pipe (reading it would block)",
         build_stage_is_fifo, R,
         'is not a regular file'),
    Case("deep_brackets", "10^5 nested brackets in an attribute value",
         text(stage("custom int[] x = " + "[" * 10**5 + "]" * 10**5 + "\n")), R,
         'cannot be read'),
    # -- wrong attribute types --------------------------------------------------------------------
    Case("points_as_strings", "points authored as string[]",
         text(stage(mesh("S", points='["a", "b", "c", "d"]', points_decl="string[] points"),
                    quad=False)), R,
         'points are not 3-vectors'),
    Case("counts_as_floats", "faceVertexCounts authored as float[]",
         text(stage(mesh("F", counts="[4.0]", counts_decl="float[] faceVertexCounts"),
                    quad=False)), R,
         'are not int arrays'),
    Case("normals_as_ints", "normals authored as int[]",
         text(stage(mesh("N", extra="int[] normals = [0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 2]"),
                    quad=False)), R,
         'expected an array of 3-vectors'),
    # -- numbers at and beyond float32 ------------------------------------------------------------
    Case("coords_1e38", "points at +-1e38 (finite float32, products overflow float32)",
         text(stage(mesh("Huge", points="[(-1e38, -1e38, -5), (1e38, -1e38, -5), "
                                        "(1e38, 1e38, -5), (-1e38, 1e38, -5)]"))), L),
    Case("coords_3e38_scaled", "points near float32 max scaled by 1e10 (world beyond float32)",
         text(stage(mesh("Huge", points="[(-3e38, -3e38, 0), (3e38, -3e38, 0), "
                                        "(3e38, 3e38, 0), (-3e38, 3e38, 0)]",
                         extra='double3 xformOp:scale = (1e10, 1e10, 1e10)\n'
                               '    uniform token[] xformOpOrder = ["xformOp:scale"]'))), R,
         'beyond float32'),
    Case("translate_1e300", "a mesh translated by 1e300 (float64 squares overflow)",
         text(stage(mesh("Far", extra='double3 xformOp:translate = (1e300, 1e300, 1e300)\n'
                                      '    uniform token[] xformOpOrder = '
                                      '["xformOp:translate"]'))), R,
         'beyond float32'),
    Case("tiny_coords_1e-30", "a quad 1e-30 wide (its squared sizes underflow float32)",
         text(stage(mesh("Tiny", points="[(0, 0, 0), (1e-30, 0, 0), (1e-30, 1e-30, 0), "
                                        "(0, 1e-30, 0)]"), quad=False)), L),
    Case("sphere_radius_1e38", "a Sphere of radius 1e38 (VTK's float32 tessellation would "
         "overflow)",
         text(stage('def Sphere "S"\n{\n    double radius = 1e38\n}\n', quad=False)), L),
    Case("sphere_radius_1e-300", "a Sphere of radius 1e-300 (zero area even in float64: "
         "nothing left)",
         text(stage('def Sphere "S"\n{\n    double radius = 1e-300\n}\n', quad=False)), R,
         'empty stage'),
    # -- topology ---------------------------------------------------------------------------------
    Case("negative_index", "faceVertexIndices with -1", text(stage(mesh(
        "Neg", indices="[0, 1, 2, -1]"), quad=False)), R,
         'Out of range face vertex index -1'),
    Case("huge_index", "faceVertexIndices with 2^31 - 1", text(stage(mesh(
        "Big", indices="[0, 1, 2, 2147483647]"), quad=False)), R,
         'Out of range face vertex index 2147483647'),
    Case("mesh_1e7_faces_3_indices", "10^7 faces declared, 3 indices and 3 points",
         build_mesh_1e7_faces_3_indices, R,
         'Sum of faceVertexCounts [30000000] != size of faceVertexIndices [3]'),
    Case("mesh_1e7_faces_bad_indices", "10^7 faces over 3 points, indices up to 10^7",
         build_mesh_1e7_faces_out_of_range, R,
         'Out of range face vertex index'),
    Case("triangles_4e6_in_2_gib", "4*10^6 real triangles (one, repeated) under a 2 GiB "
         "address-space cap: out of memory is one line too", build_triangles_4e6, R,
         "out of memory while loading", render=False, memory_cap=2 * 2**30),
    Case("empty_meshes_1e5", "10^5 empty Mesh prims beside one quad (not rendered: loading "
         "10^5 prims twice would double the file's run time)", build_empty_meshes_1e5, L,
         "100000 empty mesh(es) skipped", render=False),
    Case("deep_nesting_1000", "a quad under 1000 nested Xforms",
         text(lambda: nested_xforms(1000)), L),
    # -- composition ------------------------------------------------------------------------------
    Case("cyclic_references", "a.usda references b.usda, which references a.usda",
         build_cyclic_references, R,
         'Cycle detected'),
    Case("self_reference", "a prim referencing itself",
         text(stage('def Xform "Loop" (references = </World/Loop>) {}\n')), R,
         'Cycle detected'),
    Case("cyclic_sublayers", "a.usda sublayers b.usda, which sublayers a.usda",
         build_cyclic_sublayers, R,
         'has cycles'),
    Case("reference_to_directory", "a reference to a folder named .usda",
         build_reference_to_directory, R,
         'is a directory'),
    Case("reference_to_fifo", "a reference to a named pipe (reading it would block)",
         build_reference_to_fifo, R,
         'is not a regular file'),
    Case("expression_reference_to_fifo", "a pipe named through an asset path expression",
         build_expression_reference_to_fifo, R, "is not a regular file"),
    Case("sublayer_dev_zero", "a sublayer that is a symlink to /dev/zero",
         build_sublayer_to_dev_zero, R,
         'is not a regular file'),
    Case("reference_etc_passwd", "a reference to /etc/passwd",
         text(stage('def Xform "A" (references = @/etc/passwd@) {}\n')), R,
         'Cannot determine file format for @/etc/passwd@'),
    Case("missing_default_prim", "defaultPrim names a prim that does not exist",
         text(stage(meta='defaultPrim = "Nope"\n    metersPerUnit = 1\n    upAxis = "Y"')), L,
         "defaultPrim 'Nope' does not exist"),
    # -- materials and textures -------------------------------------------------------------------
    Case("texture_directory", "a texture path that is a folder", build_texture_directory, R,
         'is a directory'),
    Case("texture_fifo", "a texture path that is a named pipe", build_texture_fifo, R,
         'is not a regular file'),
    Case("texture_missing", "a texture file that does not exist",
         text(stage(textured("./missing.png"))), L,
         'not found; the material constant is used'),
    Case("texture_not_image", "a .png file that holds text", build_texture_not_image, R,
         'Not a PNG file'),
    Case("texture_huge", "a PNG header declaring 60000 x 60000 pixels", build_texture_huge, R,
         'cannot be read'),
    Case("texture_etc_passwd", "a texture path to /etc/passwd", build_texture_outside, R,
         'texture /etc/passwd cannot be read'),
    Case("material_cycle", "texture -> texture -> texture: a connection cycle",
         text(stage(network(
             "color3f inputs:diffuseColor.connect = </World/Mat/A.outputs:rgb>",
             'def Shader "A"\n{\n    uniform token info:id = "UsdUVTexture"\n'
             '    float2 inputs:st.connect = </World/Mat/B.outputs:rgb>\n'
             '    float3 outputs:rgb\n}\n'
             'def Shader "B"\n{\n    uniform token info:id = "UsdUVTexture"\n'
             '    float2 inputs:st.connect = </World/Mat/A.outputs:rgb>\n'
             '    float3 outputs:rgb\n}\n'))), L,
         'UsdUVTexture without a file'),
    Case("surface_output_cycle", "the material's surface output connected to itself",
         text(stage(network("").replace(
             "</World/Mat/Surface.outputs:surface>", "</World/Mat.outputs:surface>", 1))), L,
         'no UsdPreviewSurface'),
    Case("input_connected_to_itself", "UsdPreviewSurface diffuseColor connected to itself",
         text(stage(network("color3f inputs:diffuseColor.connect = "
                            "</World/Mat/Surface.inputs:diffuseColor>"))), L),
    # -- camera -----------------------------------------------------------------------------------
    Case("camera_zero_aperture", "horizontalAperture 0", text(stage(camera(
        "float horizontalAperture = 0"), camera=False)), R,
         'must be positive'),
    Case("camera_nan_focal_length", "focalLength NaN", text(stage(camera(
        "float focalLength = nan"), camera=False)), R,
         'NaN or Inf'),
    Case("camera_clipping_reversed", "clippingRange (100, 0.1)", text(stage(camera(
        "float2 clippingRange = (100, 0.1)"), camera=False)), R,
         'invalid clipping range'),
    Case("camera_singular_transform", "a camera scaled by zero", text(stage(camera(
        'double3 xformOp:scale = (0, 0, 0)\n    uniform token[] xformOpOrder = '
        '["xformOp:scale"]'), camera=False)), R,
         'singular'),
    Case("camera_focal_1e38", "focalLength 1e38 (a field of view of 1e-37 degrees)",
         text(stage(camera("float focalLength = 1e38\n    double3 xformOp:translate = (0, 0, 10)"
                           '\n    uniform token[] xformOpOrder = ["xformOp:translate"]'),
                    camera=False)), L),
    # -- resolution -------------------------------------------------------------------------------
    Case("render_settings_resolution_1e6", "RenderSettings resolution 10^6 x 10^6",
         text(stage(render_settings("uniform int2 resolution = (1000000, 1000000)"))), R,
         'resolution 1000000x1000000 outside'),
    Case("flag_resolution_1e6", "--resolution 1000000x1000000",
         flags("--resolution", "1000000x1000000"), R,
         'resolution 1000000x1000000 outside'),
    # -- lights, settings, time -------------------------------------------------------------------
    Case("light_nan_intensity", "SphereLight intensity NaN", text(stage(
        'def SphereLight "L"\n{\n    float inputs:intensity = nan\n}\n')), R,
         'NaN or Inf'),
    Case("light_exposure_200", "exposure 200: 2^200 is finite in float64, not in float32",
         text(stage('def SphereLight "L"\n{\n    float inputs:exposure = 200\n'
                    '    double3 xformOp:translate = (0, 0, 3)\n'
                    '    uniform token[] xformOpOrder = ["xformOp:translate"]\n}\n')), R,
         'at most 1e+16 fits'),
    Case("light_exposure_1100", "exposure 1100: 2^1100 overflows float64 (was an OverflowError)",
         text(stage('def RectLight "L"\n{\n    float inputs:exposure = 1100\n}\n')), R,
         'light radiance is beyond float64'),
    Case("light_5e29_nits", "a 5e29-nit sphere: finite in float32, its squared errors are not",
         text(stage('def SphereLight "L"\n{\n    float inputs:intensity = 5e29\n'
                    '    double3 xformOp:translate = (0, 0, 3)\n'
                    '    uniform token[] xformOpOrder = ["xformOp:translate"]\n}\n')), R,
         'light radiance is 5e+29'),
    Case("time_codes_nan", "startTimeCode nan, endTimeCode inf", text(stage(
        meta='defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "Y"\n'
             '    startTimeCode = nan\n    endTimeCode = inf')), R,
         'time code nan is not finite'),
    Case("instancer_mismatched", "PointInstancer with 3 positions and 2 orientations",
         text(stage(instancer("[(0, 0, 0), (1, 0, 0), (2, 0, 0)]",
                              "[(1, 0, 0, 0), (1, 0, 0, 0)]", "[0, 0, 0]"), quad=False)), R,
         'orientations has 2 values for 3 instances'),
    # -- names ------------------------------------------------------------------------------------
    Case("unicode_prim_names", "UTF-8 prim names (USD >= 24.03 identifiers)",
         text(stage(mesh("Ünïcødé_网格"), quad=False)), L),
    Case("odd_file_name", "spaces, quotes, $() and a snowman in the file name",
         build_odd_file_name, L),
    Case("newline_in_file_name", "a newline in the name of a broken stage",
         build_newline_in_file_name, R,
         'cannot be read'),
]

# --------------------------------------------------------------------------------------------
# Running a case through the real CLI
# --------------------------------------------------------------------------------------------

# The console entry point (`gipipe.cli:main`, what `gipipe` and `python -m gipipe` run), started
# after capping the address space; a cap set here, in the child, needs no preexec_fn (which is
# unsafe with the threads that run two cases at a time).
LAUNCH = ("import resource, sys; cap = int(sys.argv.pop(1)); "
          "resource.setrlimit(resource.RLIMIT_AS, (cap, cap)); sys.argv[0] = 'gipipe'; "
          "from gipipe.cli import main; sys.exit(main())")


@dataclass
class Run:
    code: int | None            # None: killed after TIMEOUT_S
    out: str
    err: str
    seconds: float


def gipipe(*args, cwd: Path, memory_cap: int = MEMORY_CAP) -> Run:
    start = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-c", LAUNCH, str(memory_cap), *map(str, args)],
                              capture_output=True, timeout=TIMEOUT_S, cwd=cwd,
                              env={**os.environ, "PYTHONIOENCODING": "utf-8"})
    except subprocess.TimeoutExpired as exc:
        return Run(None, (exc.stdout or b"").decode(errors="replace"),
                   (exc.stderr or b"").decode(errors="replace"), time.perf_counter() - start)
    return Run(proc.returncode, proc.stdout.decode(errors="replace"),
               proc.stderr.decode(errors="replace"), time.perf_counter() - start)


def shown_name(path: Path) -> str:
    """How the one error line names a file: control characters escaped (see gipipe.cli)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(path))


def problems_with_refusal(run: Run, path: Path) -> list[str]:
    lines = [line for line in run.err.splitlines() if line.strip()]
    found = []
    if len(lines) != 1:
        found.append(f"{len(lines)} stderr lines, expected one")
    elif not lines[0].startswith("gipipe: error: "):
        found.append("stderr is not 'gipipe: error: ...'")
    elif shown_name(path) not in lines[0] and path.name not in lines[0]:
        found.append("the error line does not name the file")
    return found


def _reject_constant(name):
    raise ValueError(f"non-finite number {name} in the JSON")


def non_finite_numbers(value) -> bool:
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, dict):
        return any(non_finite_numbers(v) for v in value.values())
    if isinstance(value, list):
        return any(non_finite_numbers(v) for v in value)
    return False


@dataclass
class Outcome:
    case: Case
    path: Path
    info: Run
    render: Run | None = None
    outcome: str = ""           # "loads" or "refused" (what info did)
    rendered: str = ""          # "", "finite" or "refused"
    problems: list | None = None


def run_case(case: Case, root: Path) -> Outcome:
    folder = root / case.name
    folder.mkdir()
    path, extra = case.build(folder)
    info = gipipe("info", "--json", path, *extra, cwd=folder, memory_cap=case.memory_cap)
    result = Outcome(case, path, info, problems=[])
    problems = result.problems
    if info.code is None:
        problems.append(f"info still running after {TIMEOUT_S} s")
    elif "Traceback" in info.err + info.out:
        problems.append("a traceback")
    elif info.code == 2:
        result.outcome = R
        problems += problems_with_refusal(info, path)
        if case.message and case.message not in info.err:
            problems.append(f"the error line does not say {case.message!r}")
    elif info.code == 0:
        result.outcome = L
        try:
            data = json.loads(info.out, parse_constant=_reject_constant)
        except ValueError as exc:
            problems.append(f"info --json output unusable: {exc}")
            data = {}
        if non_finite_numbers(data):
            problems.append("a non-finite number in info --json")
        if case.message and case.message not in "; ".join(data.get("warnings", [])):
            problems.append(f"the warnings do not say {case.message!r}")
        if data.get("camera") is not None and case.render:
            result.render = render = gipipe("render", path, "--backend", "raster",
                                            "--resolution", "16x16", "--out", folder / "out",
                                            *extra, cwd=folder, memory_cap=case.memory_cap)
            problems += render_problems(result, render, folder / "out")
    else:
        problems.append(f"info exit code {info.code} (a signal, an internal error or OOM)")
    if result.outcome and result.outcome != case.expect:
        problems.append(f"expected {case.expect}, got {result.outcome}")
    return result


def render_problems(result: Outcome, render: Run, out: Path) -> list[str]:
    from gipipe.io.exr import read_layers

    if render.code is None:
        return [f"render still running after {TIMEOUT_S} s"]
    if "Traceback" in render.err + render.out:
        return ["a traceback from render"]
    if render.code == 2:
        result.rendered = R
        return problems_with_refusal(render, result.path)
    if render.code != 0:
        return [f"render exit code {render.code}: {render.err.strip()[-300:]}"]
    exrs = sorted(out.rglob("aovs.exr"))
    if not exrs:
        return ["render wrote no aovs.exr"]
    layers, _ = read_layers(exrs[0])
    bad = [name for name, data in layers.items() if not np.all(np.isfinite(data))]
    result.rendered = "finite" if not bad else ""
    return [f"non-finite render layers {bad}"] if bad else []


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, request) -> dict[str, Outcome]:
    """Every case, run once, two at a time; a terminal summary counts the outcomes."""
    root = tmp_path_factory.mktemp("hostile")
    start = time.perf_counter()
    # The two slowest cases (not rendered because they are slow) start first, so the others
    # fill the second worker meanwhile instead of leaving one case running alone at the end.
    order = sorted(CASES, key=lambda case: case.render)
    with ThreadPoolExecutor(WORKERS) as pool:
        done = {o.case.name: o for o in pool.map(lambda case: run_case(case, root), order)}
    outcomes = [done[case.name] for case in CASES]
    elapsed = time.perf_counter() - start
    request.config.pluginmanager.register(_Summary(outcomes, elapsed), "hostile-summary")
    return {o.case.name: o for o in outcomes}


class _Summary:
    """Prints the corpus count (and per-case outcome with -v) at the end of the session."""

    def __init__(self, outcomes: list[Outcome], seconds: float):
        self.outcomes, self.seconds = outcomes, seconds

    def pytest_terminal_summary(self, terminalreporter):
        loaded = [o for o in self.outcomes if o.outcome == L]
        refused = [o for o in self.outcomes if o.outcome == R]
        rendered = [o for o in loaded if o.rendered == "finite"]
        terminalreporter.write_sep("-", "hostile input corpus")
        terminalreporter.write_line(
            f"{len(self.outcomes)} hostile stages in {self.seconds:.1f} s: {len(loaded)} loaded "
            f"({len(rendered)} rendered finite), {len(refused)} refused with one line, "
            f"{len(self.outcomes) - len(loaded) - len(refused)} neither")
        if terminalreporter.config.option.verbose > 0:
            for o in self.outcomes:
                seconds = o.info.seconds + (o.render.seconds if o.render else 0)
                what = o.outcome + (f", render {o.rendered}" if o.rendered else "")
                terminalreporter.write_line(f"  {o.case.name:40s} {what or 'FAILED':24s} "
                                            f"{seconds:5.1f} s")


def test_corpus_is_large_and_covers_both_outcomes():
    assert len(CASES) >= 30
    assert len({c.name for c in CASES}) == len(CASES)
    assert {c.expect for c in CASES} == {L, R}


@pytest.mark.parametrize("name", [c.name for c in CASES])
def test_hostile_stage(corpus, name):
    """Exit 0 with finite output or exit 2 with one line naming the file; bounded time, memory."""
    o = corpus[name]
    detail = (f"{o.case.stresses}\ninfo exit {o.info.code} in {o.info.seconds:.1f} s\n"
              f"stderr: {o.info.err[-2000:]}")
    if o.render is not None:
        detail += f"\nrender exit {o.render.code}\nstderr: {o.render.err[-2000:]}"
    assert not o.problems, f"{'; '.join(o.problems)}\n{detail}"


# --------------------------------------------------------------------------------------------
# A USD file is data
# --------------------------------------------------------------------------------------------

IN_OPEN, IN_ISDIR = 0x20, 0x40000000


class OpenWatch:
    """Names of the files opened in some folders (Linux inotify, IN_OPEN), by any process."""

    def __init__(self, folders: list[Path]):
        self.libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        self.fd = self.libc.inotify_init1(os.O_NONBLOCK)
        if self.fd < 0:
            pytest.skip(f"inotify unavailable: errno {ctypes.get_errno()}")
        self.folders = {}
        for folder in folders:
            wd = self.libc.inotify_add_watch(self.fd, str(folder).encode(), IN_OPEN)
            assert wd >= 0, folder
            self.folders[wd] = folder

    def opened(self) -> set[Path]:
        """Files opened since the watch began (folder listings left out)."""
        found, data = set(), b""
        while True:
            try:
                chunk = os.read(self.fd, 1 << 16)
            except BlockingIOError:
                break
            data += chunk
        offset = 0
        while offset < len(data):
            wd, mask, _, size = struct.unpack_from("iIII", data, offset)
            name = data[offset + 16: offset + 16 + size].rstrip(b"\0").decode()
            offset += 16 + size
            if name and not mask & IN_ISDIR:
                found.add(self.folders[wd] / name)
        return found

    def close(self):
        os.close(self.fd)


def write_png(path: Path, rgb: tuple[float, float, float]) -> Path:
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(2, 2, 3, oiio.UINT8)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    out.write_image(np.full((2, 2, 3), [int(255 * c) for c in rgb], np.uint8))
    out.close()
    return path


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="inotify is Linux only")
def test_a_usd_file_is_data(tmp_path):
    """gipipe opens the layers the stage's layers name and the textures its bound materials
    use, nothing else; no string, shader source, script or asset path in a stage is run.

    Decoys: a Python script and an OSL shader the stage points at (as a shader's sourceAsset,
    its sourceCode and in customLayerData), an asset attribute and a texture of an unbound
    material pointing outside the stage's folder, and an unreferenced layer beside the stage.
    """
    folder, outside = tmp_path / "stage", tmp_path / "outside"
    folder.mkdir()
    outside.mkdir()
    marker = tmp_path / "EXECUTED"
    script = f"open({str(marker)!r}, 'w').write('ran')\n"
    write(outside, "evil.py", script)
    write(outside, "evil.osl", "shader evil() {}\n")
    write(outside, "secret.usda", stage())
    write_png(outside / "unbound.png", (1, 0, 0))
    write(folder, "decoy.usda", stage())
    write_png(folder / "albedo.png", (0.5, 0.5, 0.5))
    write(folder, "layer.usda", '#usda 1.0\nover "World"\n{\n    custom string note = "sub"\n}\n')
    write(folder, "asset.usda", '#usda 1.0\n(\n    defaultPrim = "Asset"\n)\n'
                                'def Xform "Asset"\n{\n' + mesh("Part") + "}\n")
    hostile = f"""
def Xform "Ref" (references = @./asset.usda@) {{}}
def Material "Unbound"
{{
    token outputs:surface.connect = </World/Unbound/Surface.outputs:surface>
    def Shader "Surface"
    {{
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor.connect = </World/Unbound/Tex.outputs:rgb>
        token outputs:surface
    }}
    def Shader "Tex"
    {{
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @{outside / 'unbound.png'}@
        float3 outputs:rgb
    }}
}}
def Shader "Osl"
{{
    uniform token info:implementationSource = "sourceAsset"
    uniform asset info:osl:sourceAsset = @{outside / 'evil.osl'}@
    uniform string info:osl:sourceCode = {json.dumps(script)}
}}
def Xform "Notes"
{{
    custom asset data = @{outside / 'secret.usda'}@
    custom string python = {json.dumps(f"exec(open({str(outside / 'evil.py')!r}).read())")}
}}
"""
    meta = ('defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "Y"\n'
            f'    customLayerData = {{\n        string onLoad = {json.dumps(script)}\n    }}\n'
            '    subLayers = [@./layer.usda@]')
    path = write(folder, "stage.usda",
                 stage(textured("./albedo.png") + hostile, meta=meta))
    watch = OpenWatch([folder, outside])
    try:
        info = gipipe("info", "--json", path, cwd=tmp_path)
        render = gipipe("render", path, "--backend", "raster", "--resolution", "16x16",
                        "--out", tmp_path / "out", cwd=tmp_path)
        opened = watch.opened()
    finally:
        watch.close()
    assert info.code == 0, info.err
    assert render.code == 0, render.err
    data = json.loads(info.out)
    assert data["meshes"] == 2         # the quad and the referenced part
    assert data["materials"] == 2      # /World/Mat and the part's displayColor fallback
    assert not marker.exists(), "something in the stage was executed"
    used = {path, folder / "layer.usda", folder / "asset.usda", folder / "albedo.png"}
    assert opened - {p for p in opened if p.is_relative_to(tmp_path / "out")} == used, opened
