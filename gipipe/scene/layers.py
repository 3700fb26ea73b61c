"""Opening a USD stage safely: only regular files are read, usd-core's diagnostics are captured,
and every failure is one `StageError` line naming the file."""
from __future__ import annotations

import contextlib
import os
import re
import stat
import tempfile
from pathlib import Path

from pxr import Ar, Sdf, Tf, Usd

from gipipe.errors import GipipeError, StageError
from gipipe.scene.materialx import is_mtlx, translate_mtlx_arcs


@contextlib.contextmanager
def captured_stderr(sink: list[str]):
    """Capture what usd-core's C++ diagnostics print to fd 2, so gipipe can report it itself."""
    try:
        fd = os.dup(2)
    except OSError:  # no stderr at all
        yield
        return
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(fd, 2)
            os.close(fd)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace")
            sink.extend(line.strip() for line in text.splitlines() if line.strip())


def tf_message(exc: Exception) -> str:
    """The first readable message of a Tf.ErrorException."""
    text = str(exc)
    found = re.findall(r":\s'(.*?)'\s*(?:\n|$)", text, flags=re.S)
    msg = found[0] if found else text.strip().splitlines()[-1] if text.strip() else repr(exc)
    return " ".join(msg.split())


MAX_MESSAGE = 300  # characters of a usd-core message quoted in an error line


def _not_a_regular_file(path: str) -> str | None:
    """Why ``path`` (which exists) must not be opened as a layer, or None when it can be.

    Only regular files are read: opening a named pipe blocks until someone writes to it, and a
    device (a symlink to /dev/zero, /dev/urandom) never ends.
    """
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None                       # missing: composition reports it
    if stat.S_ISREG(mode):
        return None
    return "is a directory" if stat.S_ISDIR(mode) else "is not a regular file (a pipe or device)"


def preflight_layers(root: Path) -> list:
    """Open the root layer and, transitively, every layer its sublayers, references and
    payloads name (in any variant), refusing any that is not a regular file before usd-core
    composes (and would block reading a pipe). Returns the open layers: holding them lets
    `Usd.Stage.Open` reuse them from the layer registry, so nothing is parsed twice. A layer
    that does not parse, or an asset path that does not resolve to an existing file, is left for
    composition to report. References and payloads to ``.mtlx`` documents are pointed at their
    translation to USD first (`gipipe.scene.materialx`), since usd-core has no MaterialX plugin. Asset path expressions (backquoted) are evaluated with the root
    layer's ``expressionVariables``, as composition does for the root layer stack.
    """
    held, seen, todo = [], set(), [str(root)]
    variables = None
    while todo:
        layer_path = todo.pop()
        if layer_path in seen:
            continue
        seen.add(layer_path)
        try:
            layer = Sdf.Layer.FindOrOpen(layer_path)
        except Exception:  # a syntax error: Usd.Stage.Open (root) or composition reports it
            layer = None
        if layer is None:
            continue
        held.append(layer)
        if any(is_mtlx(asset) for asset in layer.GetCompositionAssetDependencies()):
            translate_mtlx_arcs(layer)    # usd-core cannot read .mtlx: gipipe translates it
        if variables is None:
            variables = dict(layer.expressionVariables)
        for asset in sorted(layer.GetCompositionAssetDependencies()):
            if asset.startswith("`"):
                asset = Sdf.VariableExpression(asset).Evaluate(variables).value
            if not asset or not isinstance(asset, str):
                continue
            absolute = layer.ComputeAbsolutePath(asset)
            outer = Ar.SplitPackageRelativePathOuter(absolute)[0] \
                if Ar.IsPackageRelativePath(absolute) else absolute
            why = _not_a_regular_file(outer)
            if why:
                raise StageError(root, f"layer @{asset}@ named by {layer.identifier} {why}")
            if outer == absolute:
                todo.append(absolute)
    return held


def open_stage(path: str | os.PathLike):
    """Open a USD stage; any failure becomes a `StageError` naming the file.

    Only regular files are opened (the stage and every layer it names, see
    `preflight_layers`), so a pipe or a device named like a layer cannot block or flood it.
    """

    path = Path(path)
    if not path.exists():
        raise StageError(path, "no such file")
    if path.is_dir():
        raise StageError(path, "is a directory, not a USD file")
    if not Sdf.FileFormat.FindByExtension(path.suffix.lstrip(".")):
        raise StageError(path, f"not a USD file (unknown extension {path.suffix!r})")
    why = _not_a_regular_file(str(path))
    if why:
        raise StageError(path, why)
    diagnostics: list[str] = []
    try:
        with captured_stderr(diagnostics):
            held = preflight_layers(path)
            stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
            del held
    except GipipeError:
        raise
    except Tf.ErrorException as exc:
        raise StageError(path, f"cannot be read: {tf_message(exc)[:MAX_MESSAGE]}") from None
    except Exception as exc:  # usd-core raises plain RuntimeError for some malformed crate files
        raise StageError(path, "cannot be read: "
                               f"{' '.join(str(exc).split())[:MAX_MESSAGE]}") from None
    if stage is None:
        raise StageError(path, "cannot be read by usd-core")
    # usd-core composes in parallel, so the order of its errors varies: report the first in
    # sorted order, so the same file always gets the same message.
    errors = sorted(re.sub(r"anon:0x[0-9a-f]+:", "anon:", " ".join(str(e).split()))
                    for e in stage.GetCompositionErrors())   # no addresses: a stable message
    if errors:
        first = errors[0][:MAX_MESSAGE]
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise StageError(path, f"composition error: {first}{more}")
    return stage
