"""``DIR/<stage>/<backend>/<preset>/timings.json``: what a render took and logged, beside its
``aovs.exr`` (`gipipe.render.write_result` fills it). Its keys and their units: docs/scoring.md,
"`timings.json`"; ``schema`` (`SCHEMA`) comes first."""
from __future__ import annotations

import json
from pathlib import Path

from gipipe.io.atomic import write_json

FILE = "timings.json"
SCHEMA = 1   # timings.json's "schema" (docs/scoring.md, "timings.json")


def write_timings(folder: Path, fields: dict) -> Path:
    """``folder``/timings.json, atomically: ``schema`` then ``fields`` in their order."""
    path = Path(folder) / FILE
    write_json(path, {"schema": SCHEMA, **fields})
    return path


def read_timings(folder: Path) -> dict:
    """The record `write_timings` wrote into ``folder`` (`OSError` / `ValueError` without one)."""
    return json.loads((Path(folder) / FILE).read_text())
