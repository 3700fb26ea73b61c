"""The hard-case suite (stages/hard/): every backend that loads stays finite and bounded
on every case, and the cases with a known answer get it.

Bounds asserted for every backend x stage: every AOV (and its variance) finite; AO in [0, 1];
radiance AOVs >= 0; images of the camera's resolution. Renders use each backend's cheapest
preset with fewer samples still (`FAST`): these tests check stability, not accuracy; accuracy
is what docs/hard-cases.md (scripts/hard_cases_table.py) measures.
"""
from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (before mitsuba)
from gipipe.backends.base import SCALAR_AOVS
from gipipe.backends.registry import available_backends, get_backend
from gipipe.errors import BackendUnavailable
from gipipe.render import render_scene
from gipipe.scene import load_stage

ROOT = Path(__file__).resolve().parents[1]
HARD = ROOT / "stages" / "hard"
sys.path.insert(0, str(ROOT / "stages"))
import hard_cases  # noqa: E402
from conftest import registered_backends  # noqa: E402

STAGES = sorted(hard_cases.BUILDERS)
# Cheapest settings per backend (preset, overrides); unknown backends run their "default".
FAST = {
    "reference": ("preview", {"spp": 4, "bounces": 3, "cache_dir": "off"}),
    "bake": ("low", {"ao_samples": 64, "light_samples": 8, "indirect_samples": 8, "frames": 1}),
    "raster": ("low", {"frames": 1, "warmup": 0}),
    "ssao": ("low", {"frames": 1, "warmup": 0}),
    "ssdo": ("low", {"frames": 1, "warmup": 0}),
    "gtao": ("low", {"frames": 1, "warmup": 0}),
    "probes": ("low", {"rays": 32, "light_samples": 2, "bounces": 2, "frames": 1,
                       "warmup": 0}),
}


def _loadable() -> tuple[list[str], dict[str, str]]:
    ok, missing = [], {}
    for name in sorted(available_backends()):
        try:
            get_backend(name).check_available()
            ok.append(name)
        except BackendUnavailable as exc:
            missing[name] = str(exc)
        except Exception as exc:  # a backend still being written may fail to import
            missing[name] = f"{type(exc).__name__}: {exc}"
    return ok, missing


BACKENDS, MISSING = _loadable()


@functools.lru_cache(maxsize=None)
def scene(stage: str):
    return load_stage(HARD / f"{stage}.usda")


@functools.lru_cache(maxsize=None)
def render(stage: str, backend: str):
    preset, overrides = FAST.get(backend, ("default", {}))
    return render_scene(scene(stage), backend, preset, **overrides)


def test_committed_stages_are_what_the_builders_write(tmp_path):
    """stages/hard/ is generated: regenerate with `python stages/build.py` when this fails."""
    written = hard_cases.build_hard_cases(tmp_path)
    assert sorted(p.name for p in written) == sorted(p.name for p in HARD.glob("*.usda"))
    for path in written:
        assert path.read_text() == (HARD / path.name).read_text(), f"{path.name} is stale"


@pytest.mark.parametrize("stage", STAGES)
def test_stage_documents_what_it_stresses(stage):
    from pxr import Sdf

    doc = Sdf.Layer.FindOrOpen(str(HARD / f"{stage}.usda")).documentation
    assert doc.startswith("Stresses: ") and "\nExpected: " in doc
    w, h = scene(stage).camera.resolution
    assert 64 <= w <= 96 and 64 <= h <= 96 or (w, h) == (96, 72)


def test_degenerate_input_is_repaired_with_warnings():
    warnings = " ".join(scene("degenerate").warnings)
    assert "zero-area triangle" in warnings
    assert "NaN normal" in warnings
    tri = scene("degenerate").triangles()
    assert np.all(np.isfinite(tri.normals))
    assert np.allclose(np.linalg.norm(tri.normals, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("stage", STAGES)
def test_backend_stays_finite_and_bounded(stage, backend):
    result = render(stage, backend)
    w, h = scene(stage).camera.resolution
    assert result.aovs, f"{backend} produced nothing on {stage}"
    for name, aov in result.aovs.items():
        where = f"{backend} on {stage}: {name}"
        assert aov.data.shape[:2] == (h, w), where
        assert np.all(np.isfinite(aov.data)), f"{where} has NaN/Inf"
        if aov.variance is not None:
            assert np.all(np.isfinite(aov.variance)) and aov.variance.min() >= 0, where
        if name in SCALAR_AOVS:
            assert aov.data.min() >= 0.0 and aov.data.max() <= 1.0, \
                f"{where} outside [0, 1]: [{aov.data.min()}, {aov.data.max()}]"
        else:
            assert aov.data.min() >= 0.0, f"{where} negative: {aov.data.min()}"


# ---- cases with a known answer ---------------------------------------------------------------

def _need(backend: str):
    if backend not in BACKENDS:
        pytest.skip(f"{backend} does not load here: {MISSING.get(backend, 'not registered')}")


@pytest.mark.parametrize("stage", ["grazing", "halos"])
def test_reference_sees_no_occlusion_where_there_is_none(stage):
    """A lone plane, and a wall whose floater is 3 radii away: the reference AO is exactly 1."""
    _need("reference")
    ao = render(stage, "reference").aovs["ao"].data
    assert ao.min() == 1.0


@pytest.mark.parametrize("backend", registered_backends(lambda b: "direct" in b.effects))
def test_black_albedo_reflects_nothing(backend):
    _need(backend)
    result = render("albedo_black", backend)
    for name in ("direct", "indirect"):
        if name in result.aovs:
            assert result.aovs[name].data.max() <= 1e-6, f"{backend}: {name} on black walls"


def test_grazing_plane_direct_light_is_analytic():
    """direct = albedo / pi * (E cos 45 deg + pi L_sky) on the plane (0.5, E 3, L 0.5)."""
    _need("raster")
    expected = 0.5 / np.pi * (3.0 * np.cos(np.radians(45.0)) + np.pi * 0.5)
    direct = render("grazing", "raster").aovs["direct"].data[..., 1]
    plane = direct[direct > 0]
    assert plane.size > 0.3 * direct.size
    assert np.median(plane) == pytest.approx(expected, rel=0.01)


def test_fireflies_show_in_the_reference_variance():
    """At 64 spp the 1 mm emitter's indirect keeps a relative standard error near 1 (measured
    0.97; it barely falls with spp, the mark of a heavy tail), 5x that of the Cornell box lit by
    its 0.46 x 0.38 ceiling quad (0.19, falling as 1/sqrt(spp)). The variance must say so."""
    _need("reference")
    from gipipe.backends.mitsuba.reference import relative_standard_error

    def rse(stage):
        aov = render_scene(scene(stage), "reference", "preview", spp=64, bounces=3,
                           cache_dir="off").aovs["indirect"]
        return relative_standard_error(aov.data, aov.variance)

    assert rse("fireflies") > 3 * rse("scale_tiny")


def test_white_furnace_reference_is_close_to_one():
    """Albedo 1 under a dome of 1: every pixel's radiance is 1, minus the light still bouncing
    after the 3 bounces the fast settings trace (a few per cent here, never more than 1)."""
    _need("reference")
    result = render("white_furnace", "reference")
    beauty = result.aovs["beauty"].data
    emission = result.aovs["emission"].data if "emission" in result.aovs else 0.0
    mean = float(np.mean(beauty - emission))
    assert 0.85 <= mean <= 1.02, mean


def test_no_backend_was_left_out():
    """Report (not fail) which registered backends could not be tested here."""
    if MISSING:
        pytest.skip("not covered: " + "; ".join(f"{k}: {v}" for k, v in MISSING.items()))
