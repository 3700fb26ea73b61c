"""``DIR/<stage>/warnings.json``: the scene's warnings, kept beside the results they qualify.

The loader's warnings (`gipipe.scene.Scene.warnings`: a texture replaced by its mean, a
subdivision surface drawn as its cage, skinning drawn at the rest pose, ...) say where an image
departs from what the stage describes, so a score's numbers come with them: ``gipipe render``
and ``gipipe score`` print them once per stage (`warning_lines`: the count and the first
`SHOWN`, ``gipipe info STAGE`` for the rest), write them here and the report shows them in the
stage's section. This module is the one writer and reader of the file::

    {"schema": 1, "stage": "<the stage file>", "count": N, "warnings": ["...", ...]}

A shot's file holds the warnings of all its frames, each once, in the order first seen.
"""
from __future__ import annotations

import json
from pathlib import Path

from gipipe.errors import GipipeError
from gipipe.io.atomic import write_json
from gipipe.io.outputs import safe_name

WARNINGS_FILE = "warnings.json"
WARNINGS_SCHEMA = 1
SHOWN = 3   # warnings printed in full; ``gipipe info STAGE`` lists them all


def warnings_path(out: str | Path, stage: str) -> Path:
    return Path(out) / safe_name(stage) / WARNINGS_FILE


def write_warnings(out: str | Path, stage: str, stage_file: str | Path,
                   warnings: list[str]) -> Path:
    """Write ``DIR/<stage>/warnings.json`` (also when there are none: the file then says so
    for the stage this run scored, not for an older run's)."""
    path = warnings_path(out, stage)
    path.parent.mkdir(parents=True, exist_ok=True)
    unique = list(dict.fromkeys(str(w) for w in warnings))
    write_json(path, {"schema": WARNINGS_SCHEMA, "stage": str(stage_file), "count": len(unique),
                      "warnings": unique})
    return path


def read_warnings(out: str | Path, stage: str) -> list[str]:
    """The warnings recorded for ``stage`` under ``out`` ([] where no file was written: a folder
    scored before the file existed). A malformed file raises `GipipeError` naming it."""
    path = warnings_path(out, stage)
    if not path.exists():
        return []
    try:
        data = json.loads(path.read_text())
        warnings = data["warnings"]
        if not isinstance(warnings, list) or not all(isinstance(w, str) for w in warnings):
            raise ValueError("warnings is not a list of strings")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise GipipeError(f"{path}: not a warnings file ({type(exc).__name__}: "
                          f"{' '.join(str(exc).split())})") from None
    return warnings


def warning_lines(stage_file: str | Path, warnings: list[str], shown: int = SHOWN) -> list[str]:
    """The lines ``render`` and ``score`` print for a stage's warnings ([] for none): the count,
    the first ``shown``, and where to read the rest."""
    unique = list(dict.fromkeys(warnings))
    if not unique:
        return []
    name = Path(stage_file).name
    lines = [f"{name}: {len(unique)} scene warning{'s' if len(unique) > 1 else ''} "
             "(they qualify its images and numbers):"]
    lines += [f"  {w}" for w in unique[:shown]]
    if len(unique) > shown:
        lines.append(f"  ... and {len(unique) - shown} more: gipipe info {stage_file}")
    return lines
