"""``DIR/pareto.csv``: what accuracy costs in time, one row per (stage, backend, preset, aov,
metric) point of `gipipe sweep` (docs/scoring.md, "`pareto.csv`").

    stage, backend, preset, aov, metric   the point (the reference's ladder: backend
                        ``reference``, preset ``spp<N>``, `spp_label`)
    time_ms, error      per-frame time (without a bake) and the metric's value
    on_front            ``true`` when no other point of its (stage, aov, metric) is at least as
                        fast and as accurate, and strictly better in one
    flicker             a shot's whole-shot flicker (its error the mean over frames); empty
                        for a single frame
    bake_ms             the one-off bake; empty when there is none

`pareto_points` derives the rows from metrics.csv rows (so a report of a plain score folder
has them too), `write_pareto` writes them (atomically, floats as ``repr``) and `read_pareto`
reads them back; a missing column or a non-number is a `GipipeError` naming the file.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from gipipe.errors import GipipeError
from gipipe.io.atomic import write_text
from gipipe.io.csv import FLICKER_REGION, SHOT_FRAME
from gipipe.io.outputs import NOISE_BACKEND, REFERENCE

FILE = "pareto.csv"
PARETO_COLUMNS = ("stage", "backend", "preset", "aov", "metric", "time_ms", "error", "on_front",
                  "flicker", "bake_ms")
# A pareto.csv written before shots has no flicker, one written before bakes were plotted no
# bake_ms.
PARETO_REQUIRED = PARETO_COLUMNS[:-2]
# Metrics the front is computed for (lower is better).
PARETO_METRICS = ("mse", "rmse", "relmse", "smape", "flip_ldr", "flip_hdr")


def spp_label(spp: int) -> str:
    """The preset name of the reference rendered at ``spp`` samples per pixel: ``spp<N>``."""
    return f"spp{spp}"


def pareto_points(rows: list[dict]) -> list[dict]:
    """pareto.csv rows from metrics rows (region ``all``), with ``on_front`` set. A shot
    gives one point per run: the mean over its frames (rows with frame ``mean``), with
    ``flicker`` = the whole shot's flicker of that AOV (`gipipe.io.csv.SHOT_FRAME` row; None
    where the shot has none: the reference). A single frame's ``flicker`` is None."""
    flicker = {(r["stage"], r["backend"], r["preset"], r["aov"]): r["value"] for r in rows
               if r.get("frame") == SHOT_FRAME and r["metric"] == "flicker"
               and r["region"] == FLICKER_REGION}
    points = []
    for r in rows:
        if r["region"] != "all" or r["metric"] not in PARETO_METRICS:
            continue
        if r.get("frame") not in (None, "", "mean"):
            continue
        time_ms = r.get("time_ms")
        if time_ms is None or not math.isfinite(time_ms) or time_ms <= 0:
            continue
        backend, preset = r["backend"], r["preset"]
        if backend == NOISE_BACKEND:  # the reference at its full spp against itself
            backend, preset = REFERENCE, spp_label(r["reference_spp"])
        shot_flicker = flicker.get((r["stage"], r["backend"], r["preset"], r["aov"])) \
            if r.get("frame") == "mean" else None
        bake_ms = r.get("bake_ms")
        points.append({"stage": r["stage"], "backend": backend, "preset": preset,
                       "aov": r["aov"], "metric": r["metric"], "time_ms": float(time_ms),
                       "error": float(r["value"]), "on_front": False,
                       "flicker": None if shot_flicker is None else float(shot_flicker),
                       "bake_ms": float(bake_ms) if bake_ms and math.isfinite(bake_ms) and
                       bake_ms > 0 else None})
    groups: dict[tuple, list[dict]] = {}
    for p in points:
        groups.setdefault((p["stage"], p["aov"], p["metric"]), []).append(p)
    for group in groups.values():
        for p in group:
            p["on_front"] = not any(
                q is not p and q["time_ms"] <= p["time_ms"] and q["error"] <= p["error"]
                and (q["time_ms"] < p["time_ms"] or q["error"] < p["error"]) for q in group)
    return sorted(points, key=lambda p: (p["stage"], p["aov"], p["metric"], p["backend"],
                                         p["time_ms"]))


def write_pareto(path: Path, points: list[dict]) -> Path:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=PARETO_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for p in points:
        flicker, bake_ms = p.get("flicker"), p.get("bake_ms")
        writer.writerow({**p, "time_ms": repr(p["time_ms"]), "error": repr(p["error"]),
                         "on_front": "true" if p["on_front"] else "false",
                         "flicker": "" if flicker is None else repr(flicker),
                         "bake_ms": "" if bake_ms is None else repr(bake_ms)})
    write_text(path, buffer.getvalue())
    return path


def parse_spp(preset: str) -> int | None:
    """The N of a reference ladder preset ``spp<N>`` (`spp_label`); None for any other preset."""
    return int(preset[3:]) if preset.startswith("spp") and preset[3:].isdigit() else None


def read_pareto(path: Path) -> list[dict]:
    """pareto.csv's points (numbers parsed, ``on_front`` a bool, empty ``flicker``/``bake_ms``
    None); empty when the file is absent."""
    if not path.exists():
        return []
    try:
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            missing = [c for c in PARETO_REQUIRED if c not in (reader.fieldnames or [])]
            if missing:
                raise GipipeError(f"{path}: missing column(s) {', '.join(missing)}")
            points = []
            for line, p in enumerate(reader, start=2):
                try:
                    flicker, bake_ms = p.get("flicker") or None, p.get("bake_ms") or None
                    points.append({**p, "time_ms": float(p["time_ms"]),
                                   "error": float(p["error"]), "on_front": p["on_front"] == "true",
                                   "flicker": None if flicker is None else float(flicker),
                                   "bake_ms": None if bake_ms is None else float(bake_ms)})
                except (TypeError, ValueError):
                    raise GipipeError(f"{path}:{line}: time_ms/error/flicker/bake_ms is not a "
                                      f"number") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise GipipeError(f"{path}: cannot read: {exc}") from None
    return points
