"""What the reference's ray casts ask of a Mitsuba scene (`gipipe.backends.mitsuba.cutouts`):
whether it has pass-through surfaces, and whether any is partially opaque. The answer belongs
to the scene asked about, also after other scenes have been freed in the same process (a freed
scene's id is reused by the next one, so an answer kept by id went to the wrong scene)."""
from __future__ import annotations

import gc

import pytest

mi = pytest.importorskip("mitsuba")

from gipipe.backends.mitsuba.translate import set_variant  # noqa: E402


def _scene(bsdf: dict):
    return mi.load_dict({"type": "scene", "card": {"type": "rectangle", "bsdf": bsdf}})


def test_each_scene_gets_its_own_answer_while_scenes_come_and_go():
    set_variant("llvm_ad_rgb")
    from gipipe.backends.mitsuba import presence  # noqa: F401 (registers the plugin)
    from gipipe.backends.mitsuba.cutouts import has_cutouts, has_partial_opacity

    diffuse = {"type": "diffuse"}
    partial = {"type": "gipipe_presence", "opacity": {"type": "uniform", "value": 0.5},
               "bsdf": diffuse}
    cutout = {"type": "mask", "opacity": 0.0, "bsdf": diffuse}
    ids = set()
    for _ in range(40):   # enough frees for CPython to hand a freed scene's id to a new one
        for bsdf, cuts, partly in ((partial, True, True), (diffuse, False, False),
                                   (cutout, True, False)):
            scene = _scene(bsdf)
            ids.add(id(scene))
            assert has_cutouts(scene) is cuts
            assert has_partial_opacity(scene) is partly
            del scene
            gc.collect()
    assert len(ids) < 120, "no id was reused, so the test did not exercise reuse"
