"""Declared passes (gipipe/backends/passes.py): the resolver runs only what the plan's AOVs read.

The graph checks are on hand-built declarations; the backend checks render every registered
backend that declares passes, with the real moderngl (llvmpipe) at 16 x 16, and compare the
passes it timed with the ones the resolver picked.
"""
from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from conftest import registered_backends
from gipipe.backends.base import Backend
from gipipe.backends.passes import Pass, PassGraph, PassGraphError
from gipipe.backends.registry import get_backend
from gipipe.scene.effects import EFFECTS, EffectPlan
from gipipe.scene import load_stage

ROOT = Path(__file__).resolve().parents[1]
FAST = {"frames": 1, "warmup": 0}   # one frame: which passes run, not how long they take
# A backend's one-off precomputation kept small (the passes that run do not depend on it): the
# probes' bake at its high preset is 1728 probes x 1024 rays, 80 s here.
CHEAP = {"probes": {"rays": 16, "light_samples": 1, "bounces": 1}}


def declares_passes(cls) -> bool:
    return cls.passes is not Backend.passes


DECLARING = registered_backends(declares_passes)


def plans(effects):
    """Every non-empty subset of ``effects``, as an authored plan."""
    ordered = [e for e in EFFECTS if e in effects]
    for size in range(1, len(ordered) + 1):
        for subset in itertools.combinations(ordered, size):
            yield EffectPlan(frozenset(subset), "authored")


@pytest.fixture(scope="module")
def scene():
    pytest.importorskip("moderngl")
    return load_stage(ROOT / "stages" / "cornell_box.usda", resolution=(16, 16))


# --------------------------------------------------------------------------------------------
# The resolver, on declarations written here
# --------------------------------------------------------------------------------------------

def chain(*extra: Pass) -> list[Pass]:
    return [Pass("gbuffer", writes=("depth", "normal")),
            Pass("ao", reads=("depth", "normal"), writes=("raw",)),
            Pass("blur", reads=("raw", "depth"), writes=("ao",)), *extra]


def test_a_pass_whose_outputs_nobody_reads_is_not_run():
    graph = PassGraph("test", chain(Pass("debug", reads=("raw",), writes=("heat_map",))),
                      {"ao": ("ao",)})
    assert graph.schedule(["ao"]) == ("gbuffer", "ao", "blur")
    # Read by an output, it runs, after what it reads.
    graph = PassGraph("test", chain(Pass("debug", reads=("raw",), writes=("heat_map",))),
                      {"ao": ("ao",), "debug": ("heat_map",)})
    assert graph.schedule(["debug"]) == ("gbuffer", "ao", "debug")
    assert graph.schedule(["ao", "debug"]) == ("gbuffer", "ao", "blur", "debug")


def test_passes_run_in_dependency_order_whatever_the_declaration_order():
    graph = PassGraph("test", list(reversed(chain())), {"ao": ("ao",)})
    assert graph.schedule(["ao"]) == ("gbuffer", "ao", "blur")


def test_a_missing_input_is_an_error_naming_the_pass():
    with pytest.raises(PassGraphError, match=r"test: pass 'blur' reads raw.*no pass writes"):
        PassGraph("test", [Pass("gbuffer", writes=("depth",)),
                           Pass("blur", reads=("raw", "depth"), writes=("ao",))], {"ao": ("ao",)})
    with pytest.raises(PassGraphError, match=r"AOV 'beauty' reads direct"):
        PassGraph("test", chain(), {"ao": ("ao",), "beauty": ("direct",)})


def test_a_cycle_is_an_error_naming_the_pass():
    with pytest.raises(PassGraphError, match=r"test: pass '(ao|blur)' depends on itself "
                                             r"\((ao -> blur -> ao|blur -> ao -> blur)\)"):
        PassGraph("test", [Pass("ao", reads=("blurred",), writes=("raw",)),
                           Pass("blur", reads=("raw",), writes=("blurred",))], {"ao": ("raw",)})


def test_a_resource_written_twice_or_an_undeclared_aov_is_an_error():
    with pytest.raises(PassGraphError, match=r"pass 'upsample' writes 'ao', which pass 'blur'"):
        PassGraph("test", chain(Pass("upsample", reads=("raw",), writes=("ao",))),
                  {"ao": ("ao",)})
    with pytest.raises(PassGraphError, match=r"no output declared for AOV\(s\) beauty"):
        PassGraph("test", chain(), {"ao": ("ao",)}).schedule(["ao", "beauty"])


# --------------------------------------------------------------------------------------------
# Every backend that declares passes
# --------------------------------------------------------------------------------------------

def test_every_gl_backend_declares_its_passes():
    gl = registered_backends(lambda cls: cls.__module__.startswith("gipipe.backends.gl."))
    assert gl and set(gl) <= set(DECLARING)


@pytest.mark.parametrize("name", DECLARING)
def test_the_passes_that_run_are_those_the_resolver_picks(name, scene):
    """Every non-empty subset of the backend's effects (default settings), and every preset with
    all its effects and with AO alone: the timed passes are exactly the schedule, in order."""
    backend = get_backend(name)
    cases = [("default", plan) for plan in plans(backend.effects)]
    for preset in backend.presets:
        cases.append((preset, EffectPlan(frozenset(backend.effects), "authored")))
        if "ao" in backend.effects and len(backend.effects) > 1:
            cases.append((preset, EffectPlan(frozenset({"ao"}), "authored")))
    for preset, plan in cases:
        settings = backend.settings_for(preset, scene, **FAST, **CHEAP.get(name, {}))
        expected = backend.schedule(scene, settings, plan)
        result = backend.render(scene, settings, plan)
        label = f"{name}/{preset} {sorted(plan.requested)}"
        assert tuple(result.timings_ms) == expected, label
        assert set(result.aovs) >= set(plan.aovs), label
        if "frames" in settings.names():   # one shape in every backend's metadata
            assert result.metadata["frames"] == {"timed": settings.frames,
                                                 "warmup": getattr(settings, "warmup", 0)}, label


@pytest.mark.parametrize("name", registered_backends(
    lambda cls: declares_passes(cls) and "ao" in cls.effects))
def test_an_ao_only_plan_runs_no_direct_light(name, scene):
    """In every preset: a method with its own passes (ssdo's thesis) follows the plan too."""
    backend = get_backend(name)
    for preset in backend.presets:
        result = backend.render(scene, backend.settings_for(preset, scene, **FAST),
                                EffectPlan(frozenset({"ao"}), "authored"))
        assert set(result.aovs) == {"ao"}, preset
        assert "ao" in result.timings_ms, preset
        assert not {"shadow", "direct"} & set(result.timings_ms), preset
        if preset == "default":   # (the thesis' composition brings its AO to full resolution)
            assert "composite" not in result.timings_ms
