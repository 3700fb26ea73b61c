"""``DIR/rankings.csv``: the score's paired rankings, one row per (stage, frame, aov, region,
pair of runs). `gipipe.scoring.score` computes the rows; this module writes and reads the file.
Every column and its meaning: docs/scoring.md, "`rankings.csv`" (`COLUMNS` is the header).

Written atomically (`gipipe.io.atomic`), floats as ``repr``, sorted by pair. Reading parses
numbers and the ``true``/``false`` flags, keeps names as text, and checks the columns the
report reads (`REQUIRED`): a missing one, or a non-number where a number belongs, is a
`GipipeError` naming the file (and line).
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from gipipe.errors import GipipeError
from gipipe.io.atomic import write_text
from gipipe.io.csv import cell as _cell

FILE = "rankings.csv"
COLUMNS = ("schema", "stage", "aov", "region", "a", "a_preset", "b", "b_preset", "mse_a",
           "mse_b", "delta", "se", "z", "z_threshold", "verdict", "split_z",
           "heavy_tailed", "reference_spp", "equivalent", "frame")
# The columns a reader needs (the report's), and the cells that stay text (a stage may be "2").
REQUIRED = ("stage", "aov", "region", "a", "a_preset", "b", "b_preset", "mse_a", "mse_b",
            "z", "verdict")
TEXT_COLUMNS = ("stage", "aov", "region", "a", "a_preset", "b", "b_preset", "verdict", "frame")
_ORDER = ("stage", "frame", "aov", "region", "a", "a_preset", "b", "b_preset")


def write_rankings(path: Path, rows: list[dict]) -> Path:
    """rankings.csv (docs/scoring.md), atomically; floats as ``repr``, sorted by pair."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in sorted(rows, key=lambda r: tuple(r.get(k) or "" for k in _ORDER)):
        writer.writerow([_cell(row.get(c)) for c in COLUMNS])
    write_text(path, buffer.getvalue())
    return Path(path)


def read_rankings(path: Path) -> dict:
    """``rankings.csv`` as {columns, rows} with numbers parsed; empty when the file is absent."""
    if not path.exists():
        return {"columns": [], "rows": []}
    try:
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            columns = list(reader.fieldnames or [])
            rows = [{k: v if k in TEXT_COLUMNS else parse_cell(v) for k, v in raw.items()}
                    for raw in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise GipipeError(f"{path}: cannot read: {exc}") from None
    missing = [c for c in REQUIRED if c not in columns]
    if missing:
        raise GipipeError(f"{path}: missing column(s) {', '.join(missing)}")
    for line, row in enumerate(rows, start=2):
        for column in ("mse_a", "mse_b", "z"):
            if not isinstance(row[column], (int, float)) or isinstance(row[column], bool):
                raise GipipeError(f"{path}:{line}: {column}={row[column]!r} is not a number")
    return {"columns": columns, "rows": rows}


def parse_cell(text):
    """A cell as written by `write_rankings`: int, float, bool, or the text itself (also for a
    non-finite number, which the file never holds as a value)."""
    if text is None:
        return None
    try:
        value = float(text)
    except ValueError:
        return {"true": True, "false": False}.get(text, text)
    if not math.isfinite(value):
        return text
    return int(value) if value.is_integer() and "." not in text and "e" not in text else value
