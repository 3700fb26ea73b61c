"""Opening image assets with OpenImageIO, wherever USD's asset resolver finds them.

A texture's resolved path is not always a file: inside a ``.usdz`` package it is a
package-relative path such as ``model.usdz[0/img0.jpg]``, which only USD's asset resolver (`Ar`)
can open. OpenImageIO's Python binding has no I/O proxy, so such an asset is read through
``Ar.GetResolver().OpenAsset`` and its bytes are extracted to a temporary file (named with the
asset's own extension, so OpenImageIO picks the right reader), read fully into memory and the
file removed. Plain files are opened directly.
"""
from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from gipipe.errors import StageError

MAX_TEXELS = 64 * 2**20       # width * height * channels of one image; larger ones are refused
MAX_PACKAGED_BYTES = 512 * 2**20   # bytes of one image extracted from a package


def _packaged_bytes(resolved: str, file, prim: str) -> bytes:
    """The bytes of an asset only the resolver can open (a file inside a .usdz)."""
    from pxr import Ar

    asset = Ar.GetResolver().OpenAsset(Ar.ResolvedPath(resolved))
    if not asset:
        raise StageError(file, f"texture {resolved} cannot be opened through the asset resolver",
                         prim)
    size = asset.GetSize()
    if size > MAX_PACKAGED_BYTES:
        raise StageError(file, f"texture {resolved} is too large ({size} bytes)", prim)
    data = bytes(asset.GetBuffer())
    if len(data) != size:
        raise StageError(file, f"texture {resolved} is truncated in its package", prim)
    return data


def _asset_extension(resolved: str) -> str:
    """The extension of the innermost asset of a (possibly package-relative) path."""
    from pxr import Ar

    inner = resolved
    while Ar.IsPackageRelativePath(inner):
        inner = Ar.SplitPackageRelativePathInner(inner)[1]
    return Path(inner).suffix.lower()


def open_image(resolved: str, file, prim: str, hints: dict | None = None):
    """An `OpenImageIO.ImageBuf` of ``resolved`` with its pixels read, or a one-line
    `StageError` naming the stage ``file``, the ``prim`` and the texture.

    resolved: a resolved asset path (a file, or a package-relative path into a .usdz).
    hints: OpenImageIO configuration hints (``{"oiio:UnassociatedAlpha": 1}``, ...).
    Only regular files are read (a pipe would block the read, a device never end).
    """
    import OpenImageIO as oiio
    from pxr import Ar

    config = oiio.ImageSpec()
    for name, value in (hints or {}).items():
        config.attribute(name, value)

    def read(path: str):
        buf = oiio.ImageBuf(path, 0, 0, config)
        if buf.has_error:
            raise StageError(file, f"texture {resolved} cannot be read: "
                                   f"{buf.geterror().strip()[:200]}", prim)
        spec = buf.spec()
        if spec.width * spec.height * spec.nchannels > MAX_TEXELS:
            raise StageError(file, f"texture {resolved} is too large "
                                   f"({spec.width}x{spec.height})", prim)
        if not buf.read(0, 0, True) or buf.has_error:   # force: pixels in memory now
            raise StageError(file, f"texture {resolved} cannot be decoded", prim)
        return buf

    if not Ar.IsPackageRelativePath(resolved):
        try:
            mode = os.stat(resolved).st_mode
        except OSError:
            mode = None
        if mode is not None and stat.S_ISDIR(mode):
            raise StageError(file, f"texture {resolved} is a directory", prim)
        if mode is not None and not stat.S_ISREG(mode):
            raise StageError(file, f"texture {resolved} is not a regular file (a pipe or "
                                   f"device)", prim)
        if mode is not None:
            return read(resolved)
    # Inside a package, or a path only the resolver knows: extract, read, remove.
    data = _packaged_bytes(resolved, file, prim)
    with tempfile.TemporaryDirectory(prefix="gipipe-texture-") as tmp:
        extracted = os.path.join(tmp, "image" + _asset_extension(resolved))
        with open(extracted, "wb") as out:
            out.write(data)
        return read(extracted)
