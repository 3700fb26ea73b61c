"""Render one stage with one backend and write the output contract (what ``gipipe render`` does).

`render_scene` returns a `RenderResult`; `write_result` is the one writer of an output folder
(``gipipe render`` and ``gipipe score`` alike), `read_result` reads one back and
`load_reference` the mean of a scored stage's two reference renders:

    DIR/<stage>/<backend>/<preset>/aovs.exr      layers <aov>.R/G/B or <aov>.Y, <aov>_var.*
                                                 (`gipipe.io.aovs`);
                                                 gipipe:* metadata (backend, preset, settings, ...)
    DIR/<stage>/<backend>/<preset>/timings.json  `gipipe.io.timings` (docs/scoring.md)
    DIR/<stage>/<backend>/<preset>/<aov>.png     previews (`gipipe.io.outputs.write_previews`)
    DIR/<stage>/warnings.json                    the scene's warnings, also printed once
                                                 (`gipipe.io.scene_warnings`)

A frame of a shot (`gipipe.shot`) writes the same files one folder deeper, in
``DIR/<stage>/<backend>/<preset>/<frame>/`` (``f0003``).
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gipipe import __version__
from gipipe.backends.base import AOV, RenderResult
from gipipe.backends.registry import available_backends, get_backend
from gipipe.errors import GipipeError, StageError
from gipipe.io.aovs import FILE as AOVS_FILE, is_variance_layer, variance_layer
from gipipe.io.atomic import write_json
from gipipe.io.exr import read_layers, write_layers
from gipipe.io.outputs import NOISE_BACKEND, REFERENCE, output_dir, safe_name, write_previews
from gipipe.io.scene_warnings import warning_lines, write_warnings
from gipipe.io.timings import read_timings, write_timings
from gipipe.presets import is_preset_file, load_preset_file
from gipipe.progress import batch_progress
from gipipe.scene import Scene, load_stage
from gipipe.shot import stage_shot

log = logging.getLogger("gipipe")


# Flags of ``gipipe render`` that set one setting of the backend; a backend without that
# setting refuses the flag (naming both) instead of failing on an unknown setting.
FLAG_SETTINGS = {"--spp": "spp", "--target-error": "target_error",
                 "--time-budget": "time_budget_s", "--cache": "cache_dir"}


def flag_overrides(backend_name: str, flags: dict) -> dict:
    """{setting: value} for the flags given (value not None); `GipipeError` naming the flag and
    the backend when the backend has no such setting."""
    backend = get_backend(backend_name)
    known = set(backend.Settings.names())
    out = {}
    for flag, value in flags.items():
        if value is None:
            continue
        setting = FLAG_SETTINGS[flag]
        if setting not in known:
            users = ", ".join(sorted(name for name in available_backends()
                                     if setting in get_backend(name).Settings.names()))
            raise GipipeError(f"{flag}: backend {backend_name} has no {setting} setting; "
                              f"{flag} applies to: {users or 'no backend'} ({backend_name}'s "
                              f"settings: {', '.join(sorted(known))}; set one with --set KEY=VALUE)")
        out[setting] = value
    return out


def render_scene(scene: Scene, backend_name: str, preset: str = "default", *, settings=None,
                 **overrides) -> RenderResult:
    """Render ``scene`` with a backend; only the effects in the stage's plan are computed.
    ``settings``: the backend's settings as they are (else those of ``preset``, the stage and
    ``overrides``); ``preset`` labels the result either way."""
    backend = get_backend(backend_name)
    backend.check_available()
    if settings is None:
        settings = backend.settings_for(preset, scene, **overrides)
    elif overrides:
        raise TypeError("render_scene: give settings or overrides, not both")
    result = backend.render(scene, settings, scene.effects)   # it narrows the plan to its effects
    result.preset = preset  # the caller's name, also for settings edited after the preset's
    return result


def render_stage(stage: str | Path, backend_name: str, out: str | Path, *, preset: str = "default",
                 resolution=None, camera=None, time=None, shot_frames: str | None = None,
                 **overrides) -> Path:
    """Render one frame (``time``, default the start time code) or a shot (``shot_frames``
    START:END[:STEP] or ``stage``, as ``--frames``: `gipipe.shot`) and write the output
    contract. ``preset`` is a built-in preset's name or a ``.toml`` preset
    file (`gipipe.presets`, labelled by its stem). Returns the folder written: for a shot the
    one holding a folder per frame (``OUT/<stage>/<backend>/<preset>/<frame>/``)."""

    if is_preset_file(preset):
        found = load_preset_file(preset, backend_name)
        preset, overrides["preset_values"] = found.label, found.values

    if time is not None and shot_frames is not None:
        raise GipipeError("--time and --frames: give one (a time code, or a shot's frames)")
    from rich.console import Console


    shot = None if time is not None else stage_shot(stage, shot_frames)
    warnings: list[str] = []   # the scene's, over every frame (`gipipe.io.scene_warnings`)
    frames = [(time, None)] if shot is None else list(zip(shot.times, shot.labels))
    folder = None
    # Progress per frame: without a terminal a line every GIPIPE_PROGRESS_INTERVAL seconds, so
    # a long render (a bake, a reference) shows in a CI log that it is alive.
    with batch_progress(Console(stderr=True)) as progress:
        task = progress.add_task(f"render {Path(stage).name} {backend_name}/{preset}",
                                 total=len(frames), unit="frames")
        for t, label in frames:
            folder = _render_frame(stage, backend_name, out, preset, resolution, camera, t,
                                   label, overrides, warnings)
            progress.advance(task)
    if shot is None:
        scene_name = folder.parent.parent.name
    else:
        scene_name = folder.parent.parent.parent.name
        folder = output_dir(out, scene_name, backend_name, preset)
    write_warnings(out, scene_name, stage, warnings)
    return folder


def _render_frame(stage, backend_name: str, out, preset: str, resolution, camera, time,
                  frame: str | None, overrides: dict, warnings: list[str]) -> Path:
    """One frame of `render_stage`: load the stage at ``time``, render, write (under
    ``frame``, a shot's frame label, when given). The scene's warnings join ``warnings``; the
    first frame prints them (`warning_lines`)."""
    scene = load_stage(stage, time=time, camera=camera, resolution=resolution)
    if not warnings:
        for line in warning_lines(stage, scene.warnings):
            log.warning("%s", line)
    warnings += scene.warnings
    if "output_dir" in get_backend(backend_name).Settings.names():
        overrides.setdefault("output_dir", str(out))  # e.g. bake: lightmaps beside the AOVs
    settings = get_backend(backend_name).settings_for(preset, scene, **overrides)
    # A stage's broken attributes (just read) are named first; then whether the backend can
    # produce any effect the stage asks for, still before rendering.
    if not scene.effects.requested & get_backend(backend_name).effects:   # before rendering
        raise StageError(scene.path, no_effects_message(scene, backend_name))
    try:
        result = render_scene(scene, backend_name, preset, settings=settings)
    except MemoryError as exc:  # a stage too large for this machine: one line naming it
        raise StageError(scene.path, f"out of memory while rendering with {backend_name} "
                                     f"({' '.join(str(exc).split())})") from None
    for line in result.log:
        log.info("%s/%s: %s", backend_name, preset, line)
    if not result.aovs:
        raise StageError(scene.path, no_effects_message(scene, backend_name))
    claim_output(out, scene)
    return write_result(result, out, scene.name, frame=frame)


# --------------------------------------------------------------------------------------------
# The output folder: one writer, one reader
# --------------------------------------------------------------------------------------------

def write_result(result: RenderResult, out: str | Path, stage: str, backend: str | None = None,
                 preset: str | None = None, frame: str | None = None) -> Path:
    """Write ``result`` into ``DIR/<stage>/<backend>/<preset>/`` (the module doc; a shot's
    frame: ``.../<preset>/<frame>/``); return the folder. ``backend`` / ``preset`` label the
    folder when they differ from the result's own (a reference's noise twin, presets that share
    one render)."""
    backend, preset = backend or result.backend, preset or result.preset
    folder = output_dir(out, stage, backend, preset, frame)
    layers = {}
    for name, aov in result.aovs.items():
        layers[name] = aov.data
        if aov.variance is not None:
            layers[variance_layer(name)] = aov.variance
    metadata = {"gipipe:backend": backend, "gipipe:preset": preset,
                "gipipe:settings": result.settings_json, "gipipe:version": __version__,
                "gipipe:clock": result.clock}
    if not result.cached:
        metadata["gipipe:time_ms"] = f"{result.time_ms:.6f}"
    for key, value in result.metadata.items():
        metadata[f"gipipe:{key}"] = value if isinstance(value, str) else json.dumps(value)

    write_layers(folder / AOVS_FILE, layers, metadata)
    shared = {"shadow_maps": result.metadata["shadow_maps"]} \
        if "shadow_maps" in result.metadata else {}   # lights whose maps were rendered / reused
    write_timings(folder, {
        "clock": result.clock, "passes_ms": result.timings_ms,
        "total_ms": None if result.cached else result.time_ms, "cached": result.cached,
        **shared, "log": result.log, "non_finite": result.non_finite(),
        # What the view keeps resident from its precomputation (probes x bytes), when it has one.
        **({"memory_bytes": int(result.metadata["memory_bytes"])}
           if "memory_bytes" in result.metadata else {})})
    write_previews(folder, result.images, backend, preset, Path(out) / safe_name(stage))
    return folder


@dataclass(frozen=True)
class StoredSettings:
    """Settings read back from an output folder: the values `write_result` stored, untyped
    (reading a folder needs no backend installed); ``to_json`` gives back the stored text."""

    values: dict

    def to_dict(self) -> dict:
        return dict(self.values)

    def to_json(self) -> str:
        return json.dumps(self.values, sort_keys=True)


def read_result(folder: str | Path) -> RenderResult:
    """The `RenderResult` `write_result` wrote into ``folder`` (labelled as the folder:
    backend, preset); `OSError` / `ValueError` when it holds none."""
    folder = Path(folder)
    layers, meta = read_layers(folder / AOVS_FILE)
    timings = read_timings(folder)
    result = RenderResult(meta.get("gipipe:backend", ""), meta.get("gipipe:preset", ""),
                          StoredSettings(json.loads(meta.get("gipipe:settings", "{}"))),
                          timings_ms=dict(timings.get("passes_ms", {})),
                          clock=timings.get("clock", "wall"), log=list(timings.get("log", [])))
    if timings.get("cached") or timings.get("total_ms", 0) is None:
        result.metadata["cache"] = "hit"
    # Contiguous copies: reductions over them then sum in the same order as over a live
    # render's arrays, so a resumed run writes bit-identical statistics.
    for name, data in layers.items():
        if not is_variance_layer(name):
            variance = layers.get(variance_layer(name))
            result.aovs[name] = AOV(name, np.ascontiguousarray(data), "", None if variance is None
                                    else np.ascontiguousarray(variance))
    stored = timings.get("non_finite", {})
    present = {name: int(np.count_nonzero(~np.isfinite(a.data))) for name, a in result.aovs.items()}
    result.metadata["non_finite"] = {name: int(stored.get(name, 0)) - present[name]
                                     for name in result.aovs if name in stored}
    return result


def load_reference(out: Path, stage: str, preset: str, frame: str | None = None) -> RenderResult:
    """The mean reference of a scored stage (of a shot's ``frame``), read back from ``out``
    (the first render alone when there is no second); `OSError` / `ValueError` when the stage
    was not scored."""
    folders = [output_dir(out, stage, b, preset, frame) for b in (REFERENCE, NOISE_BACKEND)]
    first = read_result(folders[0])
    if not (folders[1] / AOVS_FILE).exists():
        return first
    return RenderResult.mean_of(first, read_result(folders[1]))


def no_effects_message(scene: Scene, backend_name: str) -> str:
    """Why a backend rendered nothing for ``scene``, and the command that asks for its effects."""
    made = sorted(get_backend(backend_name).effects)
    asked = ", ".join(sorted(scene.effects.requested)) or "none"
    hint = "--effects " + ",".join(made)
    if "ao" in made and not scene.settings.ao_radius_authored:
        hint += " --ao-radius R (stage units)"
    return (f"backend {backend_name} produces none of the effects the stage asks for ({asked}; "
            f"it produces {', '.join(made)}); ask for them with: gipipe configure "
            f"{scene.path} {hint} --into {Path(scene.path).stem}_gipipe.usda, then render that "
            "layer")


SOURCE_FILE = "source.json"


def claim_output(out: str | Path, scene: Scene) -> None:
    """Record which stage file OUT/<stage name>/ holds (``source.json``); refuse another file
    with the same name (two ``x.usda`` in different folders), as ``gipipe score`` does."""
    import json

    folder = Path(out) / safe_name(scene.name)
    marker = folder / SOURCE_FILE
    source = str(Path(scene.path).resolve())
    try:
        claimed = json.loads(marker.read_text()).get("stage")
    except (OSError, ValueError, AttributeError):
        claimed = None
    if claimed is not None and claimed != source:
        raise GipipeError(f"{scene.path}: {folder} already holds the renders of {claimed}, "
                          "another stage with the same file name; use another --out or rename "
                          "one")
    if claimed is None:
        write_json(marker, {"stage": source})
