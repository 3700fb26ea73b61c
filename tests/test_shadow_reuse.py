"""Static shadow maps rendered once per shot (`gipipe.backends.gl.shadow_cache`).

A light's maps are kept under a digest of what draws them (the casters, the views, the map
size), so a shot whose light and casters stay put renders them once and every later frame,
backend and preset asking for the same maps reuses them, with images bit-identical to a fresh
render; a moving caster or light changes the digest and is rendered again. Tiny frames and
64-texel maps: these tests count renders and compare images, they time nothing.
"""
from __future__ import annotations

import numpy as np
import pytest

import gipipe  # noqa: F401  (before anything that may import drjit)
from gipipe.errors import GipipeError
from gipipe.scene import load_stage
from gipipe.shot import animates_shadows

pytest.importorskip("moderngl")

from conftest import ROOT, registered_backends, stage_text  # noqa: E402

from gipipe.backends.gl import shadow_cache  # noqa: E402
from gipipe.backends.registry import get_backend  # noqa: E402
from gipipe.render import render_scene  # noqa: E402

STAGES = ROOT / "stages"
SMALL = (16, 12)
MAPS = {"frames": 1, "warmup": 0, "shadow_map_size": 64, "shadow_samples": 1}


@pytest.fixture(autouse=True)
def fresh_cache():
    shadow_cache.clear()
    yield
    shadow_cache.clear()


def frame(path, time, resolution=SMALL):
    return load_stage(path, time=time, resolution=resolution)


def raster(scene, **overrides):
    backend = get_backend("raster")
    return render_scene(scene, "raster",
                        settings=backend.settings_for("default", scene, **{**MAPS, **overrides}))


def shadowed_lights(scene) -> int:
    return sum(light.type != "dome" for light in scene.lights)


def assert_same_images(a, b, label=""):
    assert set(a.aovs) == set(b.aovs), label
    for name in a.aovs:
        assert np.array_equal(a.aovs[name].data, b.aovs[name].data), f"{label} {name}"


def test_a_static_shot_renders_its_shadow_maps_once():
    """hallway_walk's camera walks, its four lights and the hallway stay: 16 frames render
    each light's maps once and reuse them 15 times; every frame reports the maps' one-off
    cost (as first rendered) apart from its per-frame cost."""
    path = STAGES / "hallway_walk.usda"
    results = [raster(frame(path, t)) for t in range(16)]
    n = shadowed_lights(frame(path, 0))
    assert n == 4
    assert [r.metadata["shadow_maps"] for r in results] == \
        [{"rendered": n, "reused": 0}] + [{"rendered": 0, "reused": n}] * 15
    assert shadow_cache.counts == {"rendered": n, "reused": 15 * n}
    once = results[0].timings_ms["static_shadow_maps"]
    assert once > 0
    for r in results:
        assert r.timings_ms["static_shadow_maps"] == once
        assert r.bake_ms == once and r.frame_ms == pytest.approx(r.time_ms - once)
        assert "shadow_maps" not in r.timings_ms


def test_reused_maps_give_the_images_of_a_fresh_render(monkeypatch):
    """Frame 9 of the walk from maps frame 0 rendered, from maps rendered for it alone, and
    with the cache off (each view drawn into one shared strip): bit-identical."""
    path = STAGES / "hallway_walk.usda"
    raster(frame(path, 0))
    reused = raster(frame(path, 9))
    assert reused.metadata["shadow_maps"]["rendered"] == 0
    shadow_cache.clear()
    fresh = raster(frame(path, 9))
    assert fresh.metadata["shadow_maps"]["reused"] == 0
    assert_same_images(reused, fresh, "reused vs fresh")
    monkeypatch.setenv(shadow_cache.BUDGET_ENV, "0")
    shadow_cache.clear()
    uncached = raster(frame(path, 9))
    assert shadow_cache.kept_bytes() == 0 and shadow_cache.counts["reused"] == 0
    assert_same_images(uncached, fresh, "cache off vs fresh")


def test_a_moving_occluder_is_rendered_every_frame():
    """moving_occluder.usda: the occluder moves, so no frame reuses another's maps; the maps
    are then a per-frame cost (pass ``shadow_maps``, not one-off), and a frame rendered after
    the others equals one rendered alone."""
    path = STAGES / "moving_occluder.usda"
    results = [raster(frame(path, t)) for t in range(4)]
    n = shadowed_lights(frame(path, 0))
    assert all(r.metadata["shadow_maps"] == {"rendered": n, "reused": 0} for r in results)
    for r in results:
        assert "static_shadow_maps" not in r.timings_ms and r.timings_ms["shadow_maps"] > 0
        assert r.bake_ms == 0 and r.frame_ms == r.time_ms
    # The shadow moved: reusing frame 0's maps would have drawn it in the wrong place.
    assert not np.array_equal(results[0].aovs["direct"].data, results[3].aovs["direct"].data)
    shadow_cache.clear()
    assert_same_images(results[3], raster(frame(path, 3)), "frame 3")


MOVING_LIGHT = """
def Mesh "Floor"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-4, 0, 4), (4, 0, 4), (4, 0, -4), (-4, 0, -4)]
}
def Cube "Box"
{
    double size = 1
    double3 xformOp:translate = (0, 1, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def SphereLight "Bulb"
{
    float inputs:intensity = 50
    float inputs:radius = 0.1
    double3 xformOp:translate.timeSamples = {0: (-1, 3, 0), 3: (1, 3, 0)}
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
"""
RANGE = 'defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "Y"\n' \
        '    startTimeCode = 0\n    endTimeCode = 3'


def test_a_moving_light_is_rendered_every_frame(tmp_path):
    """A light moving over a static box (a stage authored here): never reused."""
    path = tmp_path / "moving_light.usda"
    path.write_text(stage_text(MOVING_LIGHT, meta=RANGE).replace(
        "double3 xformOp:translate = (0, 0, 10)", "double3 xformOp:translate = (0, 2, 10)"))
    results = [raster(frame(path, t)) for t in range(4)]
    assert [r.metadata["shadow_maps"] for r in results] == [{"rendered": 1, "reused": 0}] * 4
    assert all("shadow_maps" in r.timings_ms for r in results)


def test_what_animates_shadows(tmp_path):
    """A camera path alone leaves the maps; a moving occluder or light does not."""
    from gipipe.scene import open_stage

    assert not animates_shadows(open_stage(STAGES / "hallway_walk.usda"))
    assert animates_shadows(open_stage(STAGES / "moving_occluder.usda"))
    path = tmp_path / "moving_light.usda"
    path.write_text(stage_text(MOVING_LIGHT, meta=RANGE))
    assert animates_shadows(open_stage(path))
    still = tmp_path / "still_light.usda"
    still.write_text(stage_text(MOVING_LIGHT.replace(
        "double3 xformOp:translate.timeSamples = {0: (-1, 3, 0), 3: (1, 3, 0)}",
        "double3 xformOp:translate = (0, 3, 0)"), meta=RANGE))
    assert not animates_shadows(open_stage(still))
    assert not load_stage(still, time=1).animates_shadows


def shares_raster_maps(cls) -> bool:
    """A backend whose light is raster's (`shade_direct`): it schedules the static map pass."""
    from gipipe.scene.effects import EffectPlan

    backend = cls()
    scene = frame(STAGES / "cornell_box.usda", None)
    schedule = backend.schedule(scene, backend.settings_for("default", scene),
                                EffectPlan(frozenset(backend.effects), "authored")) or ()
    return cls.name != "raster" and "static_shadow_maps" in schedule


@pytest.mark.parametrize("name", registered_backends(shares_raster_maps))
def test_backends_reuse_raster_maps_of_the_same_settings(name):
    """raster at its default settings renders the Cornell box's maps; every backend that
    lights with raster's pass (same map settings) reuses them and gives the images it gives
    alone."""
    path = STAGES / "cornell_box.usda"
    scene = frame(path, None, (16, 16))
    backend = get_backend(name)
    settings = backend.settings_for("default", scene, frames=1, warmup=0)
    alone = render_scene(scene, name, settings=settings)
    assert alone.metadata["shadow_maps"]["rendered"] >= 1
    shadow_cache.clear()
    render_scene(scene, "raster", settings=get_backend("raster").settings_for(
        "default", scene, frames=1, warmup=0))
    shared = render_scene(frame(path, None, (16, 16)), name, settings=settings)
    assert shared.metadata["shadow_maps"] == {"rendered": 0, "reused": 1}
    assert_same_images(shared, alone, name)


def test_the_cache_stays_within_its_budget(monkeypatch):
    """A budget for two of hallway_walk's four lights' maps: never more is kept, and the
    images are those of an unbounded cache."""
    path = STAGES / "hallway_walk.usda"
    unbounded = raster(frame(path, 2))
    one_light = 6 * 64 * 64 * 4
    monkeypatch.setenv(shadow_cache.BUDGET_ENV, str(2.5 * one_light / 2 ** 20))
    shadow_cache.clear()
    for t in (0, 1, 2):
        bounded = raster(frame(path, t))
        assert 0 < shadow_cache.kept_bytes() <= 2.5 * one_light
    assert_same_images(bounded, unbounded, "bounded")


@pytest.mark.parametrize("text", ["lots", "-1", "nan"])
def test_a_bad_budget_is_named_before_any_work(monkeypatch, cli, text):
    monkeypatch.setenv(shadow_cache.BUDGET_ENV, text)
    with pytest.raises(GipipeError, match=shadow_cache.BUDGET_ENV):
        shadow_cache.budget_bytes()
    code, out, err = cli("render", str(STAGES / "cornell_box.usda"), "--backend", "raster",
                         "--out", "/nonexistent/never-written")
    assert code == 2 and len(err.strip().splitlines()) == 1 and shadow_cache.BUDGET_ENV in err
