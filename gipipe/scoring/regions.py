"""The pixel regions a score measures besides ``all``, from the exact geometry of a stage's
camera: ``surfaces`` (pixels that see geometry which emits nothing) and the view depth the
``edges`` band is drawn around (`gipipe.scoring.metrics.edge_band`, `EDGE_BAND_PX` wide). Below
`gipipe.scoring.score` and `gipipe.scoring.temporal`, which both measure over them; the masks a
score keeps are written by `gipipe.io.regions`.
"""
from __future__ import annotations

import logging

import numpy as np

from gipipe.backends.registry import geometry_backend
from gipipe.errors import BackendUnavailable

log = logging.getLogger("gipipe")

EDGE_BAND_PX = 3                # halos and missing senders live within a few pixels of silhouettes


def geometry_regions(scene) -> tuple[np.ndarray, np.ndarray] | None:
    """((h, w) view depth, +inf on the background; (h, w) bool surfaces) from the geometry AOVs
    of a backend that renders them (`gipipe.backends.registry.geometry_backend`), or None when
    none can run here (only ``all`` pixels are scored then, and a note says so). Surfaces:
    pixels that see geometry which emits nothing: no background, no emitter, no light shape
    (emitting geometry in the AOV contract)."""
    try:
        geometry = geometry_backend(("depth", "emission")).render_geometry(scene)
    except (ImportError, BackendUnavailable) as exc:
        log.warning("no geometry AOVs for the edge band and surfaces (%s); scoring 'all' "
                    "pixels only", exc)
        return None
    depth = geometry.aovs["depth"].data.astype(np.float64)
    covered = np.isfinite(depth)
    return depth, covered & ~np.any(geometry.aovs["emission"].data > 0, axis=-1)


def depth_for_edges(scene) -> np.ndarray | None:
    """(h, w) view depth, +inf on the background (`geometry_regions`), or None without one."""
    found = geometry_regions(scene)
    return None if found is None else found[0]
