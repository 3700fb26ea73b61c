"""gipipe's codeless USD API schema at run time: its name, its files and registering them.

``GipipeRenderSettingsAPI`` is a single-apply API schema for RenderSettings prims declaring every
attribute gipipe reads there; `gipipe.backends.schema_gen` writes its two files (``plugInfo.json``,
``generatedSchema.usda``) into `SCHEMA_DIR` from the setting declarations.

Registration: `register` (run by ``import gipipe``) hands `SCHEMA_DIR` to usd-core's plugin
registry. usd-core reads its schemas once, the first time a stage is opened, so a process that
opened a stage before importing gipipe does not see the schema (`registered` says whether it
does); other tools find it through ``PXR_PLUGINPATH_NAME=$(gipipe schema-path)``. This module
imports nothing of gipipe, so ``import gipipe`` stays small.
"""
from __future__ import annotations

from pathlib import Path

API_NAME = "GipipeRenderSettingsAPI"       # the schema identifier: what a prim's apiSchemas say
# Its TfType, which must differ from the identifier (the identifier is the type's alias under
# UsdSchemaBase, and a type cannot alias its own name): usdGenSchema names it libraryPrefix +
# class, as UsdLuxShadowAPI is ShadowAPI's.
TYPE_NAME = "GipipeSchemaRenderSettingsAPI"
APPLIES_TO = "RenderSettings"
SCHEMA_DIR = Path(__file__).resolve().parent / "usd_schema"


def register() -> None:
    """Hand `SCHEMA_DIR` to usd-core's plugin registry (idempotent; module doc)."""
    from pxr import Plug

    Plug.Registry().RegisterPlugins(str(SCHEMA_DIR))


def registered() -> bool:
    """Whether usd-core's schema registry knows `API_NAME` in this process."""
    from pxr import Usd

    return Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(API_NAME) is not None


def apply(prim) -> None:
    """Apply `API_NAME` to ``prim`` (a RenderSettings prim) in the current edit target: through
    usd-core's checks (``ApplyAPI``: a RenderSettings prim only) where the schema is registered,
    else as the ``apiSchemas`` entry alone, which is what a file needs."""
    if registered():
        if not prim.ApplyAPI(API_NAME):
            raise ValueError(f"{prim.GetPath()}: cannot apply {API_NAME} "
                             f"({prim.CanApplyAPI(API_NAME)[1]})")
    else:
        prim.AddAppliedSchema(API_NAME)
