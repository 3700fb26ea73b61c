"""``DIR/<stage>/regions.exr`` (a shot's frame: ``regions_<frame>.exr``): the region masks a
score measured over (`gipipe.scoring.regions`), one 0/1 layer per region (``surfaces``, ``edges``,
``dark``, ...) and the edge band's width in ``gipipe:edge_band_px``. The folder gate and tune
read them back rather than rendering the geometry again.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gipipe.io.exr import read_layers, write_layers
from gipipe.io.outputs import safe_name

FILE = "regions.exr"


def regions_file(out: Path, stage: str, frame: str | None = None) -> Path:
    """``DIR/<stage>/regions.exr``; a shot's frame: ``DIR/<stage>/regions_<frame>.exr``."""
    name = FILE if frame is None else f"regions_{safe_name(frame)}.exr"
    return Path(out) / safe_name(stage) / name


def write_regions(out: Path, stage: str, frame: str | None, regions: dict,
                  edge_band_px: int) -> None:
    """The masks of ``regions`` (name -> (h, w) bool, None for ``all``) as 0/1 layers; nothing
    when there is no mask but ``all``."""
    masks = {k: v.astype(np.float32) for k, v in regions.items() if v is not None}
    if masks:
        write_layers(regions_file(out, stage, frame), masks,
                     {"gipipe:edge_band_px": str(edge_band_px)})


def read_regions(out: Path, stage: str, frame: str | None = None) -> dict:
    """The region masks `write_regions` left in a score folder ({"all": None} and whatever it
    holds; only ``all`` when it holds none)."""
    regions = {"all": None}
    path = regions_file(out, stage, frame)
    if path.exists():
        layers, _ = read_layers(path)
        regions.update({k: v > 0.5 for k, v in layers.items()})
    return regions
