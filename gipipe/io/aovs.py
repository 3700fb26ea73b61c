"""The AOV EXR layout of an output folder: ``DIR/<stage>/<backend>/<preset>/aovs.exr``
(`FILE`) holds one layer per AOV (``ao``, ``direct``, ...) and, where the renderer estimated
it, the per-pixel variance of that AOV's mean in a layer ``<aov>_var`` (`variance_layer`);
the EXR metadata carries ``gipipe:*`` keys (`gipipe.render.write_result`). The same
``<aov>_var`` convention names the variance layers of the reference cache and the lightmap
bake's files. Pixels are read and written by `gipipe.io.exr`.
"""
from __future__ import annotations

FILE = "aovs.exr"
VARIANCE_SUFFIX = "_var"


def variance_layer(name: str) -> str:
    """The layer holding the variance of layer ``name``: ``<name>_var``."""
    return f"{name}{VARIANCE_SUFFIX}"


def is_variance_layer(name: str) -> bool:
    return name.endswith(VARIANCE_SUFFIX)
