"""Content-addressed cache of reference renders: scoring twice never renders the reference twice.

Key = `gipipe.jobs.job_key` of the scene's content (`Scene.digest()`: geometry, materials,
lights, camera, stage settings), the reference settings that change pixels (everything but the
cache folder), the effect plan and the Mitsuba version (it adds the code versions: gipipe and
each backend's declared ``code_version``, here `REFERENCE_VERSION`). Entries are
``<dir>/reference/<key[:2]>/<key>.exr`` (the AOVs and their variances, via `gipipe.io.exr`) with
a ``.json`` beside it (units, metadata, log, timings), both written atomically.

Folder: the ``cache_dir`` setting (CLI ``--cache DIR``), else ``$GIPIPE_CACHE``, else
``~/.cache/gipipe``; ``off`` (or ``none``) disables caching.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from gipipe.io.aovs import variance_layer
from gipipe.io.atomic import write_json
from gipipe.io.exr import read_layers, write_layers
from gipipe.jobs import job_key

DISABLED = ("off", "none", "false", "0")


def cache_root(setting: str = "") -> Path | None:
    """The cache folder for a ``cache_dir`` setting value, or None when caching is off."""
    value = (setting or os.environ.get("GIPIPE_CACHE", "")).strip()
    if value.lower() in DISABLED:
        return None
    return Path(value).expanduser() if value else Path("~/.cache/gipipe").expanduser()


# Bump when the reference's output changes for the same inputs (2: light shapes occlude AO,
# the AOV contract's conventions in gipipe/backends/base.py; 3: the camera-relative Mitsuba
# frame of gipipe/backends/mitsuba/translate.py, AO near the camera no longer lifted by the
# ray offset's absolute term; 4: ray offsets also bounded by the hit triangle's vertex rounding,
# shadow rays 1e-3 of their length short of a light, gipipe/backends/mitsuba/rays.py; 5: the
# power heuristic in its overflow-free form, no NaN from light samples that graze a rect light,
# and Scene.digest over every record field; 6: the pixel_sampling setting, "centre" for every
# reference gipipe score renders; "box" renders the same pixels as 5; 7: normal maps shade
# with gipipe_normalmap, whose diffuse light does not depend on the view, normalmap.py; 8: no
# ray through a crease leaks, Embree's robust mode and secondary rays leaving from their
# arriving segment, gipipe/backends/mitsuba/rays.py; 9: lights of zero power left out, an
# emitting mesh's textures read at its own st, partial opacity rendered, translate.py; 10:
# whether a scene has cut-out or partially opaque surfaces is asked of that scene, not answered
# from an earlier scene whose id it reused, cutouts.py).
REFERENCE_VERSION = 10


def cache_key(scene, settings, plan) -> str:
    """`gipipe.jobs.job_key` of the module doc's inputs (it adds the code versions)."""
    try:
        import mitsuba
        mitsuba_version = mitsuba.__version__
    except Exception:  # pragma: no cover - the backend is unavailable then anyway
        mitsuba_version = "?"
    values = {k: v for k, v in settings.to_dict().items() if k != "cache_dir"}
    return job_key(kind="reference-cache", scene=scene.digest(), settings=values,
                   aovs=list(plan.aovs), mitsuba=mitsuba_version)


def _paths(root: Path, key: str) -> tuple[Path, Path]:
    folder = root / "reference" / key[:2]
    return folder / f"{key}.exr", folder / f"{key}.json"


def load(root: Path, key: str) -> dict | None:
    """{"aovs": {name: (data, variance, unit)}, "metadata", "log", "timings_ms"} or None."""

    exr, meta = _paths(root, key)
    if not (exr.exists() and meta.exists()):
        return None
    try:
        info = json.loads(meta.read_text())
        layers, _ = read_layers(exr)
    except (OSError, ValueError):
        return None  # a damaged entry is a miss; it is rewritten
    aovs = {}
    for name, unit in info["units"].items():
        if name not in layers:
            return None
        aovs[name] = (layers[name], layers.get(variance_layer(name)), unit)
    return {"aovs": aovs, "metadata": info["metadata"], "log": info["log"],
            "timings_ms": info["timings_ms"]}


def store(root: Path, key: str, result) -> Path:
    """Write a `RenderResult` under ``key``; returns the EXR path."""

    exr, meta = _paths(root, key)
    layers: dict[str, np.ndarray] = {}
    for name, aov in result.aovs.items():
        layers[name] = aov.data
        if aov.variance is not None:
            layers[variance_layer(name)] = aov.variance
    write_layers(exr, layers, {"gipipe:cache_key": key})
    write_json(meta, {"units": {n: a.unit for n, a in result.aovs.items()},
                      "metadata": result.metadata, "log": result.log,
                      "timings_ms": result.timings_ms})
    return exr
