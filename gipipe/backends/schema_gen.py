"""The files of gipipe's codeless USD API schema, generated from the setting declarations.

``GipipeRenderSettingsAPI`` is a single-apply API schema for RenderSettings prims. It declares
every attribute gipipe reads there (`gipipe.backends.base.STAGE_ATTRIBUTES`, and
``gipipe:<backend>:<camelCase>`` for each stage-settable field of each registered backend's
`Settings`), each ``uniform``, typed as the field (bool, int, float; a string with choices a
token with ``allowedTokens``), with the declaration's doc, unit and range as its ``doc``, the
backend's name as its ``displayGroup`` and the field's default as its fallback. usdview,
Houdini and ``UsdUtils.ComplianceChecker`` then see documented, typed attributes instead of
untyped custom ones.

*Codeless*: no C++ or Python class, only the two files USD's ``usdGenSchema`` would write with
``skipCodeGeneration = true``: ``plugInfo.json`` (the type, ``"Type": "resource"``) and
``generatedSchema.usda`` (its properties), in `SCHEMA_DIR`, shipped as package data. They are
generated from the setting declarations by `write_schema` (``scripts/usd_schema.py``), never
edited by hand; tests/test_schema.py checks the shipped files against the declarations.

Registration and applying the schema to a prim: `gipipe.backends.schema`.

Fallbacks: a backend setting's fallback is its declared default, which is what gipipe uses when
neither the stage nor a preset sets it. ``gipipe:effects`` and ``gipipe:ao:radius`` have none:
unauthored, gipipe infers the effects from the lights and takes 0.1 x the bounding-box diagonal
as the radius (docs/scene-model.md), which no fixed value states. gipipe reads only authored
values (`gipipe.scene`), so a fallback never changes what renders.
"""
from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gipipe.backends.base import STAGE_ATTRIBUTES, Declaration, camel_case
from gipipe.backends.registry import available_backends, get_backend
from gipipe.backends.schema import API_NAME, APPLIES_TO, SCHEMA_DIR, TYPE_NAME
from gipipe.io.atomic import write_text
from gipipe.scene.effects import EFFECTS

GENERATED_BY = "scripts/usd_schema.py (gipipe.backends.schema_gen.write_schema)"

API_DOC = (
    "gipipe's settings on a RenderSettings prim: the effects to simulate, the AO radius and "
    "each backend's settings (gipipe:<backend>:<camelCase>). A setting comes, the later "
    "winning, from the backend's preset, from these attributes and from gipipe's --set "
    "(docs/settings.md). gipipe reads authored values only: a fallback here is the value "
    "gipipe uses when nothing sets the attribute.")

# The attributes that are not backend settings (`gipipe.backends.base.STAGE_ATTRIBUTES`):
# (type, fallback or None, doc).
_STAGE_ATTRIBUTE_SPECS = {
    "gipipe:effects": ("token[]", None,
                       "The effects to simulate, any of: {effects}. Unauthored: inferred from "
                       "the lights (docs/scene-model.md); [] asks for none."),
    "gipipe:ao:radius": ("float", None,
                         "AO ray length in stage units, > 0: the radius every backend's AO uses "
                         "(its own ao radius setting 0 means this one). Unauthored: 0.1 x the "
                         "scene's bounding-box diagonal."),
    "gipipe:bake:uvPrimvar": ("string", "st1",
                              "The primvar holding the bake's lightmap UVs (one chart per "
                              "face region, no overlaps); meshes without it get an xatlas "
                              "atlas."),
}
_SDF_TYPES = {bool: "bool", int: "int", float: "float", str: "string"}


@dataclass(frozen=True)
class SchemaAttribute:
    """One property of the schema. type_name: an Sdf value type name (``int``, ``token[]``);
    fallback: its default (None: no fallback); group: the displayGroup (a backend's name, or
    empty); allowed: allowedTokens of a token (empty: any)."""

    name: str
    type_name: str
    fallback: Any
    doc: str
    group: str = ""
    allowed: tuple[str, ...] = ()


def stage_attribute_specs() -> list[SchemaAttribute]:
    """The attributes of `_STAGE_ATTRIBUTE_SPECS`, in `STAGE_ATTRIBUTES` order."""

    missing = set(STAGE_ATTRIBUTES) ^ set(_STAGE_ATTRIBUTE_SPECS)
    if missing:   # a new stage attribute needs its type and doc here
        raise ValueError(f"schema: no spec for {', '.join(sorted(missing))}")
    out = []
    for name in STAGE_ATTRIBUTES:
        type_name, fallback, doc = _STAGE_ATTRIBUTE_SPECS[name]
        out.append(SchemaAttribute(name, type_name, fallback,
                                   doc.format(effects=", ".join(EFFECTS))))
    return out


def setting_doc(declared, default) -> str:
    """A setting's doc as the schema states it: the declaration's doc, unit and range."""
    parts = [declared.doc.rstrip(".") + "." if declared.doc else ""]
    if declared.unit:
        parts.append(f"Unit: {declared.unit}.")
    if declared.range is not None:
        parts.append(f"Range: {declared.range.text}.")
    if declared.choices is not None:
        parts.append(f"One of: {', '.join(declared.choices)}.")
    parts.append(f"Default: {default!r}.")
    return " ".join(p for p in parts if p)


def backend_attribute_specs(name: str) -> list[SchemaAttribute]:
    """``gipipe:<name>:<camelCase>`` of every stage-settable field of backend ``name``'s
    `Settings` (`gipipe.backends.base.Settings.from_stage` reads them), in field order."""

    settings = get_backend(name).Settings
    declared, hints = settings.declarations(), typing.get_type_hints(settings)
    out = []
    for f in dataclasses.fields(settings):
        d = declared.get(f.name, Declaration(""))
        if not d.stage:
            continue
        hint = hints[f.name]
        if hint not in _SDF_TYPES:
            raise ValueError(f"schema: {name}.{f.name} is a {hint}, which has no USD type here")
        type_name = "token" if d.choices is not None else _SDF_TYPES[hint]
        out.append(SchemaAttribute(f"gipipe:{name}:{camel_case(f.name)}", type_name, f.default,
                                   setting_doc(d, f.default), name, tuple(d.choices or ())))
    return out


def schema_attributes() -> list[SchemaAttribute]:
    """Every property of the schema: the stage attributes, then each registered backend's
    settings (sorted by backend)."""

    out = stage_attribute_specs()
    for name in sorted(available_backends()):
        out.extend(backend_attribute_specs(name))
    return out


def generated_schema_text(attributes: list[SchemaAttribute] | None = None) -> str:
    """``generatedSchema.usda``: the API schema class and its properties, written through Sdf
    (so the syntax is usd-core's own)."""
    from pxr import Sdf

    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.comment = f"WARNING: THIS FILE IS GENERATED BY {GENERATED_BY}.  DO NOT EDIT."
    spec = Sdf.PrimSpec(layer, API_NAME, Sdf.SpecifierClass)
    spec.documentation = API_DOC
    for a in attributes if attributes is not None else schema_attributes():
        attr = Sdf.AttributeSpec(spec, a.name, Sdf.ValueTypeNames.Find(a.type_name),
                                 Sdf.VariabilityUniform)
        if a.fallback is not None:
            attr.default = a.fallback
        attr.documentation = a.doc
        if a.group:
            attr.displayGroup = a.group
        if a.allowed:
            attr.allowedTokens = list(a.allowed)
    return layer.ExportToString()


def plug_info() -> dict:
    """``plugInfo.json``'s content: one resource plugin declaring the API schema's type."""
    return {"Plugins": [{
        "Info": {"Types": {TYPE_NAME: {
            "alias": {"UsdSchemaBase": API_NAME},
            "apiSchemaCanOnlyApplyTo": [APPLIES_TO],
            "autoGenerated": True,
            "bases": ["UsdAPISchemaBase"],
            "schemaIdentifier": API_NAME,
            "schemaKind": "singleApplyAPI",
        }}},
        "Name": "gipipe",
        "ResourcePath": ".",
        "Root": ".",
        "Type": "resource",
    }]}


def plug_info_text() -> str:
    return (f"# Generated by {GENERATED_BY}: do not edit.\n"
            + json.dumps(plug_info(), indent=4, sort_keys=True) + "\n")


def write_schema(folder: Path = SCHEMA_DIR) -> list[Path]:
    """Write ``plugInfo.json`` and ``generatedSchema.usda`` into ``folder``; their paths."""

    folder.mkdir(parents=True, exist_ok=True)
    written = [folder / "plugInfo.json", folder / "generatedSchema.usda"]
    write_text(written[0], plug_info_text())
    write_text(written[1], generated_schema_text())
    return written
