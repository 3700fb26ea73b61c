"""The ``gipipe`` command line: a thin typer layer over the library.

Every command loads stages with `gipipe.scene.load_stage` and reports bad input as one line
naming the file (and prim), exit code 2. Where a flag and the stage disagree, the flag wins.
"""
from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import Optional

import typer

from gipipe.backends.gl.shadow_cache import budget_bytes
from gipipe.backends.registry import available_backends, get_backend
from gipipe.backends.schema import SCHEMA_DIR
from gipipe.cli.doctor import check
from gipipe.cli.info import resolution_text, stage_info
from gipipe.cli.preview import preview_stage
from gipipe.configure import configure as configure_layer
from gipipe.distributed import run_on_cluster
from gipipe.errors import GipipeError
from gipipe.presets import is_preset_file, score_presets
from gipipe.progress import once_per_run
from gipipe.render import flag_overrides, render_stage
from gipipe.scene import load_stage
from gipipe.scoring.ci_outputs import write_junit, write_summary
from gipipe.scoring.gate import (CSV_GATE_RETIRED, gate_folder, gate_images, load_image_rules,
                                 print_gate, print_image_gate, write_folder_baseline)
from gipipe.scoring.report import build_report
from gipipe.scoring.score import (ALLOCATIONS, ScoreOptions, default_backends, print_summary,
                                  run_score)
from gipipe.scoring.sweep import run_sweep
from gipipe.scoring.tune import (DEFAULT_MAX_EVALS, DEFAULT_RESOLUTION, DEFAULT_SPP, TuneOptions,
                                 print_tune, run_tune)
from gipipe.shot import parse_frames

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Score real-time GI approximations against path-traced references.")

# Shared options, defined once.
StageArg = typer.Argument(..., help="USD stage (.usda/.usdc/.usd/.usdz)")
CameraOpt = typer.Option(None, "--camera", help="Camera prim path (wins over RenderSettings).")
ResolutionOpt = typer.Option(None, "--resolution",
                             help="WxH in pixels (wins over RenderSettings; default 512x512).")
TimeOpt = typer.Option(None, "--time", help="Time code (default: the stage's start time code).")
FramesOpt = typer.Option(None, "--frames", metavar="START:END[:STEP]|stage",
                         help="A shot: these time codes (END included), or 'stage' for the "
                              "stage's time range; one EXR per frame in <frame> folders (f0003). "
                              "Default: one frame, the start time code, as usdrecord "
                              "(docs/scoring.md, Shots).")


def parse_resolution(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise GipipeError(f"--resolution {text!r}: expected WxH, e.g. 640x480") from None
    return w, h


def parse_overrides(items: list[str] | None) -> dict[str, str]:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise GipipeError(f"--set {item!r}: expected KEY=VALUE")
        out[key.strip()] = value.strip()
    return out


@app.command()
def info(stage: Path = StageArg, json_out: bool = typer.Option(False, "--json", help="JSON output."),
         camera: Optional[str] = CameraOpt, resolution: Optional[str] = ResolutionOpt,
         time: Optional[float] = TimeOpt):
    """What gipipe understood of a stage: geometry, lights, camera, effects and why.

    A stage without any camera can still be inspected (camera: null); rendering needs one.
    """

    scene = load_stage(stage, time=time, camera=camera, resolution=parse_resolution(resolution),
                       require_camera=False)
    data = stage_info(scene, resolution_flag=resolution is not None)
    if json_out:
        typer.echo(json.dumps(data, indent=2))
        return
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=f"gipipe info: {escape(str(stage))}", show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value")
    for key in ("meshes", "triangles", "instances", "materials", "resolution", "meters_per_unit",
                "up_axis", "ao_radius"):
        table.add_row(key, resolution_text(data) if key == "resolution" else str(data[key]))
    cam = data["camera"]
    if cam is None:
        table.add_row("camera", "none (inspect only; rendering needs a camera)")
    else:
        table.add_row("camera", escape(f"{cam['path']} ({cam['projection']}, "
                                       + ", ".join(f"{k} {v:.4g}" for k, v in cam["fov"].items())
                                       + ")"))
    for light in data["lights"]:
        quantity = next((k for k in ("power", "irradiance", "radiance", "intensity") if k in light))
        values = ", ".join(f"{v:.4g}" for v in light[quantity])
        texture = f", times {light['texture']}" if "texture" in light else ""
        table.add_row("light", escape(f"{light['path']} [{light['type']}] {quantity} "
                                      f"({values}){texture}"))
    eff = data["effects"]
    table.add_row("effects", f"{', '.join(eff['requested']) or 'none'} ({eff['source']})")
    for effect, reason in eff["reasons"].items():
        table.add_row(f"  {effect}", escape(reason))
    for warning in data["warnings"]:
        table.add_row("warning", f"[yellow]{escape(warning)}[/yellow]")
    Console().print(table)


@app.command()
def configure(stage: Path = StageArg,
              effects: Optional[str] = typer.Option(
                  None, "--effects", help="Comma-separated effects to simulate (ao, direct, "
                                          "indirect, emission); '' for none."),
              ao_radius: Optional[float] = typer.Option(
                  None, "--ao-radius", help="AO ray length in stage units (> 0)."),
              camera: Optional[str] = typer.Option(
                  None, "--camera", help="Camera prim path to record as the render camera."),
              resolution: Optional[str] = typer.Option(
                  None, "--resolution", help="WxH in pixels to record on RenderSettings."),
              into: Optional[Path] = typer.Option(
                  None, "--into", help="Write a new layer that sublayers STAGE (STAGE stays "
                                       "untouched). This or --in-place is required."),
              in_place: bool = typer.Option(
                  False, "--in-place", help="Rewrite STAGE itself (its root layer) instead."),
              frame: bool = typer.Option(
                  False, "--frame", help="Add a camera that fits the visible geometry to the "
                                         "frame (3/4 view, clipping range from its depths), "
                                         "render with it and print it; for assets without "
                                         "a camera.")):
    """Write gipipe's settings onto the stage's RenderSettings prim (created when absent):
    into a new layer (--into) or, only when asked, the stage itself (--in-place). Prints the
    layer written, and with --frame the camera it made."""

    tokens = None if effects is None else [t.strip() for t in effects.split(",") if t.strip()]
    written = configure_layer(stage, effects=tokens, ao_radius=ao_radius, camera=camera,
                              resolution=parse_resolution(resolution), into=into,
                              in_place=in_place, frame=frame)
    typer.echo(str(written.path))
    if written.camera is not None:
        typer.echo(written.camera.describe())


@app.command("schema-path")
def schema_path():
    """The folder of gipipe's codeless USD API schema (GipipeRenderSettingsAPI): add it to
    PXR_PLUGINPATH_NAME so usdview, Houdini and other USD tools know gipipe's attributes."""

    typer.echo(str(SCHEMA_DIR))


@app.command()
def preview(stage: Path = StageArg,
            out: Path = typer.Option(..., "--out", help="PNG file to write."),
            camera: Optional[str] = CameraOpt, time: Optional[float] = TimeOpt,
            size: str = typer.Option("960x720", "--size", help="Picture size WxH in pixels."),
            probes: bool = typer.Option(False, "--probes", help="Bake the probe grid (the "
                                        "backend that bakes one, its default preset) and draw "
                                        "it: valid probes as spheres shaded by their "
                                        "irradiance, invalid ones as red crosses.")):
    """An overview picture: geometry seen from outside the camera, its frustum, light gizmos,
    back-facing (orange) and flipped-normal (magenta) triangles."""

    written = preview_stage(stage, out, window_size=parse_resolution(size), time=time,
                            camera=camera, probes=probes)
    typer.echo(str(written))


@app.command()
def render(stage: Path = StageArg,
           backend: str = typer.Option(..., "--backend", help="Backend name (gipipe backends)."),
           preset: str = typer.Option("default", "--preset",
                                      help="Named preset of the backend, or a preset file "
                                           "(FILE.toml, docs/tuning.md; labelled by its stem)."),
           out: Path = typer.Option(Path("out"), "--out", help="Output folder."),
           resolution: Optional[str] = ResolutionOpt, camera: Optional[str] = CameraOpt,
           time: Optional[float] = TimeOpt, frames: Optional[str] = FramesOpt,
           spp: Optional[int] = typer.Option(None, "--spp", help="Samples per pixel (reference)."),
           target_error: Optional[float] = typer.Option(
               None, "--target-error", help="Reference: add sample batches until the mean "
                                            "relative standard error is at most this."),
           time_budget: Optional[float] = typer.Option(
               None, "--time-budget", help="Reference: seconds allowed for --target-error."),
           cache: Optional[str] = typer.Option(
               None, "--cache", help="Reference cache folder (default $GIPIPE_CACHE or "
                                     "~/.cache/gipipe; 'off' disables it)."),
           settings: Optional[list[str]] = typer.Option(None, "--set",
                                                        help="Override a setting: KEY=VALUE.")):
    """Render a stage: writes OUT/<stage>/<backend>/<preset>/aovs.exr and timings.json (a
    shot: OUT/<stage>/<backend>/<preset>/<frame>/ per frame; --time wins over the shot)."""


    overrides = parse_overrides(settings)
    overrides.update(flag_overrides(backend, {"--spp": spp, "--target-error": target_error,
                                              "--time-budget": time_budget, "--cache": cache}))
    folder = render_stage(stage, backend, out, preset=preset, resolution=parse_resolution(resolution),
                          camera=camera, time=time, shot_frames=frames, **overrides)
    typer.echo(str(folder))


@app.command()
def backends():
    """List the registered backends, their presets and the effects they produce (whether each
    can run on this machine: gipipe doctor)."""

    for name in sorted(available_backends()):
        try:
            b = get_backend(name)
            typer.echo(f"{name}: presets {', '.join(b.presets)}; effects "
                       f"{', '.join(sorted(b.effects))}")
        except GipipeError as exc:
            typer.echo(f"{name}: unavailable ({exc})")
    typer.echo("(registered backends; whether each can run here: gipipe doctor)")


@app.command()
def doctor(backends_: Optional[str] = typer.Option(
               None, "--backends", help="Comma-separated backends to check (default: every "
                                        "registered one)."),
           json_out: bool = typer.Option(False, "--json", help="JSON output.")):
    """Whether each backend can run here, and why not: EGL / OpenGL, libLLVM, Mitsuba,
    xatlas, Chromium (the report's browser tests). Exit 1 when a checked backend cannot run."""

    report = check(_backend_list(backends_))
    if json_out:
        typer.echo(json.dumps(report.to_dict(), indent=2))
    else:
        for line in report.lines():
            typer.echo(line)
    raise typer.Exit(report.exit_code)


# --------------------------------------------------------------------------------------------
# Scoring commands (gipipe/scoring/score.py, gate.py, sweep.py, report.py)
# --------------------------------------------------------------------------------------------

def _backend_list(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise GipipeError(f"--backends {text!r}: expected comma-separated names, e.g. ssao,gtao")
    return names


def _executor(scheduler: str | None):
    """Where ``--scheduler`` runs a score's jobs: the Dask cluster's executor
    (`gipipe.distributed.run_on_cluster`), or None (this process; Dask is never imported)."""
    if scheduler is None:
        return None

    return run_on_cluster


BackendsOpt = typer.Option(None, "--backends",
                           help="Comma-separated backends (default: every available one).")
SchedulerOpt = typer.Option(None, "--scheduler", metavar="ADDRESS",
                            help="Run the jobs on this Dask scheduler (tcp://host:8786; stages "
                                 "and --out on a filesystem every worker mounts, docs/cluster.md)."
                                 " Default: in this process, no Dask.")
ReferenceMaterialsOpt = typer.Option(
    "match", "--reference-materials", metavar="match|auto",
    help="match (default): backends that shade every material Lambertian (the real-time ones, "
         "the bake) are scored against a materials=diffuse reference where the stage has "
         "glossy or metallic materials, so their error is light transport, not the material "
         "model; auto: every backend against the reference as is. metrics.csv's "
         "reference_materials column says which.")
FlipOpt = typer.Option(True, "--flip/--no-flip",
                       help="FLIP metrics (default on). They are most of the scoring time: "
                            "HDR-FLIP runs one LDR-FLIP per exposure, up to ~30 on a frame "
                            "with black background (docs/scoring.md).")
SeedOpt = typer.Option(None, "--seed", help="Seed of every Monte Carlo render: the reference "
                                            "(its twin adds 1000003) and any backend with a "
                                            "seed (bake); wins over presets. Default: theirs.")


def _reference_materials(value: str) -> str:
    if value not in ("match", "auto"):
        raise GipipeError(f"--reference-materials {value!r}: expected match or auto")
    return value


UntilOpt = typer.Option(False, "--until-resolved",
                        help="Start the reference at 16 spp (or --spp) and double it until every "
                             "ranked pair is decided or the time budget runs out; a rerun "
                             "resumes from the recorded rounds (docs/scoring.md).")
SkipUnavailableOpt = typer.Option(
    False, "--skip-unavailable",
    help="Leave out what cannot be scored (an unknown backend or preset, a backend in "
         "--backends that produces none of a stage's effects, a stage that does not load) and "
         "list it in the summary. Default: exit 2 naming it, before anything renders.")
TimeBudgetOpt = typer.Option(
    None, "--time-budget", metavar="S",
    help="With --until-resolved: reference render seconds per stage (default 600).")
AllocationOpt = typer.Option(
    None, "--allocation", metavar="adaptive|whole-frame",
    help="With --until-resolved: where each round's reference samples go: adaptive (default: "
         "over pixels by where the open pairs differ and the reference is noisy, after a "
         "whole-frame pilot) or whole-frame (every pixel the same spp).")


def _check_until(until: bool, time_budget, backends, allocation=None) -> str:
    """Bad --until-resolved / --time-budget / --allocation input: one line, exit 2. Returns
    the allocation (default adaptive)."""
    import math


    if allocation is not None:
        if not until:
            raise GipipeError("--allocation: only with --until-resolved")
        if allocation not in ALLOCATIONS:
            raise GipipeError(f"--allocation {allocation!r}: expected "
                              f"{' or '.join(ALLOCATIONS)}")
    allocation = allocation or ALLOCATIONS[0]
    if time_budget is not None:
        if not until:
            raise GipipeError("--time-budget: only with --until-resolved")
        if not (math.isfinite(time_budget) and time_budget > 0):
            raise GipipeError(f"--time-budget {time_budget:g}: must be a number of seconds > 0")
    if not until:
        return allocation
    if backends is not None:

        approximations = [b for b in dict.fromkeys(backends) if b != "reference"]
        if len(approximations) < 2:
            raise GipipeError(f"--until-resolved --backends {','.join(backends)}: needs at "
                              "least two approximations to rank")
        known = available_backends()
        unknown = [b for b in approximations if b not in known]
        if unknown:
            raise GipipeError(f"--backends: unknown backend {unknown[0]!r}; available: "
                              f"{', '.join(sorted(known))}")
    return allocation


@app.command()
def score(stages: list[Path] = typer.Argument(..., help="USD stages or folders of stages."),
          backends_: Optional[str] = BackendsOpt,
          preset: Optional[str] = typer.Option(None, "--preset",
                                               help="Preset of every backend (default: default)"
                                                    "; or a preset file (FILE.toml, "
                                                    "docs/tuning.md) for its backend, which "
                                                    "--backends then defaults to."),
          resolution: Optional[str] = ResolutionOpt,
          spp: Optional[int] = typer.Option(None, "--spp", help="Reference samples per pixel "
                                                                "(wins over the stage)."),
          out: Path = typer.Option(..., "--out", help="Output folder (metrics.csv, images)."),
          scheduler: Optional[str] = SchedulerOpt, flip: bool = FlipOpt,
          reference_materials: str = ReferenceMaterialsOpt,
          seed: Optional[int] = SeedOpt, frames: Optional[str] = FramesOpt,
          merge: bool = typer.Option(False, "--merge",
                                     help="Keep the rows OUT/metrics.csv and rankings.csv hold "
                                          "for stages this command does not score (a stage "
                                          "scored again replaces its own), so batches at "
                                          "different resolutions share one folder and report."),
          until: bool = UntilOpt, time_budget: Optional[float] = TimeBudgetOpt,
          allocation: Optional[str] = AllocationOpt,
          skip_unavailable: bool = SkipUnavailableOpt):
    """Score backends against the reference: OUT/metrics.csv, error EXRs and heat maps.

    Rerunning the same command resumes: finished jobs are not recomputed."""

    if spp is not None and spp < 1:
        raise GipipeError(f"--spp {spp}: must be >= 1")
    backends = _backend_list(backends_)
    presets = preset_files = None
    if is_preset_file(preset):
        backends, presets, preset_files = score_presets([preset], backends)
        preset = None
    allocation = _check_until(until, time_budget, backends, allocation)
    if frames is not None:

        parse_frames(frames)   # bad --frames: one line before any stage is opened
    options = ScoreOptions(out=out, backends=backends, preset=preset, presets=presets,
                           preset_files=preset_files,
                           resolution=parse_resolution(resolution), spp=spp,
                           scheduler=scheduler, flip=flip, seed=seed,
                           reference_materials=_reference_materials(reference_materials),
                           until_resolved=until, time_budget_s=time_budget, frames=frames,
                           merge=merge, skip_unavailable=skip_unavailable,
                           allocation=allocation)
    summary = run_score(stages, options, executor=_executor(scheduler))
    print_summary(summary)
    raise typer.Exit(summary.exit_code)


@app.command()
def sweep(stages: list[Path] = typer.Argument(..., help="USD stages or folders of stages."),
          backends_: Optional[str] = BackendsOpt,
          resolution: Optional[str] = ResolutionOpt,
          spp: Optional[int] = typer.Option(None, "--spp", help="Reference samples per pixel "
                                                                "(the converged end)."),
          out: Path = typer.Option(..., "--out", help="Output folder."),
          scheduler: Optional[str] = SchedulerOpt, flip: bool = FlipOpt,
          reference_materials: str = ReferenceMaterialsOpt,
          frames: Optional[str] = FramesOpt,
          preset_files: Optional[list[Path]] = typer.Option(
              None, "--preset", metavar="FILE.toml",
              help="Also sweep this preset file (docs/tuning.md) with its backend's built-in "
                   "presets; repeatable."),
          until: bool = UntilOpt, time_budget: Optional[float] = TimeBudgetOpt,
          allocation: Optional[str] = AllocationOpt,
          skip_unavailable: bool = SkipUnavailableOpt):
    """Accuracy vs time: every preset, the reference at 1, 4, 16... spp; pareto.csv + plots."""

    if spp is not None and spp < 1:
        raise GipipeError(f"--spp {spp}: must be >= 1")
    backends, files = _backend_list(backends_), None
    allocation = _check_until(until, time_budget, backends, allocation)
    if preset_files:
        named = [str(f) for f in preset_files if not is_preset_file(str(f))]
        if named:
            raise GipipeError(f"--preset {named[0]}: sweep scores every built-in preset; "
                              "--preset adds preset files (FILE.toml)")
        _, _, files = score_presets(preset_files, backends or default_backends())
    if frames is not None:

        parse_frames(frames)   # bad --frames: one line before any stage is opened
    options = ScoreOptions(out=out, backends=backends, preset_files=files,
                           resolution=parse_resolution(resolution), spp=spp,
                           scheduler=scheduler, flip=flip,
                           reference_materials=_reference_materials(reference_materials),
                           until_resolved=until, time_budget_s=time_budget,
                           frames=frames, skip_unavailable=skip_unavailable,
                           allocation=allocation)
    result = run_sweep(stages, options, executor=_executor(scheduler))
    print_summary(result.score)
    if result.pareto_csv is not None:
        typer.echo(f"{result.pareto_csv} ({len(result.plots)} plot files in {out / 'plots'})")
    raise typer.Exit(result.score.exit_code)


@app.command()
def tune(stages: list[Path] = typer.Argument(..., help="USD stages (or folders) to tune on."),
         backend: str = typer.Option(..., "--backend", help="Real-time backend to tune: one "
                                     "whose settings declare tuned fields (docs/settings.md)."),
         budget_ms: Optional[float] = typer.Option(
             None, "--budget-ms", help="Time per frame allowed, ms (the mean over the stages "
                                       "of what metrics.csv's time_ms measures). Default: any."),
         check: Optional[list[Path]] = typer.Option(
             None, "--check", metavar="STAGE", help="Held-out stage: scores the tuned preset "
                                                    "on it too (repeatable)."),
         fields: Optional[str] = typer.Option(
             None, "--fields", help="Comma-separated settings to tune (default: every tuned "
                                    "field of the backend, docs/tuning.md)."),
         max_evals: int = typer.Option(DEFAULT_MAX_EVALS, "--max-evals",
                                       help="At most this many settings rendered."),
         resolution: Optional[str] = typer.Option(
             "x".join(map(str, DEFAULT_RESOLUTION)), "--resolution",
             help="WxH in pixels (wins over RenderSettings)."),
         spp: int = typer.Option(DEFAULT_SPP, "--spp", help="Reference samples per pixel."),
         seed: Optional[int] = SeedOpt,
         frames: Optional[str] = FramesOpt,
         max_flicker: Optional[float] = typer.Option(
             None, "--max-flicker", help="AO flicker allowed (the mean over the shots of "
                                         "metrics.csv's flicker row, docs/scoring.md); a "
                                         "setting over it is never chosen. Default: any."),
         out: Path = typer.Option(..., "--out", help="Output folder.")):
    """Search a backend's settings for the lowest AO error against the reference under a time
    budget; writes OUT/<backend>-tuned.toml (for --preset FILE) and OUT/tune.csv.

    Rerunning the same command resumes: settings already scored are not rendered again."""

    names = None if fields is None else tuple(f.strip() for f in fields.split(",") if f.strip())
    options = TuneOptions(out=out, backend=backend, budget_ms=budget_ms, fields=names,
                          max_evals=max_evals, check=tuple(check or ()),
                          resolution=parse_resolution(resolution), spp=spp, seed=seed,
                          frames=frames, max_flicker=max_flicker)
    print_tune(run_tune(stages, options))


@app.command()
def report(folder: Path = typer.Argument(..., help="Output folder of gipipe score / sweep.")):
    """Write FOLDER/report.html (offline: images are the PNGs in FOLDER)."""

    typer.echo(str(build_report(folder)))


@app.command()
def gate(metrics: Path = typer.Argument(..., help="A score folder (its images against a "
                                                  "baseline folder), or an EXR with "
                                                  "--image-test."),
         baseline: Path = typer.Option(..., "--baseline", help="Baseline folder (or EXR)."),
         rules: Optional[Path] = typer.Option(None, "--rules", help="Tolerances (TOML); see "
                                                                    "docs/scoring.md."),
         update: bool = typer.Option(False, "--update", help="Write the baseline folder from the "
                                     "run (the first time, and after an intended change)."),
         image_test: Optional[str] = typer.Option(None, "--image-test",
                                                  help="Compare two EXRs instead: blender "
                                                       "(deterministic) or mitsuba (Monte "
                                                       "Carlo, uses <layer>_var)."),
         junit: Optional[Path] = typer.Option(None, "--junit", help="Also write JUnit XML: one "
                                              "test case per stage/backend/AOV (docs/ci.md)."),
         summary: Optional[Path] = typer.Option(None, "--summary", help="Also write a Markdown "
                                                "summary of regressions and improvements."),
         report_url: Optional[str] = typer.Option(None, "--report-url", help="Link the summary's "
                                                  "rows to this report page.")):
    """CI regression gate: exit 0 pass, 1 a change / NaN / missing job, 2 bad input."""

    if image_test is not None:

        if junit is not None or summary is not None:
            raise GipipeError("--junit and --summary report the folder gate; they do not "
                              "apply with --image-test")

        results = gate_images(metrics, baseline, image_test)
        print_image_gate(results)
        raise typer.Exit(0 if all(r.passed for _, r in results) else 1)

    if not metrics.is_dir():
        raise GipipeError(CSV_GATE_RETIRED.format(path=metrics) if metrics.suffix == ".csv"
                          else f"{metrics}: not a score folder (gipipe score --out DIR)")
    if update:
        typer.echo(f"baseline written: {write_folder_baseline(metrics, baseline)}")
        raise typer.Exit(0)
    report = gate_folder(metrics, baseline, load_image_rules(rules))
    print_gate(report, metrics, baseline)
    if junit is not None or summary is not None:

        if junit is not None:
            write_junit(junit, report)
        if summary is not None:
            write_summary(summary, report, metrics, baseline, report_url)
    raise typer.Exit(0 if report.passed else 1)


def _click_exception_types() -> tuple[tuple[type, ...], tuple[type, ...]]:
    """Usage and Click exception classes of typer's click: its vendored copy (typer >= 0.2x)
    and/or a separately installed click (dask pulls one in); either may be the one in use."""
    usage, errors = [], []
    for module in ("typer._click.exceptions", "click.exceptions"):
        try:
            mod = __import__(module, fromlist=["UsageError", "ClickException"])
        except ImportError:
            continue
        usage.append(mod.UsageError)
        errors.append(mod.ClickException)
    return tuple(usage), tuple(errors)


def one_line(text) -> str:
    """An error message as one printable line: control characters (a newline in a file or prim
    name) are written as their escapes, ``\\n``, so the error stays one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


def main(argv: list[str] | None = None) -> int:
    """Console entry point: one-line errors with exit code 2, never a traceback."""
    logging.basicConfig(level=os.environ.get("GIPIPE_LOG", "INFO"), format="gipipe: %(message)s",
                        stream=sys.stderr)

    try:

        budget_bytes()   # a bad $GIPIPE_SHADOW_CACHE_MB is named before any work
        # Without standalone mode click returns (not raises) the code of a `typer.Exit`.
        with once_per_run(logging.getLogger("gipipe")):
            code = app(args=argv, standalone_mode=False)
        if isinstance(code, int):
            return code
    except GipipeError as exc:
        typer.echo(f"gipipe: error: {one_line(exc)}", err=True)
        return exc.exit_code
    except (typer.Exit, SystemExit) as exc:
        code = getattr(exc, "exit_code", getattr(exc, "code", 0))
        return int(code or 0)
    except typer.Abort:
        typer.echo("gipipe: aborted", err=True)
        return 130
    except Exception as exc:  # click usage errors and anything unexpected: still one line
        usage, click_error = _click_exception_types()
        if isinstance(exc, usage):
            typer.echo(f"gipipe: error: {one_line(exc.format_message())}", err=True)
            return 2
        if isinstance(exc, click_error):
            typer.echo(f"gipipe: error: {one_line(exc.format_message())}", err=True)
            return exc.exit_code
        if os.environ.get("GIPIPE_DEBUG"):
            raise
        typer.echo(f"gipipe: internal error: {type(exc).__name__}: {' '.join(str(exc).split())}"
                   " (set GIPIPE_DEBUG=1 for a traceback)", err=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
