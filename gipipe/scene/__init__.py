"""USD stage -> `Scene`: everything a backend needs, as numpy arrays (docs/scene-model.md).

The package in three parts, each read on its own:

- the model (`gipipe.scene.model`): the records `Scene`, `Mesh`, `Material`, `Texture`,
  `StageSettings` and `Scene.digest`; `gipipe.scene.world` flattens them to world space
  (`Triangles`);
- the loader (`gipipe.scene.loader`: `load_stage`), with opening the stage (`.layers`), meshes
  (`.meshes`, `.geometry`), instancing (`.instancing`), material bindings (`.bound_materials`),
  lights (`.light_prims`) and the camera (`.cameras`);
- the stage settings (`gipipe.scene.settings`): units, the RenderSettings prim and its
  ``gipipe:*`` attributes, the AO radius, the effect plan, resolution and conform policy.

Everything public is importable from ``gipipe.scene``.
"""
from gipipe.scene.geometry import GPRIM_TYPES, fan_triangulate
from gipipe.scene.layers import open_stage
from gipipe.scene.loader import load_stage
from gipipe.scene.model import DIGEST_SKIPS, Material, Mesh, Scene, StageSettings, Texture
from gipipe.scene.settings import DEFAULT_RESOLUTION, MAX_RESOLUTION, render_settings_prim
from gipipe.scene.world import Triangles

__all__ = ["DEFAULT_RESOLUTION", "DIGEST_SKIPS", "GPRIM_TYPES", "MAX_RESOLUTION", "Material",
           "Mesh", "Scene", "StageSettings", "Texture", "Triangles", "fan_triangulate",
           "load_stage", "open_stage", "render_settings_prim"]
