"""Shadow maps kept between renders: one render of a static light's maps serves a whole shot.

A shadow map depends on the light's views, the casters' geometry and the map size only, never
on the camera, the frame's time code or the lookup settings (PCF taps, biases). The direct
light of every GL backend (`gipipe.backends.gl.lighting.shade_direct`) keys each light's maps
on a digest of exactly those inputs and keeps them here, so the next frame of a shot whose
light and casters did not move, and every backend and preset asking for the same maps, reuses
them: the images are bit-identical to a fresh render (tests/test_shadow_reuse.py). A light or
caster that moves changes the digest: its maps are rendered again.

The cache is per process (the GL context is: `gipipe.backends.gl.context.get_context`) and
bounded by bytes, least recently used first out: ``GIPIPE_SHADOW_CACHE_MB`` (default
`DEFAULT_BUDGET_MB`; 0 turns reuse off). A Dask worker keeps its own: the frames a worker
renders share its maps, another worker renders them once for itself.

Timing: a render that draws the maps times them itself (`ShadowMaps.ms`: the median of the
frames that drew them, the first, which compiles shaders, left out when there are more);
a render that reuses them reports that figure, as the bake reports its lightmaps' cost.
Within one render (warm-up and timed frames, one `PassTimer`) the maps it drew are drawn again
every frame, so its own timings stay those of a render without the cache.
"""
from __future__ import annotations

import math
import os
import statistics
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

from gipipe.errors import GipipeError

# 512 MiB: the maps of five area lights at raster's default settings (4 cube maps of 1024^2
# texels each, 6 x 4 MiB per cube map), or 80 lights at its low preset.
DEFAULT_BUDGET_MB = 512


BUDGET_ENV = "GIPIPE_SHADOW_CACHE_MB"


def budget_bytes() -> int:
    """The cache's bound in bytes: ``$GIPIPE_SHADOW_CACHE_MB`` megabytes (>= 0; 0 keeps
    nothing), else `DEFAULT_BUDGET_MB`; a value that is not such a number is an error naming
    it (``gipipe`` checks it before any work)."""
    text = os.environ.get(BUDGET_ENV)
    if text is None or not text.strip():
        return DEFAULT_BUDGET_MB * 2 ** 20
    try:
        megabytes = float(text)
    except ValueError:
        megabytes = math.nan
    if not (math.isfinite(megabytes) and megabytes >= 0):
        raise GipipeError(f"{BUDGET_ENV}={text!r}: expected megabytes >= 0 (0 turns shadow-map "
                          f"reuse off), e.g. {DEFAULT_BUDGET_MB}")
    return int(megabytes * 2 ** 20)


@dataclass(eq=False)
class ShadowMaps:
    """One light's maps: ``atlases`` (one depth strip per shadow view, in the order of
    `lighting.shadow_views`), ``nbytes`` their size, ``samples`` the ms of each render that drew
    them, ``owner`` a weak reference to the `PassTimer` of the render that drew them (None:
    drawn untimed)."""

    key: str
    atlases: list
    nbytes: int
    samples: list = field(default_factory=list)
    owner: object = None

    @property
    def ms(self) -> float:
        """What drawing them costs: the median of the renders after the first (shader
        compilation), or the first when it is the only one."""
        return float(statistics.median(self.samples[1:] or self.samples)) if self.samples \
            else 0.0

    def drawn_by(self, timer) -> bool:
        """Whether ``timer``'s render drew these maps (it draws them again each frame)."""
        return timer is not None and self.owner is not None and self.owner() is timer

    def release(self) -> None:
        for atlas in self.atlases:
            atlas.release()
        self.atlases = []


_entries: "OrderedDict[str, ShadowMaps]" = OrderedDict()
# Lights whose maps each render drew or reused, over the process (tests count them).
counts = {"rendered": 0, "reused": 0}


def lookup(key: str) -> ShadowMaps | None:
    """The maps stored under ``key`` (now the most recently used), or None."""
    entry = _entries.get(key)
    if entry is not None:
        _entries.move_to_end(key)
    return entry


def fits(nbytes: int) -> bool:
    """Whether maps of ``nbytes`` may be kept at all (not larger than the whole budget)."""
    return 0 < nbytes <= budget_bytes()


def store(entry: ShadowMaps, timer=None) -> ShadowMaps:
    """Keep ``entry`` (drawn by ``timer``'s render), dropping the least recently used maps
    until the budget holds it. Returns it."""
    entry.owner = None if timer is None else weakref.ref(timer)
    old = _entries.pop(entry.key, None)
    if old is not None and old is not entry:
        old.release()
    budget = budget_bytes()
    while _entries and sum(e.nbytes for e in _entries.values()) + entry.nbytes > budget:
        _entries.popitem(last=False)[1].release()
    _entries[entry.key] = entry
    return entry


def clear() -> None:
    """Drop every kept map (their GL textures are released) and zero `counts`."""
    while _entries:
        _entries.popitem()[1].release()
    counts.update(rendered=0, reused=0)


def kept_bytes() -> int:
    """Bytes of the maps kept now."""
    return sum(e.nbytes for e in _entries.values())
