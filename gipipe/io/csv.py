"""The tidy metrics table: one row per (stage, backend, preset, aov, region, frame, metric).

column                     meaning
=========================  ====================================================================
stage                      stage name (file stem)
backend, preset            who produced the image (``reference-noise``: the reference against
                           an independent render of itself, its noise floor)
aov                        ``ao``, ``direct``, ``indirect``, ``emission``, ``beauty``
region                     ``all`` pixels, ``surfaces`` (no background, emitter or light shape),
                           ``edges`` (a band around depth discontinuities), or ``dark`` (the
                           ``leak`` rows: surfaces the reference sees dark,
                           `gipipe.scoring.metrics`)
metric, value              see `gipipe.scoring.metrics` (value is a float; never NaN/Inf in a
                           score); ``mse_debiased``, ``mse_stderr``: MSE minus the reference's
                           noise, and its standard error
time_ms                    the backend's per-frame render time, ms (without any bake)
bake_ms                    one-off precomputation time, ms (0 when there is none)
width, height              pixels
settings                   the backend's resolved settings, JSON
reference_spp              samples per pixel of the reference
reference_rel_stderr       relative standard error of the reference for this AOV
reference_non_finite       non-finite values the reference replaced by 0 in this AOV (biased
                           pixels; `gipipe gate` fails a row where it is above 0)
gipipe_version             version that wrote the row
resolved                   ``true`` when the reference's noise moves the error by under 10 %
                           (MSE: mse_stderr < 0.1 mse_debiased, inherited by RMSE/PSNR; band
                           metrics: noise_band < 0.1 error); empty for noise rows
noise_band                 relmse/smape/ssim/flip/leak rows: |metric vs reference 1 - metric
                           vs reference 2| (empty elsewhere)
schema                     `SCHEMA` of the file (3 adds ``frame`` and the flicker rows; 2 adds
                           region ``surfaces``, the debiased MSE rows, noise_band and this
                           column; 1 had none of them)
reference_materials        ``diffuse`` or ``principled``: the materials of the reference the row
                           was scored against (`gipipe.scoring.score`, Materials)
frame                      a shot's frame label (``f0003``, `gipipe.shot.frame_label`), or the
                           shot's aggregates over its frames: ``mean`` and ``worst``; flicker
                           rows (metrics ``flicker``, ``flicker_floor``) carry the later frame
                           of their pair, or ``shot`` for the whole shot; empty for a stage that
                           is not a shot (schema 3)
=========================  ====================================================================
=======
Every column, its unit and meaning: docs/scoring.md, "`metrics.csv`" (`COLUMNS` is the file's
header; tests/test_metrics_file.py checks that page's table against it).

Files are written atomically (`gipipe.io.atomic`), the settings table first. Reading validates the
header: an unknown or a missing column is an error naming the file, and so is a ``settings_id``
the table does not hold. A file of schema 1 to 3 (``settings`` inline, no table) still reads.
The settings table, ``DIR/settings.json`` beside ``DIR/metrics.csv`` (``NAME.settings.json``
beside any other ``NAME.csv``, so gate baselines can share a folder), is
``{"schema": 4, "settings": {settings_id: {field: value}}}`` with one entry per distinct
settings of the rows; a ``settings_id`` is the first 12 hex digits of the SHA-256 of the
settings' JSON text, so equal settings get the same id in every run.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from pathlib import Path

from gipipe.errors import GipipeError
from gipipe.io.atomic import write_json, write_text

# The file's columns, in this order.
COLUMNS = ("stage", "backend", "preset", "aov", "region", "metric", "value", "time_ms", "bake_ms",
           "width", "height", "settings_id", "reference_spp", "reference_rel_stderr",
           "gipipe_version", "resolved", "noise_band", "schema", "reference_materials",
           "reference_non_finite", "frame")
# The columns of a row in memory: the file's and ``settings`` (JSON text), which the file keeps
# in its settings table (schema 4) and schemas 1 to 3 kept inline.
ROW_COLUMNS = COLUMNS[:COLUMNS.index("settings_id") + 1] + ("settings",) + \
    COLUMNS[COLUMNS.index("settings_id") + 1:]
KEY = ("stage", "backend", "preset", "aov", "region", "frame", "metric")   # metric last
# Key columns a file of an older schema may lack (read as empty: a single frame).
OPTIONAL_KEY = ("frame",)
# The numeric columns, by type: how a row's cells are written and parsed back (and the
# dtypes `gipipe.io.dataframe` gives them).
FLOAT_COLUMNS = ("value", "time_ms", "bake_ms", "reference_rel_stderr", "noise_band")
INT_COLUMNS = ("width", "height", "reference_spp", "schema", "reference_non_finite")
SCHEMA = 4   # metrics.csv schema version, written on every row (docs/scoring.md)
SETTINGS_ID_DIGITS = 12   # hex digits of a settings_id: 48 bits, and the writer refuses a clash
# Labels of the frame column beyond a frame's own (`gipipe.shot.frame_label`): a shot's aggregate
# rows over its frames, and its whole-shot flicker rows; the region flicker rows are measured over.
FRAME_AGGREGATES = ("mean", "worst")
SHOT_FRAME = "shot"
FLICKER_REGION = "surfaces"   # flicker is measured where the GI is (the region of rankings)


class MetricsFileError(GipipeError):
    """A metrics CSV that cannot be read: missing file, bad header, bad value (exit code 2)."""


def row_key(row: dict) -> tuple[str, ...]:
    """The row's identity; a missing or empty optional column (``frame``) is ""."""
    return tuple(str(row[c]) if c not in OPTIONAL_KEY else str(row.get(c) or "") for c in KEY)


def settings_path(path: str | os.PathLike) -> Path:
    """The settings table of a metrics CSV: ``settings.json`` beside ``metrics.csv``,
    ``NAME.settings.json`` beside any other ``NAME.csv``."""
    path = Path(path)
    return path.with_name("settings.json" if path.name == "metrics.csv"
                          else f"{path.stem}.settings.json")


def settings_id(settings: str) -> str:
    """The key of one settings JSON text in the settings table."""
    return hashlib.sha256(settings.encode()).hexdigest()[:SETTINGS_ID_DIGITS]


def _settings_table(rows) -> dict[str, object]:
    """settings_id -> the settings (parsed JSON; text that is not JSON, or that would not be
    written back identically, is kept as a JSON string)."""
    table: dict[str, object] = {}
    texts: dict[str, str] = {}
    for row in rows:
        text = row.get("settings")
        if not text:
            continue
        key = settings_id(text)
        if key in texts:
            if texts[key] != text:
                raise ValueError(f"settings_id {key} clashes for two settings: {text!r}")
            continue
        texts[key] = text
        try:
            parsed = json.loads(text)
        except json.JSONDecodeError:
            parsed = None
        table[key] = parsed if isinstance(parsed, dict) and \
            json.dumps(parsed, sort_keys=True) == text else text
    return table


def cell(value) -> str:
    """One CSV cell of gipipe's files: empty for None, true/false for a bool, a float as
    ``repr`` (the shortest text that reads back to the same float), anything else as str."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(float(value)) if isinstance(value, float) else str(value)


def _format(column: str, value) -> str:
    if value is None or value == "":
        return ""
    if column == "resolved":
        return "true" if value else "false"
    if column in FLOAT_COLUMNS:
        return repr(float(value))  # shortest text that reads back to the same float
    return str(value)


def format_rows(rows) -> str:
    """The CSV text of rows (dicts over `ROW_COLUMNS`): ``settings`` written as its
    ``settings_id``, the settings themselves go to the settings table (`write_metrics`)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        unknown = set(row) - set(ROW_COLUMNS)
        if unknown:
            raise ValueError(f"unknown metrics column(s): {', '.join(sorted(unknown))}")
        row = {**row, "settings_id": settings_id(row["settings"]) if row.get("settings")
               else None}
        writer.writerow({c: _format(c, row.get(c, SCHEMA if c == "schema" else None))
                         for c in COLUMNS})
    return buffer.getvalue()


def write_metrics(path: str | os.PathLike, rows) -> Path:
    """Write rows (dicts over `ROW_COLUMNS`; missing ones left empty) atomically, sorted by
    key, and their settings table (`settings_path`) before them, so a reader never finds a
    ``settings_id`` the table lacks."""
    rows = sorted(rows, key=row_key)
    write_json(settings_path(path), {"schema": SCHEMA, "settings": _settings_table(rows)})
    write_text(path, format_rows(rows))
    return Path(path)


def _parse(path, line: int, column: str, text: str):
    if column == "resolved":
        if text in ("", "true", "false"):
            return None if text == "" else text == "true"
        raise MetricsFileError(f"{path}:{line}: resolved={text!r}: expected true, false or empty")
    if text == "" and column != "value":
        return None
    try:
        if column in FLOAT_COLUMNS:
            return float(text)  # 'nan' and 'inf' parse; the gate rejects them
        if column in INT_COLUMNS:
            return int(text)
    except ValueError:
        raise MetricsFileError(f"{path}:{line}: {column}={text!r} is not a number") from None
    return text


def _read_settings_table(path: Path) -> dict[str, str]:
    """settings_id -> settings JSON text, from the settings table of the metrics CSV
    ``path``; `MetricsFileError` naming the table when it is absent or malformed."""
    table_path = settings_path(path)
    try:
        data = json.loads(table_path.read_text())
    except FileNotFoundError:
        raise MetricsFileError(f"{table_path}: not found: {path.name} (schema {SCHEMA}) keeps "
                               "its settings there") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MetricsFileError(f"{table_path}: cannot read: {exc.__class__.__name__}: "
                               f"{exc}") from None
    table = data.get("settings") if isinstance(data, dict) else None
    if not isinstance(table, dict):
        raise MetricsFileError(f"{table_path}: expected {{\"schema\": {SCHEMA}, \"settings\": "
                               "{settings_id: settings}}")
    return {key: value if isinstance(value, str) else json.dumps(value, sort_keys=True)
            for key, value in table.items()}


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """Rows of a metrics CSV with typed values and ``settings`` joined back from the settings
    table (a schema 1 to 3 file has it inline); `MetricsFileError` for anything malformed."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MetricsFileError(f"{path}: cannot read: {exc.__class__.__name__}: {exc}") from None
    reader = csv.DictReader(io.StringIO(text))
    try:
        header = reader.fieldnames or []
    except csv.Error as exc:
        raise MetricsFileError(f"{path}: not a CSV file ({exc})") from None
    unknown = [c for c in header if c not in ROW_COLUMNS]
    missing = [c for c in KEY + ("value",) if c not in header and c not in OPTIONAL_KEY]
    if unknown:
        raise MetricsFileError(f"{path}: unknown column(s) {', '.join(unknown)}; "
                               f"valid: {', '.join(COLUMNS)}")
    if missing:
        raise MetricsFileError(f"{path}: missing column(s) {', '.join(missing)}")
    table = _read_settings_table(path) if "settings_id" in header else {}
    rows, seen = [], set()
    try:
        for line, raw in enumerate(reader, start=2):
            if None in raw or any(v is None for v in raw.values()):
                raise MetricsFileError(f"{path}:{line}: wrong number of fields")
            row = {c: _parse(path, line, c, raw[c]) for c in header}
            if "settings_id" in row:
                if row["settings_id"] is not None and row["settings_id"] not in table:
                    raise MetricsFileError(f"{path}:{line}: settings_id={row['settings_id']} is "
                                           f"not in {settings_path(path).name}")
                row["settings"] = table.get(row["settings_id"])
            key = row_key(row)
            if key in seen:
                raise MetricsFileError(f"{path}:{line}: duplicate row "
                                       f"{'/'.join(k for k in key if k)}")
            seen.add(key)
            rows.append(row)
    except csv.Error as exc:
        raise MetricsFileError(f"{path}: malformed CSV ({exc})") from None
    return rows
