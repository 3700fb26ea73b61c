"""Settings that declare themselves (gipipe/backends/base.py, `setting`), in every backend.

Each field's one declaration (type, unit, range or choices, doc) must give: validation that
names the setting, the value and the range; coercion of ``--set`` strings; the stage attributes
``gipipe:<backend>:<camelCase>``, where a broken one is exit 2 with one line naming the file,
the prim and the attribute; and docs/settings.md, which must be what the declarations give.
"""
from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

from gipipe.backends.base import (AOV_UNITS, Backend, RenderResult, Settings, ao_radius_setting,
                                  camel_case, resolve_ao_radius, setting, settings_markdown)
from gipipe.backends.registry import get_backend
from gipipe.scene.effects import EffectPlan
from gipipe.errors import GipipeError, SettingsError, StageError
from gipipe.scene import load_stage

from conftest import registered_backends
from test_bad_input import assert_refused, quad

ROOT = Path(__file__).resolve().parents[1]
BACKENDS = registered_backends()


def declared(name: str):
    """(field, declaration) of backend ``name``'s declared fields."""
    settings = get_backend(name).Settings
    fields = {f.name: f for f in dataclasses.fields(settings)}
    return [(fields[n], d) for n, d in settings.declarations().items()]


def outside(declaration) -> list:
    """Values just outside a declared range (none where the range is unbounded there)."""
    r = declaration.range
    values = []
    if math.isfinite(r.low):
        values.append(r.low if r.low_open else r.low - 1)
    if math.isfinite(r.high):
        values.append(r.high if r.high_open else r.high + 1)
    return values


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_field_is_declared_with_a_doc(backend):
    settings = get_backend(backend).Settings
    missing = [f.name for f in dataclasses.fields(settings)
               if f.name not in settings.declarations()]
    assert not missing, f"{backend}: fields without a setting() declaration: {missing}"
    for f, d in declared(backend):
        assert d.doc and "\n" not in d.doc, f"{backend}.{f.name}: needs a one-line doc"
        assert d.range is None or isinstance(f.default, (int, float))


@pytest.mark.parametrize("backend", BACKENDS)
def test_values_out_of_range_or_choices_name_setting_value_and_range(backend):
    settings = get_backend(backend).Settings
    checked = 0
    for f, d in declared(backend):
        if d.range is not None:
            for value in outside(d) + [math.nan]:
                if f.type in (int, "int") and isinstance(value, float) and not value.is_integer():
                    continue
                value = int(value) if f.type in (int, "int") else float(value)
                with pytest.raises(SettingsError) as caught:
                    settings.from_dict({f.name: value})
                message = str(caught.value)
                assert f"{f.name}={value!r}" in message and d.range.text in message, message
                checked += 1
        if d.choices is not None:
            with pytest.raises(SettingsError, match=re.escape(
                    f"{f.name}='nonsense' is not one of {', '.join(d.choices)}")):
                settings.from_dict({f.name: "nonsense"})
            checked += 1
        wrong = "many" if f.type in (int, float, bool, "int", "float", "bool") else 7
        with pytest.raises(SettingsError, match=f"setting {f.name}="):
            settings.from_dict({f.name: wrong})
    assert checked, f"{backend} declares no range or choices"


@pytest.mark.parametrize("backend", BACKENDS)
def test_set_strings_are_coerced_and_every_preset_round_trips(backend):
    impl = get_backend(backend)
    for preset in impl.presets:
        settings = impl.settings_for(preset)
        strings = {k: str(v) for k, v in settings.to_dict().items()}
        assert type(settings).from_dict(strings) == settings      # what --set KEY=VALUE gives
        assert type(settings).from_dict(settings.to_dict()) == settings
        assert impl.preset_name(settings) == preset


def render_settings(**attributes) -> str:
    lines = "\n".join(f"    custom uniform {kind} {name} = {value}"
                      for name, (kind, value) in attributes.items())
    return f'def RenderSettings "Settings"\n{{\n{lines}\n}}\n'


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_backend_reads_its_stage_attributes(usda, backend):
    """A declared field authored as gipipe:<backend>:<camelCase> reaches the settings."""
    impl = get_backend(backend)
    default = impl.settings_for("default")
    f, d = next((f, d) for f, d in declared(backend)
                if d.stage and d.range is not None and f.type in (int, "int"))
    value = int(d.range.low) + 1 if int(d.range.low) + 1 != f.default else int(d.range.low)
    if d.range.high < value:
        value = int(d.range.low)
    attribute = f"gipipe:{backend}:{camel_case(f.name)}"
    path = usda(quad() + render_settings(**{attribute: ("int", value)}))
    settings = impl.settings_for("default", load_stage(path))
    assert getattr(settings, f.name) == value != getattr(default, f.name)


BROKEN = {
    # attribute, USD type, value, what the one line must also say
    "unknown_setting": ("gipipe:gtao:slicez", "int", 3, "gipipe:gtao:slices"),
    "unknown_namespace": ("gipipe:typo:foo", "int", 1, "for the backends"),
    "unknown_own_name": ("gipipe:ao:radiuz", "float", 1.0, "gipipe:ao:radius"),
    "out_of_range": ("gipipe:gtao:slices", "int", 999, "slices=999 is outside [1, 32]"),
    "raster_out_of_range": ("gipipe:raster:shadowMapSize", "int", 1,
                            "shadow_map_size=1 is outside [16, 8192]"),
    "wrong_type": ("gipipe:ssao:samples", "string", '"many"', "samples='many' is not a int"),
    "bad_choice": ("gipipe:ssao:method", "token", '"hbao"', "is not one of"),
    "not_from_the_stage": ("gipipe:bake:outputDir", "string", '"/tmp"', "unknown attribute"),
    "snake_case_name": ("gipipe:raster:shadow_map_size", "int", 512, "shadowMapSize"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_stage_attribute_is_one_line_naming_file_prim_and_attribute(usda, cli, tmp_path,
                                                                            case):
    attribute, kind, value, message = BROKEN[case]
    path = usda(quad() + render_settings(**{attribute: (kind, value)}))
    # Rendered with raster whatever the attribute's backend: every gipipe:* attribute of the
    # stage is checked, so a typo never loads without a word.
    assert_refused(cli("render", path, "--backend", "raster", "--resolution", "8x8",
                       "--out", tmp_path / "out"),
                   f"{path}:/World/Settings", attribute, message)
    assert not (tmp_path / "out").exists()


def test_stage_errors_are_stage_errors_in_the_library(usda):
    path = usda(quad() + render_settings(**{"gipipe:gtao:slices": ("int", 0)}))
    with pytest.raises(StageError, match="gipipe:gtao:slices: slices=0 is outside"):
        get_backend("ssao").settings_for("default", load_stage(path))


def test_docs_settings_md_is_what_the_declarations_give():
    committed = (ROOT / "docs" / "settings.md").read_text()
    assert committed == settings_markdown(), (
        "docs/settings.md is out of date: run scripts/settings_table.py")
    for backend in BACKENDS:
        assert f"\n## {backend}\n" in committed


# --------------------------------------------------------------------------------------------
# Backend.render, the template every backend runs through
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class _ConstantSettings(Settings):
    value: float = setting(0.5, range="[0, 2]", doc="the AO every pixel gets (above 1: NaN)")
    radius: float = ao_radius_setting()


class _ConstantBackend(Backend):
    """Writes a constant AO image and records what the template handed it."""

    name = "constant"
    Settings = _ConstantSettings
    presets = {"default": {}, "half": {"value": 0.5}, "dark": {"value": 0.1}}
    effects = frozenset({"ao"})

    def __init__(self):
        self.calls = []

    def _render(self, scene, settings, plan, *, ao_radius: float) -> RenderResult:
        self.calls.append((plan.requested, ao_radius))
        result = RenderResult(self.name, "", settings)
        value = math.nan if settings.value > 1 else settings.value
        result.add("ao", np.full((2, 3), value, np.float32))
        return result


@pytest.fixture(scope="module")
def plane():
    return load_stage(ROOT / "stages" / "lone_plane.usda", resolution=(4, 4))


def test_render_prunes_the_plan_resolves_the_radius_stamps_units_and_names_the_preset(plane):
    backend = _ConstantBackend()
    everything = EffectPlan(frozenset({"ao", "direct", "emission"}), "authored")
    result = backend.render(plane, backend.settings_for("dark"), everything)
    assert backend.calls == [(frozenset({"ao"}), plane.ao_radius)]   # radius 0 = the stage's
    assert result.aovs["ao"].unit == AOV_UNITS["ao"] == "1"
    assert result.preset == "dark"
    # Equal settings from two presets keep the name they were asked by; built by hand, the
    # first preset they match.
    assert backend.render(plane, backend.settings_for("half"), everything).preset == "half"
    assert backend.render(plane, _ConstantSettings(value=0.1), everything).preset == "dark"
    assert backend.render(plane, _ConstantSettings(value=0.3), everything).preset == "custom"
    backend.render(plane, backend.settings_for("default", radius=2.5), everything)
    assert backend.calls[-1][1] == 2.5


def test_render_runs_nothing_for_an_empty_plan_and_refuses_non_finite_aovs(plane):
    backend = _ConstantBackend()
    nothing = backend.render(plane, backend.settings_for(),
                             EffectPlan(frozenset({"direct"}), "authored"))
    assert nothing.aovs == {} and backend.calls == []
    with pytest.raises(GipipeError, match="6 non-finite value"):
        backend.render(plane, backend.settings_for(value=2.0),
                       EffectPlan(frozenset({"ao"}), "authored"))


def test_ao_radius_resolution_is_one_rule():
    assert resolve_ao_radius(0.0, 0.7) == 0.7 and resolve_ao_radius(0.2, 0.7) == 0.2
    with pytest.raises(SettingsError, match="not a positive length"):
        resolve_ao_radius(0.0, 0.0)


def test_a_tuned_field_declares_values_its_range_and_choices_allow():
    """``tune=`` is checked where it is declared: two values or more, each within the range
    or choices; ``True`` is every value a flag or a choice field allows; ``cost`` needs it."""
    assert setting(False, doc="d", tune=True).metadata["gipipe.setting"].tune == (False, True)
    kinds = setting("a", doc="d", choices=("a", "b", "c"), tune=True)
    assert kinds.metadata["gipipe.setting"].tune == ("a", "b", "c")
    grid = setting(2, doc="d", range="[1, 8]", tune=(1, 2, 4), cost=True)
    assert grid.metadata["gipipe.setting"].tune == (1, 2, 4)
    assert grid.metadata["gipipe.setting"].cost
    for bad in ({"range": "[1, 8]", "tune": (1, 16)}, {"range": "(0, 1]", "tune": (0.0, 0.5)},
                {"choices": ("a", "b"), "tune": ("a", "z")}, {"range": "[1, 8]", "tune": (2,)},
                {"range": "[1, 8]", "cost": True}):
        with pytest.raises(ValueError, match="tune"):
            setting(2, doc="d", **bad)


ROLES = ("ao_radius", "preset", "seed", "spp", "cache", "pixel_sampling")


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_role_names_one_field_the_pipeline_reads_and_sets(backend):
    """What the pipeline reads or sets by role (the reference's spp, a Monte Carlo seed, a
    cache folder) is declared on the field, not probed for by name."""
    settings = get_backend(backend).Settings()
    for role in ROLES:
        holders = [n for n, d in settings.declarations().items() if d.role == role]
        assert len(holders) <= 1, f"{backend}: {role} declared on {holders}"
        if holders:
            assert settings.role_value(role) == getattr(settings, holders[0])
    if settings.field_with_role("seed"):
        changed = settings.replace_role("seed", 7)
        assert changed.role_value("seed") == 7 and type(changed) is type(settings)
    assert _ConstantSettings().role_value("spp", "none") == "none"
    with pytest.raises(SettingsError, match="no cache setting"):
        _ConstantSettings().replace_role("cache", "off")


def test_only_the_template_resolves_the_ao_radius():
    """`Backend.render` resolves the AO radius once (`Backend.ao_radius`) and hands it to
    `_render`; no backend module applies the rule again."""
    root = Path(__file__).resolve().parents[1] / "gipipe"
    again = sorted(str(p.relative_to(root)) for p in root.rglob("*.py")
                   if p.name != "base.py" and "resolve_ao_radius" in p.read_text())
    assert not again, f"resolve_ao_radius called outside backends/base.py: {again}"
