"""Effect plans: authored (gipipe:effects) or inferred with the reason that decided each effect."""
from __future__ import annotations

import pytest

from gipipe.scene.effects import EFFECTS, EffectPlan, infer_effects, parse_effects
from gipipe.errors import StageError
from gipipe.scene import load_stage

FLOOR = """
def Mesh "Floor" (prepend apiSchemas = ["MaterialBindingAPI"])
{{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-5, 0, 5), (5, 0, 5), (5, 0, -5), (-5, 0, -5)]
    uniform token subdivisionScheme = "none"
    {binding}
}}
"""
GLOW = """
def Material "Glow"
{
    token outputs:surface.connect = </World/Glow/S.outputs:surface>
    def Shader "S"
    {
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:emissiveColor = (1, 1, 1)
        token outputs:surface
    }
}
"""


def settings(body):
    return f'def RenderSettings "Settings"\n{{\n    {body}\n}}\n'


def plan_of(usda, body, name="s.usda"):
    return load_stage(usda(FLOOR.format(binding="") + body, name)).effects


def test_authored_effects_are_used_as_is(usda):
    plan = plan_of(usda, settings('uniform token[] gipipe:effects = ["direct", "ao"]') +
                   'def DomeLight "Sky" {}')
    assert plan.source == "authored" and plan.requested == {"ao", "direct"}
    assert plan.reasons["ao"] == "authored in gipipe:effects"
    assert plan.aovs == ("ao", "direct", "beauty")


def test_authored_empty_list_asks_for_nothing(usda):
    plan = plan_of(usda, settings("uniform token[] gipipe:effects = []"))
    assert plan.source == "authored" and plan.requested == frozenset() and plan.aovs == ()


def test_unknown_effect_tokens_are_an_error_listing_the_valid_ones(usda):
    path = usda(FLOOR.format(binding="") + settings(
        'uniform token[] gipipe:effects = ["ao", "caustics"]'))
    with pytest.raises(StageError, match=r"unknown effect\(s\) caustics in gipipe:effects; "
                                         r"valid: ao, direct, indirect, emission") as info:
        load_stage(path)
    assert info.value.prim == "/World/Settings"


def test_unlit_stage_infers_ao_only(usda):
    plan = plan_of(usda, "")
    assert plan.source == "inferred" and plan.requested == {"ao"}
    assert "nothing lights the scene" in plan.reasons["ao"]
    assert plan.reasons["direct"].startswith("no light other than a dome")


def test_dome_only_infers_indirect_but_not_direct(usda):
    plan = plan_of(usda, 'def DomeLight "Sky" {}')
    assert plan.requested == {"indirect"}
    assert "authors no gipipe:ao:radius" in plan.reasons["ao"]


def test_a_finite_light_infers_direct_and_indirect(usda):
    plan = plan_of(usda, 'def SphereLight "Bulb" {}')
    assert plan.requested == {"direct", "indirect"}
    assert plan.reasons["direct"] == "a non-dome light or an emissive surface lights the scene"


def test_emissive_material_infers_emission_and_direct(usda):
    path = usda(FLOOR.format(binding="rel material:binding = </World/Glow>") + GLOW)
    plan = load_stage(path).effects
    assert plan.requested == {"direct", "indirect", "emission"}
    assert plan.reasons["emission"] == "some material or mesh light emits"


def test_an_authored_ao_radius_asks_for_ao(usda):
    plan = plan_of(usda, settings("uniform float gipipe:ao:radius = 0.5") +
                   'def SphereLight "Bulb" {}')
    assert plan.requested == {"ao", "direct", "indirect"}
    assert plan.reasons["ao"] == "gipipe:ao:radius is authored"


def test_ao_radius_is_read_or_defaults_to_a_tenth_of_the_diagonal(usda):
    authored = load_stage(usda(FLOOR.format(binding="") +
                               settings("uniform float gipipe:ao:radius = 0.5"), "a.usda"))
    assert authored.ao_radius == 0.5 and authored.settings.ao_radius_authored
    default = load_stage(usda(FLOOR.format(binding=""), "b.usda"))
    assert default.ao_radius == pytest.approx(0.1 * default.diagonal)
    with pytest.raises(StageError, match="gipipe:ao:radius -1.0 must be positive"):
        load_stage(usda(FLOOR.format(binding="") +
                        settings("uniform float gipipe:ao:radius = -1"), "c.usda"))


def test_parse_and_restrict():
    assert parse_effects(["ao", "direct"], "f") == {"ao", "direct"}
    with pytest.raises(StageError, match="valid: " + ", ".join(EFFECTS)):
        parse_effects(["AO"], "f")
    plan = infer_effects(has_lights=True, has_non_dome_light=True, has_emission=True,
                         ao_radius_authored=True)
    assert plan.requested == set(EFFECTS)
    limited = plan.restricted({"ao"})
    assert isinstance(limited, EffectPlan) and limited.requested == {"ao"} and "ao" in limited
    assert "direct" not in limited and limited.aovs == ("ao",)
    assert plan.to_dict()["requested"] == list(EFFECTS)
