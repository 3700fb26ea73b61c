"""The metrics table as a pandas DataFrame (the ``pandas`` extra), for notebooks.

Columns keep `gipipe.io.csv`'s names and get the types they mean: the key columns (stage,
backend, preset, aov, region, metric) ``category``; ``value``, ``time_ms``, ``bake_ms``,
``reference_rel_stderr`` (and any other float column) ``float64`` with NaN where the CSV cell is
empty; ``width``, ``height``, ``reference_spp`` nullable ``Int64``; ``resolved`` nullable
``boolean``; ``settings`` (joined back from the settings table, JSON text), ``settings_id``
and ``gipipe_version`` ``string``. The file is read and validated by
`gipipe.io.csv.read_metrics`, so a malformed one is the same one-line error.
"""
from __future__ import annotations

import os
from pathlib import Path

from gipipe.errors import GipipeError
from gipipe.io import csv as metrics_csv


def read_metrics_frame(path: str | os.PathLike):
    """``path``: a score/sweep output folder (its metrics.csv) or a metrics CSV. Returns a
    `pandas.DataFrame`, one row per CSV row, in file order."""
    try:
        import pandas as pd
    except ImportError as exc:
        raise GipipeError("gipipe.read_metrics needs pandas: pip install 'gipipe[pandas]'") \
            from exc
    path = Path(path)
    if path.is_dir():
        path = path / "metrics.csv"
    rows = metrics_csv.read_metrics(path)
    columns = [c for c in metrics_csv.ROW_COLUMNS if any(c in r for r in rows)] if rows else \
        list(metrics_csv.ROW_COLUMNS)
    frame = pd.DataFrame({c: [r.get(c) for r in rows] for c in columns})
    # The CSV module's own lists of numeric columns: one owner of which column is which type.
    floats, ints = metrics_csv.FLOAT_COLUMNS, metrics_csv.INT_COLUMNS
    for column in columns:
        if column in metrics_csv.KEY:
            dtype = "category"
        elif column == "resolved":
            dtype = "boolean"
        elif column in floats:
            dtype = "float64"
        elif column in ints:
            dtype = "Int64"
        else:
            dtype = "string"
        frame[column] = frame[column].astype(dtype)
    return frame
