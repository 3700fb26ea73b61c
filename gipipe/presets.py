"""Presets from files: ``--preset FILE.toml`` for ``gipipe render``, ``score`` and ``sweep``.

A preset file names one backend and the settings it changes from that backend's defaults
(what a built-in preset holds; ``gipipe tune`` writes them)::

    # comments are free
    backend = "gtao"

    [settings]
    slices = 4
    steps = 3
    denoise_passes = 2

Its label, in output paths (``DIR/<stage>/<backend>/<label>/``) and in metrics.csv's
``preset`` column, is the file's stem (``gtao-tuned.toml`` -> ``gtao-tuned``). The stage's own
attributes and ``--set`` win over the file, as over a built-in preset.

A ``--preset`` value ending in ``.toml`` is a file; anything else is a built-in preset's name.
Bad files are one line naming the file (`PresetFileError`, exit 2): missing or unreadable, not
TOML, no ``backend`` or an unknown one, another backend than the command renders, a key other
than ``backend`` and ``settings``, an unknown setting, a value of the wrong type, out of its
range or not finite, or a stem that is a built-in preset's name (two presets, one label).
"""
from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from gipipe.backends.registry import available_backends, get_backend
from gipipe.errors import GipipeError
from gipipe.io.atomic import write_text
from gipipe.io.outputs import safe_name

SUFFIX = ".toml"
KEYS = ("backend", "settings")


class PresetFileError(GipipeError):
    """A preset file gipipe cannot use: ``path: why``."""


@dataclass(frozen=True)
class PresetFile:
    """A loaded preset file. values: {setting: value}, checked against the backend's Settings."""

    path: Path
    backend: str
    values: Mapping[str, Any]

    @property
    def label(self) -> str:
        """The preset's name in output paths and metrics.csv: the file's stem."""

        return safe_name(self.path.stem)


def is_preset_file(preset: str | None) -> bool:
    """Whether a ``--preset`` value names a file (it ends in ``.toml``) rather than a preset."""
    return preset is not None and preset.lower().endswith(SUFFIX)


def load_preset_file(path: str | Path, backend: str | None = None) -> PresetFile:
    """Read and check the preset file at ``path``; ``backend``: the backend the command renders
    (another one in the file is an error). Raises `PresetFileError` naming the file."""

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise PresetFileError(f"{path}: preset file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PresetFileError(f"{path}: cannot read the preset file: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise PresetFileError(f"{path}: not valid TOML: {exc}") from None
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        raise PresetFileError(f"{path}: unknown key(s) {', '.join(unknown)}; a preset file holds "
                              "backend = \"NAME\" and a [settings] table")
    name = data.get("backend")
    known = available_backends()
    if not isinstance(name, str):
        raise PresetFileError(f"{path}: no backend = \"NAME\" line (backends: "
                              f"{', '.join(sorted(known))})")
    if name not in known:
        raise PresetFileError(f"{path}: unknown backend {name!r}; available: "
                              f"{', '.join(sorted(known))}")
    if backend is not None and name != backend:
        raise PresetFileError(f"{path}: a preset of backend {name}, not of {backend}")
    values = data.get("settings", {})
    if not isinstance(values, dict):
        raise PresetFileError(f"{path}: settings must be a [settings] table")
    for key, value in values.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise PresetFileError(f"{path}: setting {key} = {value}: must be finite")
    found = get_backend(name)
    try:
        found.Settings.from_dict(values)
    except GipipeError as exc:
        raise PresetFileError(f"{path}: {exc}") from None
    preset = PresetFile(path, name, dict(values))
    if preset.label in found.presets:
        raise PresetFileError(f"{path}: its name {preset.label!r} is a built-in preset of "
                              f"{name}; rename the file")
    return preset


def preset_files_by_backend(presets: list[PresetFile]) -> dict[str, dict[str, dict]]:
    """{backend: {label: values}} (what `gipipe.scoring.score.ScoreOptions.preset_files` takes); two
    different files with one label for one backend are an error naming both."""
    out: dict[str, dict[str, dict]] = {}
    paths: dict[tuple[str, str], Path] = {}
    for preset in presets:
        key = (preset.backend, preset.label)
        if key in paths and paths[key].resolve() != preset.path.resolve():
            raise PresetFileError(f"{preset.path}: {paths[key]} is a {preset.backend} preset "
                                  f"with the same name {preset.label!r}; rename one")
        paths[key] = preset.path
        out.setdefault(preset.backend, {})[preset.label] = dict(preset.values)
    return out


def toml_value(value: Any) -> str:
    """A TOML literal for one setting (bool, int, finite float, str)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{value!r}: TOML preset values must be finite")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)   # a TOML basic string: JSON's escapes are TOML's
    raise TypeError(f"{value!r}: a preset value is a bool, int, float or str")


def write_preset_file(path: str | Path, backend: str, values: Mapping[str, Any],
                      comments: list[str] = ()) -> Path:
    """Write a preset file (atomically) that `load_preset_file` reads back to ``values``;
    ``comments``: lines written first, each as a ``#`` comment."""

    lines = [f"# {line}" for line in comments]
    lines += [f"backend = {toml_value(backend)}", "", "[settings]"]
    lines += [f"{key} = {toml_value(value)}" for key, value in sorted(values.items())]
    write_text(Path(path), "\n".join(lines) + "\n")
    return Path(path)


def score_presets(files: list[str | Path], backends: tuple[str, ...] | None,
                  presets: dict[str, tuple[str, ...]] | None = None):
    """What ``--preset FILE`` does to a score or sweep: (backends, presets, preset_files) for
    `gipipe.scoring.score.ScoreOptions`. Each file's label joins its backend's ``presets`` (given:
    sweep's ladder; else the file's preset alone); ``backends`` default to the files' backends,
    and a file whose backend they leave out is an error naming it."""
    loaded = [load_preset_file(f) for f in files]
    if backends is None:
        backends = tuple(dict.fromkeys(p.backend for p in loaded))
    for preset in loaded:
        if preset.backend not in backends:
            raise PresetFileError(f"{preset.path}: a preset of backend {preset.backend}, which "
                                  f"--backends {','.join(backends)} leaves out")
    out = dict(presets or {})
    for preset in loaded:
        out[preset.backend] = tuple(dict.fromkeys(out.get(preset.backend, ()) + (preset.label,)))
    return backends, out, preset_files_by_backend(loaded)
