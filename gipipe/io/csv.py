"""The tidy metrics table: one row per (stage, backend, preset, aov, region, metric).

=========================  ====================================================================
column                     meaning
=========================  ====================================================================
stage                      stage name (file stem)
backend, preset            who produced the image (``reference-noise``: the reference against
                           an independent render of itself, its noise floor)
aov                        ``ao``, ``direct``, ``indirect``, ``emission``, ``beauty``
region                     ``all`` pixels, ``surfaces`` (no background, emitter or light shape),
                           ``edges`` (a band around depth discontinuities), or ``dark`` (the
                           ``leak`` rows: surfaces the reference sees dark, `gipipe.metrics`)
metric, value              see `gipipe.metrics` (value is a float; never NaN/Inf in a score);
                           ``mse_debiased``, ``mse_stderr``: MSE minus the reference's noise,
                           and its standard error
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
                           was scored against (`gipipe.score`, Materials)
frame                      a shot's frame label (``f0003``, `gipipe.shot.frame_label`), or the
                           shot's aggregates over its frames: ``mean`` and ``worst``; flicker
                           rows (metrics ``flicker``, ``flicker_floor``) carry the later frame
                           of their pair, or ``shot`` for the whole shot; empty for a stage that
                           is not a shot (schema 3)
=========================  ====================================================================

Files are written atomically (`gipipe.io.atomic`). Reading validates the header: an unknown or
a missing column is an error naming the file.
"""
from __future__ import annotations

import csv
import io
import os
from pathlib import Path

from gipipe.errors import GipipeError
from gipipe.io.atomic import write_text

COLUMNS = ("stage", "backend", "preset", "aov", "region", "metric", "value", "time_ms", "bake_ms",
           "width", "height", "settings", "reference_spp", "reference_rel_stderr",
           "gipipe_version", "resolved", "noise_band", "schema", "reference_materials",
           "reference_non_finite", "frame")
KEY = ("stage", "backend", "preset", "aov", "region", "frame", "metric")   # metric last
# Key columns a file of an older schema may lack (read as empty: a single frame).
OPTIONAL_KEY = ("frame",)
_FLOATS = ("value", "time_ms", "bake_ms", "reference_rel_stderr", "noise_band")
_INTS = ("width", "height", "reference_spp", "schema", "reference_non_finite")
SCHEMA = 3   # metrics.csv schema version, written on every row (docs/scoring.md)


class MetricsFileError(GipipeError):
    """A metrics CSV that cannot be read: missing file, bad header, bad value (exit code 2)."""


def row_key(row: dict) -> tuple[str, ...]:
    """The row's identity; a missing or empty optional column (``frame``) is ""."""
    return tuple(str(row[c]) if c not in OPTIONAL_KEY else str(row.get(c) or "") for c in KEY)


def _format(column: str, value) -> str:
    if value is None or value == "":
        return ""
    if column == "resolved":
        return "true" if value else "false"
    if column in _FLOATS:
        return repr(float(value))  # shortest text that reads back to the same float
    return str(value)


def format_rows(rows) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        unknown = set(row) - set(COLUMNS)
        if unknown:
            raise ValueError(f"unknown metrics column(s): {', '.join(sorted(unknown))}")
        writer.writerow({c: _format(c, row.get(c, SCHEMA if c == "schema" else None))
                         for c in COLUMNS})
    return buffer.getvalue()


def write_metrics(path: str | os.PathLike, rows) -> Path:
    """Write rows (dicts over `COLUMNS`; missing ones left empty) atomically, sorted by key."""
    rows = sorted(rows, key=row_key)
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
        if column in _FLOATS:
            return float(text)  # 'nan' and 'inf' parse; the gate rejects them
        if column in _INTS:
            return int(text)
    except ValueError:
        raise MetricsFileError(f"{path}:{line}: {column}={text!r} is not a number") from None
    return text


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """Rows of a metrics CSV with typed values; `MetricsFileError` for anything malformed."""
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
    unknown = [c for c in header if c not in COLUMNS]
    missing = [c for c in KEY + ("value",) if c not in header and c not in OPTIONAL_KEY]
    if unknown:
        raise MetricsFileError(f"{path}: unknown column(s) {', '.join(unknown)}; "
                               f"valid: {', '.join(COLUMNS)}")
    if missing:
        raise MetricsFileError(f"{path}: missing column(s) {', '.join(missing)}")
    rows, seen = [], set()
    try:
        for line, raw in enumerate(reader, start=2):
            if None in raw or any(v is None for v in raw.values()):
                raise MetricsFileError(f"{path}:{line}: wrong number of fields")
            row = {c: _parse(path, line, c, raw[c]) for c in header}
            key = row_key(row)
            if key in seen:
                raise MetricsFileError(f"{path}:{line}: duplicate row "
                                       f"{'/'.join(k for k in key if k)}")
            seen.add(key)
            rows.append(row)
    except csv.Error as exc:
        raise MetricsFileError(f"{path}: malformed CSV ({exc})") from None
    return rows
