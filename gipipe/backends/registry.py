"""An explicit registry: a plain dict of built-in backends plus the ``gipipe.backends`` entry points.

Built-ins are imported lazily by module path, so ``import gipipe`` and ``gipipe info`` never
import moderngl or Mitsuba.
"""
from __future__ import annotations

import importlib
import importlib.util
from importlib.metadata import entry_points
from typing import TYPE_CHECKING

from gipipe.errors import BackendUnavailable, GipipeError

if TYPE_CHECKING:   # annotations only: `gipipe.backends.base` sits above the registry
    from gipipe.backends.base import Backend

BUILTIN_BACKENDS: dict[str, str] = {
    "raster": "gipipe.backends.gl.raster:RasterBackend",
    "ssao": "gipipe.backends.gl.ssao:SSAOBackend",
    "ssdo": "gipipe.backends.gl.ssdo:SSDOBackend",
    "gtao": "gipipe.backends.gl.gtao:GTAOBackend",
    "hbao": "gipipe.backends.gl.hbao:HBAOBackend",
    "bake": "gipipe.backends.mitsuba.bake:BakeBackend",
    "probes": "gipipe.backends.gl.probes:ProbesBackend",
    "reference": "gipipe.backends.mitsuba.reference:ReferenceBackend",
}

_instances: dict[str, "Backend"] = {}


def _third_party() -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group="gipipe.backends")}


def available_backends() -> dict[str, str]:
    """Name -> ``module:Class`` of every known backend whose module exists."""
    found = {}
    for name, target in {**BUILTIN_BACKENDS, **_third_party()}.items():
        module = target.split(":")[0]
        if importlib.util.find_spec(module) is not None:
            found[name] = target
    return found


def get_backend(name: str) -> Backend:
    """The backend instance called ``name``; an error listing the valid names otherwise."""
    if name in _instances:
        return _instances[name]
    targets = available_backends()
    if name not in targets:
        raise GipipeError(f"unknown backend {name!r}; available: {', '.join(sorted(targets))}")
    module_name, class_name = targets[name].split(":")
    backend = getattr(importlib.import_module(module_name), class_name)()
    _instances[name] = backend
    return backend


def geometry_backend(needs=("depth", "emission")) -> Backend:
    """The first backend (in registry order) that renders the camera's geometry AOVs ``needs``
    and can run here. Such a backend declares ``geometry_aovs`` and implements
    ``render_geometry(scene) -> RenderResult``: ``depth`` (h, w) view depth in world units,
    +inf where the camera sees nothing; ``normal`` (h, w, 3) view-space unit normals;
    ``emission`` as the AOV contract. `BackendUnavailable` naming why when there is none."""
    reasons = []
    for name in available_backends():
        backend = get_backend(name)
        if not set(needs) <= set(getattr(backend, "geometry_aovs", ())):
            continue
        try:
            backend.check_available()
        except BackendUnavailable as exc:
            reasons.append(f"{name}: {exc}")
            continue
        return backend
    raise BackendUnavailable("; ".join(reasons) or
                             f"no registered backend renders {', '.join(needs)}")


def is_monte_carlo(backend) -> bool:
    """Whether a backend's image is a Monte Carlo estimate (the Mitsuba ray tracers: reference,
    bake), whose seed `--seed` changes; the GL backends are deterministic images."""
    return type(backend).__module__.startswith("gipipe.backends.mitsuba")
