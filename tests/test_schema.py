"""gipipe's codeless USD API schema (`gipipe.backends.schema`, `.schema_gen`): the shipped files are
what the setting declarations give, usd-core knows every attribute's type, fallback and doc, other
USD processes find it through ``gipipe schema-path``, and ``configure`` applies it without
changing what gipipe reads."""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import typing

import numpy as np
import pytest

from gipipe.backends.base import Declaration, camel_case
from gipipe.backends.registry import available_backends, get_backend
from gipipe.backends.schema import API_NAME, SCHEMA_DIR
from gipipe.backends.schema_gen import generated_schema_text, plug_info_text, schema_attributes


def test_shipped_files_are_what_the_declarations_give():
    assert (SCHEMA_DIR / "plugInfo.json").read_text() == plug_info_text(), \
        "gipipe/backends/usd_schema/plugInfo.json is out of date: run scripts/usd_schema.py"
    assert (SCHEMA_DIR / "generatedSchema.usda").read_text() == generated_schema_text(), \
        "gipipe/backends/usd_schema/generatedSchema.usda is out of date: run scripts/usd_schema.py"


def _definition():
    from pxr import Usd

    definition = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(API_NAME)
    assert definition is not None, f"usd-core does not know {API_NAME} after import gipipe"
    return definition


def test_every_stage_settable_field_of_every_backend_is_a_typed_schema_attribute():
    """From the registry and the declarations, not from the schema module's own list."""
    from pxr import Sdf

    definition = _definition()
    types = {bool: Sdf.ValueTypeNames.Bool, int: Sdf.ValueTypeNames.Int,
             float: Sdf.ValueTypeNames.Float, str: Sdf.ValueTypeNames.String}
    for name in sorted(available_backends()):
        settings = get_backend(name).Settings
        hints = typing.get_type_hints(settings)
        for f in dataclasses.fields(settings):
            declared = settings.declarations().get(f.name, Declaration(""))
            attribute = f"gipipe:{name}:{camel_case(f.name)}"
            spec = definition.GetAttributeDefinition(attribute)
            if not declared.stage:
                assert not spec, f"{attribute}: not read from the stage, yet in the schema"
                continue
            assert spec, f"{attribute}: missing from {API_NAME}"
            expected = Sdf.ValueTypeNames.Token if declared.choices else types[hints[f.name]]
            assert spec.GetTypeName() == expected, attribute
            assert spec.GetVariability() == Sdf.VariabilityUniform, attribute
            fallback = spec.GetFallbackValue()
            if isinstance(f.default, float):   # stored as float32
                assert fallback == pytest.approx(np.float32(f.default)), attribute
            else:
                assert fallback == f.default, attribute
            if declared.choices:
                assert list(spec.GetMetadata("allowedTokens")) == list(declared.choices), attribute
            assert declared.doc in spec.GetDocumentation(), attribute
    for attribute in ("gipipe:effects", "gipipe:ao:radius", "gipipe:bake:uvPrimvar"):
        assert definition.GetAttributeDefinition(attribute), attribute


def test_the_schema_registry_holds_exactly_the_generated_attributes():
    definition = _definition()
    attributes = schema_attributes()
    assert sorted(definition.GetPropertyNames()) == sorted(a.name for a in attributes)
    for a in attributes:
        spec = definition.GetAttributeDefinition(a.name)
        assert str(spec.GetTypeName()) == a.type_name and spec.GetDocumentation() == a.doc
        fallback = spec.GetFallbackValue()
        if a.fallback is None:   # derived from the scene when unauthored: no fixed value
            assert fallback is None, a.name
        elif isinstance(a.fallback, float):
            assert fallback == pytest.approx(np.float32(a.fallback)), a.name
        else:
            assert fallback == a.fallback, a.name
    assert str(definition.GetAttributeDefinition("gipipe:effects").GetTypeName()) == "token[]"


PROBE = ("from pxr import Usd\n"
         "d = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition('%s')\n"
         "print(len(d.GetPropertyNames()) if d else 0)\n" % API_NAME)


def test_schema_path_lets_a_plain_usd_process_find_the_schema(cli):
    code, out, _ = cli("schema-path")
    assert code == 0 and out.strip() == str(SCHEMA_DIR)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}   # no gipipe at all
    plain = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                           env=env, timeout=120)
    assert plain.returncode == 0 and plain.stdout.strip() == "0", plain.stderr
    found = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                           env=dict(env, PXR_PLUGINPATH_NAME=out.strip()), timeout=120)
    assert found.returncode == 0, found.stderr
    assert int(found.stdout) == len(schema_attributes())


def test_configure_applies_the_schema_and_gipipe_reads_what_it_did(usda, cli, tmp_path):
    from pxr import Usd

    from gipipe.backends.base import stage_settings
    from gipipe.scene import load_stage

    path = usda('def Mesh "M"\n{\n    int[] faceVertexCounts = [3]\n'
                '    int[] faceVertexIndices = [0, 1, 2]\n'
                '    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]\n}\n')
    layer = tmp_path / "layer.usda"
    assert cli("configure", path, "--effects", "ao", "--into", layer)[0] == 0
    assert f'apiSchemas = ["{API_NAME}"]' in layer.read_text()
    stage = Usd.Stage.Open(str(layer))
    prim = stage.GetPrimAtPath("/Render/Settings")
    assert prim.HasAPI(API_NAME)
    slices = prim.GetAttribute("gipipe:gtao:slices")
    assert slices.IsValid() and not slices.HasAuthoredValue()    # a fallback, not an opinion
    scene = load_stage(layer)
    assert scene.effects.requested == {"ao"} and scene.effects.source == "authored"
    assert stage_settings(scene) == {}     # no backend setting comes from a fallback
    assert set(scene.settings.attributes) == {"gipipe:effects"}
