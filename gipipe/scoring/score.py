"""``gipipe score``: every backend against the path-traced reference, per stage and AOV.

For each stage: load it, render the reference once (or take it from the reference cache), render
an independent reference (another seed) to measure the reference's own noise floor, render each
backend, and for every AOV both produced compute `gipipe.scoring.metrics` on all pixels and on a
band of ``edge_band_px`` pixels around depth discontinuities. Outputs, all under ``--out DIR``:

    DIR/<stage>/<backend>/<preset>/aovs.exr, timings.json, <aov>.png   the output contract
    DIR/<stage>/<backend>/<preset>/errors_<aov>.exr   layers error_abs.*, error_rel.*, flip.Y
    DIR/<stage>/<backend>/<preset>/error_<aov>.png, flip_<aov>.png       heat maps (magma)
    DIR/metrics.csv                                                    tidy rows (gipipe.io.csv)
    DIR/_jobs/<stage>/<backend>/<preset>.json                          finished-job records

A shot (`gipipe.shot`: ``--frames START:END[:STEP]``, or ``stage``: its time range) is one
graph per frame (a `gipipe.shot.ShotFrame` unit: the stage loaded at that time code), each with
its reference, jobs and records, every path above one ``<frame>`` folder deeper
(``.../<preset>/f0003/``, ``_jobs/<stage>/<backend>/<preset>/f0003.json``,
``DIR/<stage>/regions_f0003.exr``); `shot_rows` then adds the shot's aggregates over frames
and the flicker of every approximation (`gipipe.scoring.temporal`) from what the frames wrote.

A batch never loses work: `StageJobs` is a stage's job graph, run by `gipipe.jobs` (here or on
a Dask cluster). Each job (one render and its metrics) is recorded as soon as it finishes,
atomically; a rerun of the same command skips jobs whose record matches (`gipipe.jobs.job_key`
of the scene digest, settings, the reference's settings and the code versions) and the final
``metrics.csv`` is rebuilt from the records, so it equals the one an uninterrupted run writes.
Two processes on one ``--out`` take a per-job file lock (``fcntl.flock``), so no job runs twice
at once and no file is half-written. Every path part is `gipipe.io.outputs.safe_name`-d.

The reference is two independent renders (seeds s and s + `NOISE_SEED_OFFSET`); every backend
is scored against their mean (half the variance of either), with the peaks and HDR-FLIP
exposures taken from that mean over the ``surfaces`` region. Each AOV gets ``mse_debiased`` and
``mse_stderr`` rows (`gipipe.scoring.metrics.mse_debiased`); an MSE row is ``resolved`` when its
standard error is under `RESOLVED_REL_STDERR` of the debiased value (RMSE, PSNR and the debiased
rows inherit it); relMSE, SMAPE, SSIM and FLIP rows carry a ``noise_band`` (the same metric against
each reference alone) and are resolved when it is under that fraction of the error. The
``reference-noise`` rows score the second render against the first. On a stage with a dark room
the indirect AOV also gets ``leak`` rows (region ``dark``, `leak_rows`: the light a backend puts
where the reference has almost none, docs/scoring.md). ``DIR/rankings.csv`` ranks
every pair of approximations per (stage, AOV, region) by the paired MSE difference and its
standard error (`rank_pairs`, docs/scoring.md).

Materials: a backend that shades every material Lambertian (``shading = "diffuse"``: the
real-time backends and the bake) is scored, by default (``reference_materials="match"``),
against a second reference rendered with ``materials="diffuse"`` when the stage has materials the
reference renders principled (metallic, or rougher than 0.5 is not) and the plan has an effect a
BSDF shades (direct or indirect light; AO and emission read no material, so a plan of those
renders one reference): its error then measures light transport, not the material model it
lacks. That reference is recorded under the preset ``<preset>-diffuse``; each row's ``reference_materials`` column says which one it was scored
against (``principled``: the reference rendered some material principled; ``diffuse``: all
Lambertian). ``reference_materials="auto"`` scores every backend against the reference as is.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gipipe import __version__
from gipipe.backends.base import RenderResult
from gipipe.backends.mitsuba.reference import MAX_SPP, PixelMoments, relative_standard_error
from gipipe.backends.registry import available_backends, get_backend, is_monte_carlo
from gipipe.errors import GipipeError, StageError
from gipipe.io.aovs import FILE as AOVS_FILE
from gipipe.io.atomic import atomic_path
from gipipe.io.csv import read_metrics, write_metrics
from gipipe.io.exr import write_layers
from gipipe.io.outputs import NOISE_BACKEND, REFERENCE, output_dir, safe_name, write_png
from gipipe.io.pareto import spp_label
from gipipe.io.rankings import FILE as RANKINGS_FILE, read_rankings, write_rankings
from gipipe.io.regions import write_regions
from gipipe.io.scene_warnings import warning_lines, write_warnings
from gipipe.jobs import (JOBS_DIR, Batch, JobId, job_key, job_lock, read_record, run_local,
                         write_record)
from gipipe.progress import batch_progress
from gipipe.render import (load_reference, no_effects_message, read_result, render_scene,
                           write_result)
from gipipe.scene import load_stage
from gipipe.scoring import allocation as A, metrics as M
from gipipe.scoring.regions import EDGE_BAND_PX, geometry_regions
from gipipe.scoring.temporal import flicker_rows, frame_geometry, reproject
from gipipe.shot import ShotFrame, shot_aggregates, shot_units

log = logging.getLogger("gipipe")

NOISE_SEED_OFFSET = 1_000_003   # far from any seed a user would pick by hand
# An error is resolved when the reference's noise moves it by under 10 % (its standard error or
# its noise band against the error): then the reference is converged enough to quote the value.
RESOLVED_REL_STDERR = 0.1
# Metrics whose noise is measured by scoring against each of the two references alone.
NOISE_BAND_METRICS = ("relmse", "smape", "ssim")   # and every flip_* row
# The split-reference check: a |z| above this between the two references' deltas says the
# variance layers understate the noise (heavy tails, fireflies).
SPLIT_Z_LIMIT = 3.0
# --until-resolved: a tie counts as decided when the pair is equivalent, |delta| + 2 SE below
# this practical tolerance (the folder gate's [images] defaults: 1 % of the larger MSE + 1e-7).
EQUIVALENCE_REL = 0.01
EQUIVALENCE_ABS = 1e-7
UNTIL_START_SPP = 16            # --until-resolved: the first round's spp per reference
UNTIL_TIME_BUDGET_S = 600.0     # --until-resolved: default reference time per stage, seconds
# --until-resolved adds samples with new seeds; round k of a chain uses seed + k * this offset.
BATCH_SEED_OFFSET = 2_000_003
# --until-resolved: where a round's samples go. "adaptive": after the whole-frame pilot, each
# batch's samples over pixels by the Neyman weights of the open questions
# (`gipipe.scoring.allocation`); "whole-frame": every pixel the same spp.
ALLOCATIONS = ("adaptive", "whole-frame")
# The GL backends sample each pixel at its centre; a reference that box-filters the pixel
# differs from them at every edge by its coverage fraction, which is filter mismatch, not GI
# (on the 32x32 Cornell box most of the beauty MSE). So the score's references sample the pixel
# centre too; ``ScoreOptions.overrides={"reference": {"pixel_sampling": "box"}}`` overrides it.
SCORE_PIXEL_SAMPLING = "centre"
RANKING_REGIONS = ("surfaces",)   # the regions rankings.csv ranks (GI, not antialiasing)
PSNR_CAP_DB = 100.0             # identical images: a finite stand-in for +inf (gates reject inf)
STAGE_SUFFIXES = (".usda", ".usdc", ".usd", ".usdz")
LEAK_AOV = "indirect"           # the AOV the leak rows measure
                                # (gipipe.scoring.metrics.leak_metrics)
# Part of every score job's key: a change to the dark region's rule rescores every job.
LEAK_RULE = (M.LEAK_DARK_FRACTION, M.LEAK_MIN_PIXELS, M.LEAK_MIN_SHARE, M.DARK_NEIGHBOURHOOD_PX)


# --------------------------------------------------------------------------------------------
# Metrics of one render against the reference
# --------------------------------------------------------------------------------------------

def _finite_metric(name: str, value: float) -> float:
    if name == "psnr" and value == math.inf:
        return PSNR_CAP_DB
    return min(value, PSNR_CAP_DB) if name == "psnr" else value


def score_aovs(test: RenderResult, reference: RenderResult, regions: dict, folder: Path | None,
               flip: bool = True) -> list[dict]:
    """Metric rows (partial: no stage/time columns) for every AOV in both renders and every
    region (name -> (h, w) bool mask, None for all pixels); writes the error maps into
    ``folder`` when given. ``flip`` False leaves FLIP out (rows, EXR layer and heat map).

    ``reference`` is the mean reference when it has ``halves``: then relMSE/SMAPE/SSIM/FLIP rows
    get a ``noise_band`` (the metric against each half, differenced). With a variance layer every
    region gets ``mse_debiased`` and ``mse_stderr`` rows. Peaks (PSNR, SSIM) and HDR-FLIP's
    exposures come from the reference over the ``surfaces`` region. A non-finite image raises
    `MetricError`."""
    rows = []
    for aov in (a for a in reference.aovs if a in test.aovs):
        x, y = test.aovs[aov].data, reference.aovs[aov].data
        if x.shape != y.shape:
            raise M.MetricError(f"{test.backend}/{aov}: shape {x.shape} differs from the "
                                f"reference's {y.shape}")
        for name, image in (("test", x), ("reference", y)):
            if not np.all(np.isfinite(image)):
                raise M.MetricError(f"{test.backend}/{test.preset}: {aov} has NaN/Inf pixels "
                                    f"({name})")
        scalar = aov == "ao"
        surfaces = regions.get("surfaces")
        peak = 1.0 if scalar else M.reference_peak(y, surfaces)
        exposures = None if scalar else M.reference_exposures(y, surfaces)

        def against(target: np.ndarray):
            """(region -> metric values, FLIP map) of ``x`` against ``target``."""
            flip_error = M.flip_map(x, target, M.flip_mode(aov), exposures) if flip else None
            ssim_full = M.ssim_map(x, target, peak)
            return {region: M.score_image(x, target, aov, mask=mask, flip_error=flip_error,
                                          ssim_full=ssim_full, flip=flip, peak=peak)
                    for region, mask in regions.items()}, flip_error

        values, flip_error = against(y)
        halves = None
        if reference.halves is not None and all(aov in h.aovs for h in reference.halves):
            halves = [against(h.aovs[aov].data)[0] for h in reference.halves]
        variance = reference.variances.get(aov)
        for region, mask in regions.items():
            region_values = dict(values[region])
            if variance is not None:
                debiased, stderr = M.mse_debiased(x, y, variance, mask)
                region_values.update(mse_debiased=debiased, mse_stderr=stderr)
            for metric, value in region_values.items():
                row = {"aov": aov, "region": region, "metric": metric,
                       "value": _finite_metric(metric, value)}
                if halves is not None and _has_noise_band(metric):
                    row["noise_band"] = abs(_finite_metric(metric, halves[0][region][metric])
                                            - _finite_metric(metric, halves[1][region][metric]))
                rows.append(row)
        if aov == LEAK_AOV:
            rows += leak_rows(x, reference, surfaces)
        if folder is not None:
            write_error_maps(folder, aov, x, y, flip_error)
    return rows


def received_light(reference: RenderResult) -> np.ndarray:
    """(h, w, 3) the light ``reference``'s surfaces receive: its direct plus indirect radiance
    (the AOVs of the two it has)."""
    parts = [reference.aovs[a].data for a in ("direct", LEAK_AOV) if a in reference.aovs]
    return parts[0] if len(parts) == 1 else parts[0] + parts[1]


def leak_rows(test: np.ndarray, reference: RenderResult, surfaces) -> list[dict]:
    """The ``leak`` and ``leak_rel`` rows (region `metrics.DARK_REGION`) of an indirect image
    against the (mean) reference, none when the stage has no dark region
    (`gipipe.scoring.metrics.dark_region`, of `received_light`). With the reference's ``halves``,
    each row's ``noise_band`` is the same metric with the dark region taken from each half alone,
    differenced: how much the reference's noise moves the region's edge."""
    values = M.leak_metrics(test, received_light(reference), surfaces)
    halves = reference.halves
    bands = None
    if halves is not None and all(LEAK_AOV in h.aovs for h in halves):
        bands = [M.leak_metrics(test, received_light(h), surfaces) for h in halves]
    rows = []
    for metric, value in values.items():
        row = {"aov": LEAK_AOV, "region": M.DARK_REGION, "metric": metric, "value": value}
        if bands is not None and all(metric in b for b in bands):
            row["noise_band"] = abs(bands[0][metric] - bands[1][metric])
        rows.append(row)
    return rows


def _has_noise_band(metric: str) -> bool:
    return metric in NOISE_BAND_METRICS or metric.startswith("flip_")


def write_error_maps(folder: Path, aov: str, test: np.ndarray, reference: np.ndarray,
                     flip: np.ndarray | None) -> None:
    """errors_<aov>.exr (error_abs, error_rel, flip layers) and magma PNG heat maps (no flip
    layer or heat map when ``flip`` is None)."""
    maps = M.error_maps(test, reference)
    if flip is None:
        write_layers(folder / f"errors_{aov}.exr", maps, {"gipipe:aov": aov})
        (folder / f"flip_{aov}.png").unlink(missing_ok=True)   # from an earlier run with FLIP
    else:
        write_layers(folder / f"errors_{aov}.exr", {**maps, "flip": flip},
                     {"gipipe:aov": aov, "gipipe:flip_mode": M.flip_mode(aov)})
    abs_error = maps["error_abs"] if maps["error_abs"].ndim == 2 else maps["error_abs"].max(2)
    # AO lives in [0, 1]; radiance heat maps are scaled to the reference's 99th percentile.
    scale = 1.0 if aov == "ao" else max(float(np.percentile(reference, 99)), 1e-12)
    write_png(folder / f"error_{aov}.png", heat_map(abs_error / scale))
    if flip is not None:
        write_png(folder / f"flip_{aov}.png", heat_map(flip))


def heat_map(values: np.ndarray) -> np.ndarray:
    """(h, w) values in [0, 1] -> (h, w, 3) uint8 magma (matplotlib's colour map)."""
    from matplotlib import colormaps

    v = np.clip(np.nan_to_num(np.asarray(values, np.float64)), 0.0, 1.0)
    return (colormaps["magma"](v)[..., :3] * 255 + 0.5).astype(np.uint8)


def reference_rel_stderr(reference: RenderResult,
                         noise: RenderResult | None) -> dict[str, float]:
    """Relative standard error of the reference per AOV, by the reference backend's own
    definition (`gipipe.backends.mitsuba.reference.relative_standard_error`, the quantity its
    ``target_error`` stops on): mean(sqrt(variance)) / mean(|value|) over pixels and channels.

    From the reference's own variance layer when it has one; else from the independent second
    render, whose difference has twice the variance: var ~ (r1 - r2)^2 / 2 per pixel.
    """

    out = {}
    for aov, y in reference.images.items():
        if reference.aovs[aov].variance is not None:
            var = reference.aovs[aov].variance.astype(np.float64)
        elif noise is not None and aov in noise.aovs:
            var = (noise.aovs[aov].data.astype(np.float64) - y) ** 2 / 2
        else:
            continue
        value = relative_standard_error(y.astype(np.float64), var)
        if math.isfinite(value):
            out[aov] = value
    return out


# --------------------------------------------------------------------------------------------
# The score of a set of stages
# --------------------------------------------------------------------------------------------

@dataclass
class ScoreOptions:
    """backends: names (default: every available one but the reference); preset: the preset
    for every backend (default "default"; a default backend without it is left out, a named one
    refused: `check_requests`); spp: samples per pixel of the reference (default: its
    preset's)."""

    out: Path
    backends: tuple[str, ...] | None = None
    preset: str | None = None
    resolution: tuple[int, int] | None = None
    spp: int | None = None
    reference_preset: str = "default"
    edge_band_px: int = EDGE_BAND_PX
    presets: dict[str, tuple[str, ...]] | None = None  # backend -> presets (sweep)
    # backend -> {label: settings values}: presets from files (gipipe.presets), named in presets
    preset_files: dict[str, dict[str, dict]] | None = None
    reference_spps: tuple[int, ...] = ()                # extra reference renders (sweep)
    scheduler: str | None = None  # a running `dask scheduler` (gipipe.distributed); None: here
    flip: bool = True             # FLIP metrics (most of the scoring cost; docs/scoring.md)
    reference_materials: str = "match"   # "match" | "auto" (module doc, Materials)
    seed: int | None = None       # every Monte Carlo seed (reference, its twin, bake); None: presets'
    overrides: dict[str, dict] | None = None  # backend -> settings fields over its preset (API)
    until_resolved: bool = False  # double the reference's spp until every pair is decided
    time_budget_s: float | None = None   # --until-resolved: reference seconds per stage
    allocation: str = "adaptive"  # --until-resolved: "adaptive" or "whole-frame" (ALLOCATIONS)
    frames: str | None = None     # --frames START:END[:STEP] or stage (None: one frame)
    merge: bool = False           # --merge: keep DIR's rows of stages this batch does not score
    # --skip-unavailable: leave out (and list) what `check_requests` refuses instead of exit 2
    skip_unavailable: bool = False


@dataclass
class ScoreSummary:
    metrics_csv: Path | None      # None: no row to write (every stage failed)
    rows: list[dict]
    failures: list[str]
    unresolved: list[str]
    jobs_run: int = 0
    jobs_skipped: int = 0
    input_errors: bool = False  # a stage could not be loaded (bad input)
    rankings: list[dict] = field(default_factory=list)   # rankings.csv rows
    rankings_csv: Path | None = None
    rounds: dict[str, list[dict]] = field(default_factory=dict)  # --until-resolved, per stage
    # stage -> wall seconds this process spent in reference renders (0 for cache reads)
    reference_seconds: dict[str, float] = field(default_factory=dict)
    workers: dict = field(default_factory=dict)   # --scheduler: JobId -> the worker that ran it
    skipped: list[str] = field(default_factory=list)   # --skip-unavailable: what was left out

    @property
    def exit_code(self) -> int:
        """0 all scored; 2 some stage is bad input; 1 some job failed."""
        return 2 if self.input_errors else (1 if self.failures else 0)


def expand_stages(stages) -> list[Path]:
    """Stage files, with folders expanded to the USD files they hold (sorted)."""
    out = []
    for stage in stages:
        path = Path(stage)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix in STAGE_SUFFIXES)
            if not found:
                raise GipipeError(f"{path}: no USD stage (.usda/.usdc/.usd/.usdz) in the folder")
            out += found
        else:
            out.append(path)
    names = {}
    for path in out:
        name = safe_name(path.stem)
        if name in names and names[name] != path:
            raise GipipeError(f"{path} and {names[name]} would write the same output folder "
                              f"{name!r}; rename one")
        names[name] = path
    return out


def default_backends() -> tuple[str, ...]:

    return tuple(sorted(n for n in available_backends() if n != REFERENCE))


def requested_presets(options: ScoreOptions, backend: str) -> tuple[str, ...]:
    """The presets a batch scores of ``backend``: ``options.presets``' (sweep, preset files),
    else ``options.preset`` (default "default")."""
    if options.presets and backend in options.presets:
        return tuple(options.presets[backend])
    return (options.preset or "default",)


def check_requests(stages, options: ScoreOptions) -> tuple[list, ScoreOptions, list[str]]:
    """Every request of a score or sweep that cannot be honoured, found before anything renders:
    returns (the batch units, the options without what was left out, one line per request left
    out).

    Checked: each backend named in ``options.backends`` exists and has the presets asked of it
    (a preset file's label counts); each stage opens and loads; each named backend produces one
    of the effects each stage asks for. A request that fails is a `GipipeError` naming it (exit
    2), or, with ``options.skip_unavailable``, left out with a line saying so. Backends nobody
    named (the default set) that lack the preset or produce none of a stage's effects are left
    out by `StageJobs.jobs`, one log line each; a ``--preset`` that no backend has is an error.
    With ``options.scheduler`` the stages are not opened here (the workers read them; the client
    need not see them): a stage the workers cannot read fails as a job."""

    skipped: list[str] = []

    def refuse(message: str) -> None:
        if not options.skip_unavailable:
            raise GipipeError(message)
        skipped.append(message)

    named = options.backends is not None
    known = available_backends()
    backends = []
    for name in dict.fromkeys(options.backends or default_backends()):
        if name == REFERENCE:
            refuse(f"--backends {REFERENCE}: the reference is what every backend is scored "
                   "against; every score renders it (its noise is the reference-noise rows)")
        elif name in known:
            backends.append(name)
        else:
            refuse(f"--backends: unknown backend {name!r}; available: "
                   f"{', '.join(sorted(known))}")
    scored = []   # backends with at least one of their presets
    for name in backends:
        backend = get_backend(name)
        wanted = requested_presets(options, name)
        missing = [p for p in wanted if p not in backend.presets
                   and (options.preset_files or {}).get(name, {}).get(p) is None]
        if missing and named:
            refuse(f"backend {name} has no preset {missing[0]!r} (presets: "
                   f"{', '.join(backend.presets)})")
        if len(missing) < len(wanted):
            scored.append(name)
    if options.preset and not scored and backends:
        raise GipipeError(f"--preset {options.preset!r}: none of the backends "
                          f"{', '.join(backends)} has it (gipipe backends lists their presets)")
    units = shot_units(expand_stages(stages), options.frames)
    if not options.scheduler:
        usable: dict[str, bool] = {}
        for unit in units:
            if str(unit) in usable:
                continue
            try:
                scene = load_stage(Path(unit), time=getattr(unit, "time", None),
                                   resolution=options.resolution)
            except GipipeError as exc:
                text = str(exc)
                refuse(text if text.startswith(str(unit)) else f"{unit}: {text}")
                usable[str(unit)] = False
                continue
            usable[str(unit)] = True
            for name in scored if named else ():
                if not scene.effects.requested & get_backend(name).effects:
                    refuse(f"{unit}: {no_effects_message(scene, name)}")
        units = [unit for unit in units if usable[str(unit)]]
    if not units or (named and not scored):
        raise GipipeError("nothing left to score: " + "; ".join(skipped))
    return units, dataclasses.replace(options, backends=tuple(backends) if named else None), \
        skipped


@dataclass
class ReferenceState:
    """What every job of a stage needs from its reference job (`StageJobs.root_state`)."""

    reference: RenderResult
    reference_spp: int | None
    regions: dict                     # region -> (h, w) bool mask (None: all pixels)


class StageJobs:
    """The job graph of one stage (a `gipipe.jobs.StageGraph`): the root job renders the
    reference and its noise twin; then one job per backend preset (and the noise floor)."""

    def __init__(self, path: Path, options: ScoreOptions, scene=None):

        # path: a stage file, or a `gipipe.shot.ShotFrame` (one frame of a shot: its time code
        # is loaded, its label joins every job and output path)
        self.time = getattr(path, "time", None)
        self.frame: str | None = getattr(path, "label", None)
        self.path, self.options = Path(path), options
        # scene: already loaded from ``path`` (a Dask worker keeps the scenes it scores)
        self.scene = scene if scene is not None else load_stage(
            self.path, time=self.time, resolution=options.resolution)
        self.name = self.scene.name
        self.digest = self.scene.digest()
        self._regions: dict | None = None
        self.reference: RenderResult | None = None
        self.noise: RenderResult | None = None
        self.reference_spp: int | None = None
        self.diffuse_reference: RenderResult | None = None   # materials=diffuse (module doc)
        self.rendered: dict[tuple[str, str], RenderResult] = {}  # (backend, settings) -> render
        self.records: list[dict] = []
        self.ran = self.skipped = 0
        self.spp: int | None = None          # the reference's spp this round (--until-resolved)
        # --until-resolved: batch settings (JSON) -> (that sample batch, its render seconds)
        self.batches: dict[str, tuple[RenderResult, float]] = {}
        # Reference render seconds: wall time in this process; with --until-resolved the
        # recorded render time of the batches the current round's references are made of.
        self.reference_seconds = 0.0
        # --until-resolved, adaptive: batch index -> {integrator: (h, w) samples per pixel}
        self.allocations: dict[int, dict[str, np.ndarray]] = {}
        self.adaptive_round: dict = {}   # what this round's adaptive estimate is made of

    # -- helpers ------------------------------------------------------------------------------
    @property
    def regions(self) -> dict:
        """Region name -> (h, w) bool mask (None: all pixels): ``all``, ``surfaces`` and
        ``edges`` (each left out when it selects no pixel, or without geometry AOVs)."""
        if self._regions is None:
            self._regions = {"all": None}
            found = geometry_regions(self.scene)
            if found is not None:
                depth, surfaces = found
                band = M.edge_band(depth, self.options.edge_band_px,
                                   self.scene.camera.projection == "perspective")
                for name, mask in (("surfaces", surfaces), ("edges", band)):
                    if mask.any():
                        self._regions[name] = mask
        return self._regions

    @property
    def band(self) -> np.ndarray | None:
        return self.regions.get("edges")

    def write_regions(self) -> None:
        """``DIR/<stage>/regions.exr`` (a frame: `gipipe.io.regions.regions_file`): the masks of
        `regions` as 0/1 layers (the folder gate measures the ``surfaces`` from it)."""
        write_regions(self.options.out, self.name, self.frame, self.regions,
                      self.options.edge_band_px)

    def _reference_settings(self, seed_offset: int = 0, spp: int | None = None):

        backend = get_backend(REFERENCE)
        backend.check_available()
        declared = backend.Settings.field_with_role
        overrides = {}
        if declared("pixel_sampling"):
            overrides[declared("pixel_sampling")] = SCORE_PIXEL_SAMPLING
        spp = spp if spp is not None else (self.spp or self.options.spp)
        if spp is not None:
            overrides[declared("spp")] = spp
        overrides.update((self.options.overrides or {}).get(REFERENCE, {}))
        settings = backend.settings_for(self.options.reference_preset, self.scene, **overrides)
        if self.options.seed is not None and declared("seed"):
            settings = settings.replace_role("seed", int(self.options.seed))
        if seed_offset:
            if not declared("seed"):
                return None
            settings = settings.replace_role("seed", int(settings.role_value("seed")) + seed_offset)
        return settings

    def _backend_settings(self, backend: str, preset: str):
        """A backend's settings for ``preset`` and ``options.overrides``, with ``--seed`` as the
        seed of a Monte Carlo backend (`is_monte_carlo`: bake; a screen-space backend's seed
        picks a fixed sample pattern, part of what is scored, and stays)."""

        found = get_backend(backend)
        settings = found.settings_for(preset, self.scene,
                                      preset_values=self._preset_values(backend, preset),
                                      **(self.options.overrides or {}).get(backend, {}))
        if self.options.seed is not None and settings.field_with_role("seed") and \
                is_monte_carlo(found):
            settings = settings.replace_role("seed", int(self.options.seed))
        return settings

    def _render(self, backend: str, preset: str, settings) -> RenderResult:
        """Render once per (backend, settings): presets that resolve alike share the render."""
        memo = (backend, settings.to_json())
        if memo not in self.rendered:
            result = render_scene(self.scene, backend, preset, settings=settings)
            for line in result.log:
                log.info("%s/%s/%s: %s", self.name, backend, preset, line)
            self.rendered[memo] = result
        return self.rendered[memo]

    def _preset_values(self, backend: str, preset: str) -> dict | None:
        """The settings of a preset file labelled ``preset`` (None: a built-in preset)."""
        return (self.options.preset_files or {}).get(backend, {}).get(preset)

    def _reference_render(self, settings, preset: str) -> RenderResult:
        """A reference render; the reference backend keeps its own cache (keyed by scene
        digest and settings, under $GIPIPE_CACHE or ~/.cache/gipipe), so a stage scored again,
        or by another command, is not path traced twice. With ``--until-resolved`` the render
        is built from recorded sample batches (`_accumulated`)."""
        if self.options.until_resolved and settings.field_with_role("seed") and \
                self._batch_index(settings.spp) is not None:
            if self.adaptive and self._batch_index(settings.spp) > 0:
                return self._adaptive(settings)
            return self._accumulated(settings)
        started = time.perf_counter()
        try:   # labelled as the reference it is (``<preset>-diffuse``) in logs and results
            return self._render(REFERENCE, preset, settings)
        finally:
            self.reference_seconds += time.perf_counter() - started

    def _batch_index(self, spp: int) -> int | None:
        """k where ``spp`` = first round's spp x 2^k (the --until-resolved ladder), else None."""
        first = self.options.spp or UNTIL_START_SPP
        k = round(math.log2(spp / first)) if spp >= first else -1
        return k if k >= 0 and first << k == spp else None

    def _accumulated(self, settings) -> RenderResult:
        """The ``--until-resolved`` reference at ``settings.spp`` = n0 2^k: batch 0 (n0 spp,
        the settings' seed), then each batch k >= 1 adds as many samples as all before it
        (n0 2^(k-1) spp, seed + k `BATCH_SEED_OFFSET`), the estimate at 2n being the mean of the
        one at n and that batch (two equal-spp estimates: variance (v1 + v2) / 4). So the
        reference costs its final spp once, and every batch is recorded (`_reference_batch`):
        a killed run, or the next round on another Dask worker, reads the batches back."""
        k = self._batch_index(settings.spp)
        if k == 0:
            return self._reference_batch(settings)
        half = settings.spp // 2
        previous = self._accumulated(settings.replace(spp=half))
        extra = self._reference_batch(settings.replace(
            spp=half, seed=int(settings.seed) + k * BATCH_SEED_OFFSET))
        merged = RenderResult.mean_of(previous, extra)
        merged.halves, merged.settings = None, settings
        return merged

    def _reference_batch(self, settings) -> RenderResult:
        """One sample batch of the ``--until-resolved`` reference, read back from its record or
        rendered and recorded: ``DIR/_jobs/<stage>/reference/batch-<key>.json`` (spp, seed,
        render seconds) and the images in ``DIR/_jobs/<stage>/reference/batch-<key>/``. The
        batch is always the one read back, so a resumed run scores the same float32 images as
        an uninterrupted one. Its render seconds count towards the time budget when read back
        too: the budget is the stage's reference time, whichever process spent it."""
        memo = settings.to_json()
        if memo in self.batches:
            batch, seconds = self.batches[memo]
            self.reference_seconds += seconds
            return batch
        key = job_key(kind="reference-batch", digest=self.digest, settings=memo)
        job = JobId(self.name, REFERENCE, f"batch-{key[:16]}")
        root = Path(self.options.out) / JOBS_DIR
        folder = output_dir(root, self.name, REFERENCE, job.preset)
        with job_lock(self.options.out, job):
            record = read_record(self.options.out, job, key)
            batch = None
            if record is not None:
                with contextlib.suppress(OSError, ValueError):
                    batch = read_result(folder)
            if batch is None:
                started = time.perf_counter()
                rendered = render_scene(self.scene, REFERENCE, self.options.reference_preset,
                                        settings=settings)
                seconds = time.perf_counter() - started
                for line in rendered.log:
                    log.info("%s/%s/%s: %s", self.name, REFERENCE, job.preset, line)
                write_result(rendered, root, self.name, REFERENCE, job.preset)
                record = write_record(self.options.out, job, key, [], spp=settings.spp,
                                      seed=settings.seed, seconds=seconds)
                batch = read_result(folder)
        batch.settings = settings
        self.reference_seconds += float(record["seconds"])
        self.batches[memo] = (batch, float(record["seconds"]))
        return batch

    @property
    def adaptive(self) -> bool:
        """--until-resolved with adaptive allocation (`ALLOCATIONS`)."""
        return self.options.until_resolved and self.options.allocation == "adaptive"

    def _adaptive_key(self) -> dict:
        """What the job keys of an adaptive round add (its references differ from a
        whole-frame round's at the same spp)."""
        k = self._batch_index(self.spp) if self.adaptive and self.spp else None
        return {"allocation": "adaptive"} if k else {}

    def _adaptive(self, settings) -> RenderResult:
        """The adaptive ``--until-resolved`` reference of round k + 1 (``settings.spp`` = n0
        2^k, what the round has spent per pixel on average): the pilot (batch 0, n0 spp over
        the whole frame) is rendered and counted in the reference time but left out of the
        estimate, since the allocation was computed from it; the estimate is pixel batches
        1..k (`_allocation`: batch j adds n0 2^(j-1) samples per pixel on average, each
        pixel's sample indices continued), so a pixel's samples were drawn after, and
        independently of, what chose their number."""
        k = self._batch_index(settings.spp)
        first_spp = self.options.spp or UNTIL_START_SPP
        self._reference_batch(settings.replace(spp=first_spp))   # spent, not in the estimate
        moments, start = None, None
        for j in range(1, k + 1):
            counts = self._allocation(j)
            part = self._pixel_batch(settings, j, counts, start or {})
            moments = part if moments is None else moments.merged(part)
            start = {i: (start or {}).get(i, 0) + c for i, c in counts.items()}
        merged = moments.result(settings)
        merged.settings = settings
        merged.metadata["allocation"] = "adaptive"
        if settings.seed == self._reference_settings().seed and \
                settings.materials == self._reference_settings().materials:
            self.adaptive_round = {
                "estimate_samples": {i: int(c.sum()) for i, c in moments.counts.items()},
                "batch_samples": {i: int(c.sum()) for i, c in counts.items()},
                "batch_pixels_over_floor": {i: int((c > c.min()).sum())
                                            for i, c in counts.items()},
                "batch_max_spp": {i: int(c.max()) for i, c in counts.items()}}
        return merged

    def _pixel_batch(self, settings, index: int, counts: dict, start: dict):
        """Adaptive batch ``index`` of the reference under ``settings`` (its seed, materials):
        read back from ``DIR/_jobs/<stage>/reference/pixels-<key>.json`` and its
        ``moments.npz`` (`PixelMoments`: counts and float64 sums), or rendered and recorded.
        Its render seconds count towards the time budget when read back too."""

        memo = (settings.replace(spp=1).to_json(), index)
        if memo in self.batches:
            batch, seconds = self.batches[memo]
            self.reference_seconds += seconds
            return batch
        key = job_key(kind="reference-pixel-batch", digest=self.digest,
                      settings=memo[0], index=index, counts=counts, start=start)
        job = JobId(self.name, REFERENCE, f"pixels-{key[:16]}")
        path = output_dir(Path(self.options.out) / JOBS_DIR, self.name, REFERENCE,
                          job.preset) / "moments.npz"
        with job_lock(self.options.out, job):
            record = read_record(self.options.out, job, key)
            batch = None
            if record is not None:
                with contextlib.suppress(OSError, ValueError, KeyError):
                    batch = PixelMoments.load(path)
            if batch is None:
                batch = get_backend(REFERENCE).render_samples(self.scene, settings, counts,
                                                              start)
                for line in batch.log:
                    log.info("%s/%s/%s: %s", self.name, REFERENCE, job.preset, line)
                path.parent.mkdir(parents=True, exist_ok=True)
                batch.save(path)
                record = write_record(self.options.out, job, key, [], batch=index,
                                      seed=settings.seed, seconds=batch.seconds,
                                      samples={i: int(c.sum()) for i, c in counts.items()})
                batch = PixelMoments.load(path)
        self.reference_seconds += float(record["seconds"])
        self.batches[memo] = (batch, float(record["seconds"]))
        return batch

    def _allocation(self, index: int) -> dict[str, np.ndarray]:
        """The samples per pixel of adaptive batch ``index`` >= 1, per integrator: read back
        from ``DIR/_jobs/<stage>/reference/<preset>.alloc-<index>.json`` (+ ``counts.npz``),
        or computed (`allocate_batch`) from what the score folder holds at the end of round
        ``index`` (its reference, the approximations' images, the pilot) and recorded before
        any of its samples is traced, so a resumed run, or another Dask worker, traces the
        same batch."""
        if index in self.allocations:
            return self.allocations[index]
        options = self.options
        job = JobId(self.name, REFERENCE, f"{options.reference_preset}.alloc-{index}")
        key = job_key(kind="allocation", rounds=rounds_job(self)[1], index=index)
        path = output_dir(Path(options.out) / JOBS_DIR, self.name, REFERENCE,
                          job.preset) / "counts.npz"
        with job_lock(options.out, job):
            counts = None
            if read_record(options.out, job, key) is not None:
                with contextlib.suppress(OSError, ValueError):
                    with np.load(path) as data:
                        counts = {k: data[k] for k in data.files}
            if counts is None:
                seconds = self.reference_seconds   # reading the pilot back is not render time
                counts, questions = self._allocate(index)
                self.reference_seconds = seconds

                path.parent.mkdir(parents=True, exist_ok=True)
                with atomic_path(path) as tmp, open(tmp, "wb") as handle:
                    np.savez_compressed(handle, **counts)
                write_record(options.out, job, key, [], questions=questions,
                             samples={i: int(c.sum()) for i, c in counts.items()})
        self.allocations[index] = counts
        return counts

    def _allocate(self, index: int) -> tuple[dict[str, np.ndarray], dict]:
        """`allocate_batch` for batch ``index`` from the score folder (see `_allocation`)."""

        options = self.options
        first_spp = options.spp or UNTIL_START_SPP
        reference = load_reference(options.out, self.name, options.reference_preset)
        spp = reference.settings.to_dict().get("spp")
        if spp != first_spp << (index - 1):
            raise GipipeError(f"{self.name}: cannot allocate reference batch {index}: "
                              f"{options.out} holds the reference of another round ({spp} spp,"
                              f" not {first_spp << (index - 1)}); score into a fresh --out")
        pilots = [self._reference_batch(self._reference_settings(offset, spp=first_spp))
                  for offset in (0, NOISE_SEED_OFFSET)]
        # two pilots of first_spp each: their mean variance of the mean is V / first_spp
        spread = {aov: A.pilot_spread((pilots[0].aovs[aov].variance.astype(np.float64)
                                     + pilots[1].aovs[aov].variance) / 2.0, first_spp)
                  for aov in pilots[0].aovs if pilots[0].aovs[aov].variance is not None}
        renders = {}
        for job in self.jobs():
            if job.backend in (NOISE_BACKEND, REFERENCE) or (job.backend, job.preset) in renders:
                continue
            with contextlib.suppress(OSError, ValueError):
                renders[(job.backend, job.preset)] = read_result(
                    output_dir(options.out, self.name, job.backend, job.preset))
        rows = decide_rankings(rank_pairs(self.name, renders, reference, self.regions))
        budget = (first_spp << (index - 1)) * int(np.prod(
            next(iter(reference.aovs.values())).data.shape[:2]))
        backend = get_backend(REFERENCE)
        plan = self.scene.effects.restricted(backend.effects)
        groups = {aov: backend.integrator_of(aov) for aov in plan.aovs}
        return allocate_batch(renders, reference, spread, self.regions, rows, groups, budget)

    def _record(self, job: JobId, key: str, rows: list[dict], extra=None):
        record = write_record(self.options.out, job, key, rows, **(extra or {}))
        self.records.append(record)
        return record

    # -- the graph (gipipe.jobs.StageGraph) ---------------------------------------------------
    def run_root(self) -> None:
        self.run_reference()

    def root_state(self) -> ReferenceState:
        return ReferenceState(self.reference, self.reference_spp, self.regions)

    def adopt(self, state: ReferenceState) -> None:
        self.reference, self.reference_spp = state.reference, state.reference_spp
        self._regions = state.regions

    def summary(self) -> dict:
        """What the CSV and the rankings need of this stage, beside its records (with
        ``--until-resolved`` also its rounds record's job and key and the rounds recorded
        before this one, for a client that drives the rounds: `until_resolved_rounds`)."""
        found = {"resolution": tuple(self.scene.camera.resolution),
                 "frame": self.frame, "time": self.time, "path": str(self.path),
                 "reference_spp": self.reference_spp,
                 "own_rel_stderr": reference_rel_stderr(self.reference, None)
                 if self.reference is not None else {},
                 "regions": self.regions, "reference_seconds": self.reference_seconds,
                 "warnings": list(self.scene.warnings), "adaptive_round": self.adaptive_round}
        if self.options.until_resolved:
            job, key = rounds_job(self)
            found.update(rounds_job=list(job), rounds_key=key,
                         recorded_rounds=resume_point(self)[1])
        return found

    # -- the jobs -----------------------------------------------------------------------------
    def run_reference(self) -> None:
        """The two references (seeds s and s + `NOISE_SEED_OFFSET`, one job: every backend is
        scored against their mean). ``self.reference`` is the mean (with ``halves``), or the
        single render when the reference has no seed."""
        settings = self._reference_settings()
        twin = self._reference_settings(NOISE_SEED_OFFSET)
        self.reference_spp = settings.role_value("spp")
        self.reference = self._run_reference(settings, twin, self.options.reference_preset)

    def reference_for(self, backend: str) -> tuple[RenderResult, str]:
        """(reference, its ``reference_materials`` label) that ``backend`` is scored against
        (module doc, Materials)."""

        settings = self._reference_settings()
        principled = get_backend(REFERENCE).principled_materials(self.scene, settings)
        if not principled:
            return self.reference, "diffuse"
        if (backend in (NOISE_BACKEND, REFERENCE) or self.options.reference_materials != "match"
                or get_backend(backend).shading != "diffuse"):
            return self.reference, "principled"
        if self.diffuse_reference is None:
            twin = self._reference_settings(NOISE_SEED_OFFSET)
            self.diffuse_reference = self._run_reference(
                settings.replace(materials="diffuse"),
                None if twin is None else twin.replace(materials="diffuse"),
                f"{self.options.reference_preset}-diffuse")
        return self.diffuse_reference, "diffuse"

    def _run_reference(self, settings, twin, preset: str) -> RenderResult:
        """The reference under ``settings``, read back from its record or rendered and recorded
        (under the reference backend and ``preset``): the mean of it and its ``twin`` (the same
        settings with another seed, rendered under the noise backend; `RenderResult.mean_of`), or
        the single render when ``twin`` is None."""
        key = job_key(kind="reference", digest=self.digest, settings=settings.to_json(),
                      twin=None if twin is None else twin.to_json(), **self._adaptive_key())
        job = JobId(self.name, REFERENCE, preset, self.frame)
        folders = [output_dir(self.options.out, self.name, b, preset, self.frame)
                   for b in (REFERENCE, NOISE_BACKEND)]
        with job_lock(self.options.out, job):
            self.write_regions()
            record = read_record(self.options.out, job, key)
            if record is not None:
                with contextlib.suppress(OSError, ValueError):
                    parts = [read_result(f) for f in folders[:1 if twin is None else 2]]
                    self.records.append(record)
                    self.skipped += 1
                    self.reference_seconds += record.get("reference_seconds", 0.0)
                    return parts[0] if twin is None else RenderResult.mean_of(*parts)
            seconds_before = self.reference_seconds
            first = self._reference_render(settings, preset)
            write_result(first, self.options.out, self.name, REFERENCE, preset, self.frame)
            if twin is None:
                rendered = first
            else:
                second = self._reference_render(twin, preset)
                write_result(second, self.options.out, self.name, NOISE_BACKEND, preset,
                             self.frame)
                rendered = RenderResult.mean_of(first, second)
            self._record(job, key, [], {"time_ms": first.frame_ms,
                                        "non_finite": rendered.non_finite(),
                                        "reference_seconds":
                                            self.reference_seconds - seconds_before})
            self.ran += 1
            return rendered

    def jobs(self) -> list[JobId]:
        """Every scoring job after the reference, in a fixed order."""

        jobs = [JobId(self.name, NOISE_BACKEND, self.options.reference_preset, self.frame)]
        jobs += [JobId(self.name, REFERENCE, spp_label(n), self.frame, spp=n)
                 for n in self.options.reference_spps]
        # A named backend that cannot be scored is refused before any render (`check_requests`);
        # here it is only met on a Dask worker, or left out with --skip-unavailable.
        refuse = self.options.backends is not None and not self.options.skip_unavailable
        for name in self.options.backends or default_backends():
            backend = get_backend(name)
            if not self.scene.effects.requested & backend.effects:

                if refuse:
                    raise StageError(self.path, no_effects_message(self.scene, name))
                if self.options.backends is None:   # a named one is in the summary's skips
                    log.info("%s: %s; skipped", self.name, no_effects_message(self.scene, name))
                continue
            for preset in requested_presets(self.options, name):
                if preset not in backend.presets and self._preset_values(name, preset) is None:
                    if refuse:
                        raise GipipeError(f"backend {name} has no preset {preset!r} "
                                          f"(presets: {', '.join(backend.presets)})")
                    if self.options.backends is None:
                        log.warning("%s: backend %s has no preset %r; skipped (presets: %s)",
                                    self.name, name, preset, ", ".join(backend.presets))
                    continue
                jobs.append(JobId(self.name, name, preset, self.frame))
        return jobs

    def run_job(self, job: JobId, blocking: bool) -> bool:
        """Run (or skip, when recorded) one job; False when another process holds it."""
        backend, preset = job.backend, job.preset

        reference, reference_materials = self.reference_for(backend)
        reference_settings = json.loads(reference.settings_json)
        if backend == NOISE_BACKEND:
            settings = self._reference_settings(NOISE_SEED_OFFSET)
            if settings is None or self.reference.halves is None:
                log.warning("%s: the reference has no seed setting; no noise floor measured",
                            self.name)
                return True
        elif backend == REFERENCE:  # a lower-spp reference (sweep's convergence line)
            settings = self._reference_settings(NOISE_SEED_OFFSET, spp=job.spp)
            if settings is None:
                settings = self._reference_settings(spp=job.spp)
            if settings.field_with_role("cache"):
                # A cache hit reports the time to load, not to render: the convergence line
                # needs the render time, and low-spp renders are cheap to redo.
                settings = settings.replace_role("cache", "off")
        else:
            settings = self._backend_settings(backend, preset)
        key = job_key(kind="score", digest=self.digest, backend=backend, preset=preset,
                      settings=settings.to_json(), reference=reference_settings,
                      twin=self.reference.halves is not None,
                      band=self.options.edge_band_px, flip=self.options.flip,
                      leak=LEAK_RULE, **self._adaptive_key())
        with job_lock(self.options.out, job, blocking) as held:
            if not held:
                return False
            record = read_record(self.options.out, job, key)
            if record is not None:
                self.records.append(record)
                self.skipped += 1
                return True
            against = reference
            if backend == NOISE_BACKEND:  # the second reference against the first
                rendered, against = self.reference.halves[1], self.reference.halves[0]
                folder = output_dir(self.options.out, self.name, backend, preset, self.frame)
            else:
                if backend == REFERENCE:   # a plain render: its time is the point
                    rendered = self._render(REFERENCE, self.options.reference_preset, settings)
                else:
                    rendered = self._render(backend, preset, settings)
                folder = write_result(rendered, self.options.out, self.name, backend, preset,
                                      self.frame)
            rows = score_aovs(rendered, against, self.regions, folder, self.options.flip)
            for row in rows:
                row.update(time_ms=rendered.frame_ms, bake_ms=rendered.bake_ms,
                           settings=rendered.settings_json,
                           reference_materials=reference_materials)
            extra = {}
            if backend == NOISE_BACKEND:
                self.noise = rendered
                extra["rel_stderr"] = reference_rel_stderr(self.reference, None)
            self._record(job, key, rows, extra)
            self.ran += 1
        return True


def stage_rows(name: str, resolution: tuple[int, int], records: list[dict],
               reference_spp: int | None, own_rel_stderr: dict[str, float]) -> list[dict]:
    """Final CSV rows of a stage from its job records (the same whether resumed or not, here or
    on a cluster). own_rel_stderr: `reference_rel_stderr` (reference, None), used without a
    noise record."""
    width, height = resolution
    rel_stderr = {}
    for record in records:
        if record["backend"] == NOISE_BACKEND:
            rel_stderr = record.get("rel_stderr", {})
    if not rel_stderr:
        rel_stderr = own_rel_stderr
    # The reference's own record (rows []) carries its per-AOV count of non-finite values.
    non_finite = next((r["non_finite"] for r in records
                       if r["backend"] == REFERENCE and not r["rows"] and "non_finite" in r), {})
    rows = []
    for record in records:
        for row in record["rows"]:
            rows.append({"stage": name, "backend": record["backend"],
                         "preset": record["preset"], "frame": record.get("frame"), **row,
                         "width": width, "height": height,
                         "reference_spp": reference_spp,
                         "reference_rel_stderr": rel_stderr.get(row["aov"]),
                         "reference_non_finite": non_finite.get(row["aov"]),
                         "gipipe_version": __version__})
    mark_resolved(rows)
    return rows


def mark_resolved(rows: list[dict]) -> None:
    """Set ``resolved`` on every non-noise row (see the module doc): an ``mse`` row when its
    ``mse_stderr`` is under `RESOLVED_REL_STDERR` of its ``mse_debiased`` (``rmse``, ``psnr``,
    ``mse_debiased`` and ``mse_stderr`` take that verdict); a noise-band metric when its band is
    under that fraction of its error (1 - value for SSIM). Rows with neither stay empty."""
    def group(r):
        return r["stage"], r["backend"], r["preset"], r["aov"], r["region"], r.get("frame")

    moments: dict[tuple, dict[str, float]] = {}
    for r in rows:
        if r["metric"] in ("mse_debiased", "mse_stderr"):
            moments.setdefault(group(r), {})[r["metric"]] = r["value"]
    for r in rows:
        if r["backend"] == NOISE_BACKEND:
            r["resolved"] = None
        elif r["metric"] in ("mse", "rmse", "psnr", "mse_debiased", "mse_stderr"):
            m = moments.get(group(r), {})
            if "mse_debiased" in m and "mse_stderr" in m:
                r["resolved"] = bool(m["mse_debiased"] > 0 and
                                     m["mse_stderr"] < RESOLVED_REL_STDERR * m["mse_debiased"])
            else:
                r["resolved"] = None
        elif r.get("noise_band") is not None:
            error = 1.0 - r["value"] if r["metric"] == "ssim" else r["value"]
            r["resolved"] = bool(r["noise_band"] < RESOLVED_REL_STDERR * abs(error))
        else:
            r["resolved"] = None


# --------------------------------------------------------------------------------------------
# Rankings: every pair of approximations by its paired MSE difference
# --------------------------------------------------------------------------------------------

def rank_pairs(stage: str, renders: dict[tuple[str, str], RenderResult],
               reference: RenderResult,
               regions: dict, region_names=RANKING_REGIONS) -> list[dict]:
    """`rankings.csv` rows (docs/scoring.md; without ``z_threshold``/``verdict``, which need the
    whole family: `decide_rankings`) for every pair of ``renders`` ((backend, preset) -> render)
    per AOV they share with ``reference`` (a mean reference with variance layers) and region.

    delta and its standard error: `gipipe.scoring.metrics.mse_delta` against the mean reference. The
    split-reference check measures the delta against each half alone: their difference has 4x
    the variance of delta; where it is more than `SPLIT_Z_LIMIT` standard errors, the variance
    layers understate the noise and ``se`` becomes max(se, |delta_1 - delta_2| / 2)."""
    rows = []
    names = sorted(renders)
    for aov in reference.aovs:
        variance = reference.aovs[aov].variance
        if variance is None:
            continue
        y = reference.aovs[aov].data
        have = [n for n in names if aov in renders[n].aovs]
        for region in region_names:
            if region not in regions:
                continue
            mask = regions[region]
            mses = {n: M.mse_debiased(renders[n].aovs[aov].data, y, variance, mask)[0]
                    for n in have}
            for i, first in enumerate(have):
                for second in have[i + 1:]:
                    a, b = sorted((first, second), key=lambda n: (mses[n], n))
                    xa, xb = renders[a].aovs[aov].data, renders[b].aovs[aov].data
                    delta, se = M.mse_delta(xa, xb, y, variance, mask)
                    split_z, heavy = 0.0, False
                    if reference.halves is not None:
                        parts = [M.mse_delta(xa, xb, h.aovs[aov].data, h.aovs[aov].variance, mask)
                                 for h in reference.halves]
                        spread = parts[0][0] - parts[1][0]
                        split_se = math.hypot(parts[0][1], parts[1][1])
                        split_z = spread / split_se if split_se > 0 else (
                            0.0 if spread == 0 else math.copysign(math.inf, spread))
                        heavy = abs(split_z) > SPLIT_Z_LIMIT
                        if heavy:
                            se = max(se, abs(spread) / 2)
                    z = delta / se if se > 0 else (0.0 if delta == 0 else -math.inf)
                    rows.append({"schema": RANKINGS_SCHEMA, "stage": stage, "aov": aov,
                                 "region": region, "a": a[0], "a_preset": a[1], "b": b[0],
                                 "b_preset": b[1], "mse_a": mses[a], "mse_b": mses[b],
                                 "delta": delta, "se": se, "z": z, "split_z": split_z,
                                 "heavy_tailed": heavy})
    return rows


RANKINGS_SCHEMA = 2   # 2 adds ``frame`` (a shot's frame label; empty for a single frame)
RANKING_ALPHA = 0.01   # family-wise level of the verdicts, over every row of rankings.csv


def decide_rankings(rows: list[dict], alpha: float = RANKING_ALPHA) -> list[dict]:
    """Set ``z_threshold`` (two-sided Sidak over all ``rows``) and ``verdict`` on every row."""
    threshold = M.sidak_z(len(rows), alpha)
    for row in rows:
        row["z_threshold"] = threshold
        row["verdict"] = "a_better" if abs(row["z"]) > threshold else "tie"
        tolerance = EQUIVALENCE_REL * max(abs(row["mse_a"]), abs(row["mse_b"])) + EQUIVALENCE_ABS
        row["equivalent"] = bool(abs(row["delta"]) + 2.0 * row["se"] < tolerance)
    return rows


def stage_rankings(out: Path, stage: str, records: list[dict], reference_preset: str,
                   regions: dict, reference_spp: int | None,
                   region_names=RANKING_REGIONS) -> list[dict]:
    """`rank_pairs` for one scored stage from what its jobs wrote under ``out`` (so a resumed
    or distributed run ranks the same images)."""
    frame = next((r.get("frame") for r in records), None)   # one frame's records
    try:
        reference = load_reference(out, stage, reference_preset, frame)
        renders = {(r["backend"], r["preset"]): read_result(
            output_dir(out, stage, r["backend"], r["preset"], frame))
            for r in records if r["backend"] != NOISE_BACKEND and r.get("rows")}
    except (OSError, ValueError) as exc:
        log.warning("%s: no rankings (%s)", stage, exc)
        return []
    rows = rank_pairs(stage, renders, reference, regions, region_names)
    for row in rows:
        row["reference_spp"] = reference_spp
        row["frame"] = frame
    return rows


def ranking_lines(rows: list[dict]) -> list[str]:
    """One line per (stage, aov, region): `ranking_text` of its pairs."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["stage"], row.get("frame") or "", row["aov"], row["region"]),
                          []).append(row)
    return [f"{stage}{' ' + frame if frame else ''} {aov}/{region}: {ranking_text(group)}"
            for (stage, frame, aov, region), group in sorted(groups.items())]


def ranking_text(group: list[dict]) -> str:
    """The approximations of one (stage, aov, region)'s decided pairs from lowest debiased MSE
    up, with delta +- SE and z between neighbours: ``=`` where the pair is ``equivalent`` (a
    tie within the practical tolerance, decided or not: identical images, or a difference of
    1e-13 that a noise-free reference makes significant), else ``<`` where the table decides
    it and ``~`` for a tie: ``bake < gtao (delta -0.0117 +- 0.0002, z -54) < ssao ~ ssdo
    (delta ..., z 1.4)``."""
    mse = {}
    for row in group:
        mse[(row["a"], row["a_preset"])] = row["mse_a"]
        mse[(row["b"], row["b_preset"])] = row["mse_b"]
    pair = {((r["a"], r["a_preset"]), (r["b"], r["b_preset"])): r for r in group}
    order = sorted(mse, key=lambda n: (mse[n], n))
    label = {n: n[0] if n[1] == "default" else f"{n[0]}/{n[1]}" for n in order}
    text = label[order[0]]
    for a, b in zip(order, order[1:]):
        row = pair.get((a, b)) or pair.get((b, a))
        sign = "=" if row.get("equivalent") in (True, "true") else \
            "<" if row["verdict"] == "a_better" else "~"
        text += (f" {sign} {label[b]} (delta {row['delta']:.3g} +- {row['se']:.1g}, "
                 f"z {row['z']:.3g})")
    return text


def run_score(stages, options: ScoreOptions, console=None, executor=None) -> ScoreSummary:
    """Score every stage (see the module doc); returns the rows and what failed.

    The stages' job graphs (`StageJobs`) run in this process (`gipipe.jobs.run_local`), or,
    given an ``executor``, where it runs them: ``executor(paths, options, progress,
    drive_rounds)`` returns (the batch, the absolute ``--out``), as
    `gipipe.distributed.run_on_cluster` does for the Dask cluster at ``options.scheduler``
    (the CLI passes it with ``--scheduler``, so Dask is imported only then).
    ``drive_rounds(paths, run_round, out)`` runs ``--until-resolved``'s rounds, None without."""
    from rich.console import Console


    console = console or Console(stderr=True)
    # A shot is one unit (one graph: its reference, then its jobs) per frame (`gipipe.shot`);
    # every request the batch cannot honour is refused (or left out) before anything renders.
    if options.scheduler and executor is None:
        raise ValueError("run_score: options.scheduler needs an executor "
                         "(gipipe.distributed.run_on_cluster)")
    paths, options, skipped = check_requests(stages, options)
    if options.until_resolved and any(isinstance(p, ShotFrame) for p in paths):
        raise GipipeError("--until-resolved: scores single frames; this batch has a shot "
                          "(--frames)")
    # --merge: DIR's rows, read first so a malformed file stops the batch before any render.
    previous = previous_rows(Path(options.out)) if options.merge else None
    ranked: dict[str, list[dict]] = {}     # --until-resolved: each stage's decided rankings
    rounds: dict[str, list[dict]] = {}

    def open_stage(path: Path) -> StageJobs:
        stage = StageJobs(path, options)
        if options.until_resolved:
            stage.spp = options.spp or UNTIL_START_SPP
        return stage

    def drive_until_resolved(stage: StageJobs, run_jobs) -> None:
        ranked[stage.name], rounds[stage.name] = until_resolved(stage, run_jobs, console)

    with batch_progress(console) as progress:
        if executor is not None:
            def drive_rounds(stage_paths, run_round, out: Path) -> Batch:
                batch, found, done = until_resolved_rounds(stage_paths, run_round, out,
                                                           options, console)
                ranked.update(found)
                rounds.update(done)
                return batch

            batch, out = executor(paths, options, progress,
                                  drive_rounds if options.until_resolved else None)
        else:
            out = Path(options.out)
            out.mkdir(parents=True, exist_ok=True)
            batch = run_local(paths, open_stage, progress,
                              drive_until_resolved if options.until_resolved else None)
    all_rows, rankings = [], []
    shots: dict[str, list] = {}
    for stage in batch.stages:
        found = stage.summary
        rows = stage_rows(stage.name, found["resolution"], stage.records,
                          found["reference_spp"], found["own_rel_stderr"])
        all_rows += rows
        if found.get("frame") is not None:
            shots.setdefault(stage.name, []).append((stage, rows))
        if options.until_resolved:   # until_resolved decided each stage's family itself
            rankings += ranked[stage.name]
        else:
            rankings += stage_rankings(out, stage.name, stage.records, options.reference_preset,
                                       found["regions"], found["reference_spp"])
    record_warnings(out, batch.stages, console)
    for name, frames in shots.items():
        frames.sort(key=lambda done: done[0].summary["time"])
        all_rows += shot_rows(out, name, frames, options)
    if previous is not None:
        scored = {stage.name for stage in batch.stages}
        all_rows += [r for r in previous[0] if r["stage"] not in scored]
        rankings += [r for r in previous[1] if r["stage"] not in scored]
    csv_path = rankings_csv = None   # no rows (every stage failed): no empty metrics.csv
    if all_rows:
        csv_path = write_metrics(out / "metrics.csv", all_rows)
        if not options.until_resolved:
            decide_rankings(rankings)
        rankings_csv = write_rankings(out / RANKINGS_FILE, rankings)
    # a job failing in every --until-resolved round is one line
    return ScoreSummary(csv_path, all_rows, list(dict.fromkeys(batch.failures)),
                        unresolved_pairs(all_rows), batch.ran, batch.skipped,
                        batch.input_errors, rankings, rankings_csv, rounds,
                        {s.name: s.summary["reference_seconds"] for s in batch.stages},
                        batch.workers, skipped)


def record_warnings(out: Path, stages, console) -> None:
    """Each scored stage's scene warnings (over its frames, each once): printed once on
    ``console`` (the score's own output, so a caller that quiets it, as tune does for its
    trials, quiets them too) and written to ``DIR/<stage>/warnings.json``
    (`gipipe.io.scene_warnings`), which the report shows. stages: `gipipe.jobs.StageDone` of
    the batch."""
    found: dict[str, tuple[str, list[str]]] = {}
    for stage in stages:
        path, warnings = found.setdefault(stage.name, (stage.summary["path"], []))
        warnings += stage.summary.get("warnings", [])
    for name, (path, warnings) in found.items():
        for line in warning_lines(path, warnings):
            console.print(f"gipipe: {line}", markup=False, highlight=False, soft_wrap=True)
        write_warnings(out, name, path, warnings)


def previous_rows(out: Path) -> tuple[list[dict], list[dict]]:
    """``--merge``: (rows of ``out``/metrics.csv, rows of ``out``/rankings.csv), empty where a
    file is absent. `run_score` keeps those of stages its batch does not score, so batches at
    different resolutions or spp share one folder and one report; the kept rankings are decided
    again with the batch's (`decide_rankings` is family-wise over the file). A malformed file
    raises `GipipeError` (one line naming it)."""
    path = out / "metrics.csv"
    rows = read_metrics(path) if path.exists() else []
    rankings = [{k: (None if v == "" else v) for k, v in r.items()}
                for r in read_rankings(out / RANKINGS_FILE)["rows"]]
    return rows, rankings


# --------------------------------------------------------------------------------------------
# Shots: aggregates over frames and the flicker of every approximation (docs/scoring.md)
# --------------------------------------------------------------------------------------------

def shot_rows(out: Path, name: str, frames: list, options: ScoreOptions) -> list[dict]:
    """The rows a shot adds to its frames' rows: `gipipe.shot.shot_aggregates` (``mean`` and
    ``worst``) and `gipipe.scoring.temporal.flicker_rows` for every (backend, preset) scored in
    every frame, from what the frames' jobs wrote under ``out`` (so a resumed or distributed run
    measures the same images). frames: (`gipipe.jobs.StageDone`, its rows) in time order."""

    rows = [row for _, frame_rows in frames for row in frame_rows]
    out_rows = shot_aggregates(rows)
    labels = [done.summary["frame"] for done, _ in frames]
    if len(labels) < 2:
        return out_rows
    geometry = []
    for done, _ in frames:
        scene = load_stage(done.summary["path"], time=done.summary["time"],
                           resolution=options.resolution)
        geometry.append(frame_geometry(scene))
    if any(g is None for g in geometry):
        log.warning("%s: no geometry AOVs here; no flicker measured", name)
        return out_rows
    reprojections = [reproject(a, b) for a, b in zip(geometry, geometry[1:])]
    runs: dict[tuple[str, str], dict] = {}
    for row in rows:
        if row["backend"] in (NOISE_BACKEND, REFERENCE):
            continue
        runs.setdefault((row["backend"], row["preset"]), {}).setdefault(row["frame"], row)
    for (backend, preset), by_frame in sorted(runs.items()):
        if set(by_frame) != set(labels):   # a frame failed: no flicker across the gap
            continue
        first = by_frame[labels[0]]
        try:
            tests = [read_result(output_dir(out, name, backend, preset, label))
                     for label in labels]
            references = [_frame_reference(out, name, label, options,
                                           by_frame[label].get("reference_materials"))
                          for label in labels]
        except (OSError, ValueError) as exc:
            log.warning("%s: %s/%s: no flicker (%s)", name, backend, preset, exc)
            continue
        flicker = flicker_rows_of(labels, reprojections, geometry, tests, references)
        time_ms = [by_frame[label].get("time_ms") for label in labels]
        for row in flicker:
            if row["metric"] == "flicker":
                floor = next((r["value"] for r in flicker if r["metric"] == "flicker_floor"
                              and (r["aov"], r["frame"]) == (row["aov"], row["frame"])), None)
                row["resolved"] = None if floor is None else bool(
                    floor < RESOLVED_REL_STDERR * row["value"])
            out_rows.append({**{k: first.get(k) for k in (
                "stage", "backend", "preset", "width", "height", "settings", "reference_spp",
                "reference_materials", "gipipe_version", "bake_ms")},
                "time_ms": None if None in time_ms else float(np.mean(time_ms)), **row})
    return out_rows


def flicker_rows_of(labels, reprojections, geometry, tests: list[RenderResult],
                    references: list[RenderResult]) -> list[dict]:
    """`gipipe.scoring.temporal.flicker_rows` of rendered frames (images and the reference's
    variance layers from each `RenderResult`), over each frame's surfaces."""

    return flicker_rows(labels, reprojections, [g.surfaces for g in geometry],
                        [{k: a.data for k, a in t.aovs.items()} for t in tests],
                        [{k: a.data for k, a in r.aovs.items()} for r in references],
                        [{k: a.variance for k, a in r.aovs.items() if a.variance is not None}
                         for r in references])


def _frame_reference(out: Path, name: str, label: str, options: ScoreOptions,
                     materials: str | None) -> RenderResult:
    """The mean reference a frame's approximation was scored against: the materials=diffuse
    one where its rows say ``diffuse`` and the frame has one (module doc, Materials)."""
    diffuse = f"{options.reference_preset}-diffuse"
    if materials == "diffuse" and (output_dir(out, name, REFERENCE, diffuse, label)
                                   / AOVS_FILE).exists():
        return load_reference(out, name, diffuse, label)
    return load_reference(out, name, options.reference_preset, label)


def pair_decided(row: dict) -> bool:
    """A `decide_rankings` row is decided when |z| is above its Sidak threshold or the pair is
    ``equivalent`` (a tie within the practical tolerance)."""
    return row["verdict"] == "a_better" or bool(row.get("equivalent"))


def until_resolved(stage: StageJobs, run_jobs, console=None) -> tuple[list[dict], list[dict]]:
    """Score ``stage`` with the reference at `UNTIL_START_SPP` (or ``--spp``) per reference,
    doubling it (adding as many samples again, `StageJobs._accumulated`) until every ranked
    pair is decided (`pair_decided`, Sidak over this stage's pairs), the next round would take
    the reference past ``time_budget_s`` of render time (it costs about as much as all rounds
    before it), or the spp cap (`round_verdict`). The approximations render once
    (`StageJobs._render` keeps them); each round repeats only their metrics.

    Each finished round is recorded (`rounds_job`), so a killed run resumes: it starts at the
    round after the last recorded one, with the reference read back from its recorded batches
    (no sample is traced twice) and the jobs of an interrupted round that had finished
    skipped by their records. Returns (the last round's decided rankings rows, one dict per
    round: spp, seconds (cumulative reference time), pairs, open, stop)."""
    options = stage.options
    job, key = rounds_job(stage)
    spp, rounds = resume_point(stage)
    if rounds and console is not None:
        console.print(resumed_line(stage.name, spp, rounds))
    while True:
        stage.spp, stage.records, stage.diffuse_reference = spp, [], None
        stage.reference_seconds = 0.0   # the batches say what the reference took (recorded)
        stage.adaptive_round = {}
        stage.run_reference()
        run_jobs(stage.jobs())
        rows = decide_rankings(stage_rankings(options.out, stage.name, stage.records,
                                              options.reference_preset, stage.regions,
                                              stage.reference_spp))
        rounds.append(round_verdict(rows, spp, stage.reference_seconds, options,
                                    stage.adaptive_round))
        write_record(options.out, job, key, [], rounds=rounds)
        if console is not None:
            console.print(round_line(stage.name, rounds[-1]))
        if rounds[-1]["stop"]:
            return rows, rounds
        spp *= 2


def allocate_batch(renders: dict, reference: RenderResult, spread: dict, regions: dict,
                   rows: list[dict], groups: dict[str, str], budget: int) -> tuple[dict, dict]:
    """The samples per pixel of one adaptive ``--until-resolved`` batch
    (`gipipe.scoring.allocation`), per integrator (``groups``: AOV -> the integrator that renders
    it, e.g. ``ao``, ``path``: `ReferenceBackend.integrator_of`): ``budget`` samples each, over
    pixels by the Neyman weights of its questions, where some question of it is open; the floor
    alone where none is. Questions: every ranked pair of ``rows`` (decided rankings against the mean
    ``reference``; a decided pair keeps a weight, at most 1 / its variance, so its pixels are
    not starved), and every debiased MSE over the ranked regions whose standard error is over
    `RESOLVED_REL_STDERR` of it. ``spread``: AOV -> the per-sample spread of the reference
    (from the pilot), the shape of the AOV. Returns ({integrator: (h, w) int64}, {integrator:
    {"open_pairs", "pairs", "open_mses"}})."""
    shape = next(iter(reference.aovs.values())).data.shape[:2]
    questions = {i: [] for i in sorted(set(groups.values()))}
    counted = {i: {"pairs": 0, "open_pairs": 0, "open_mses": 0} for i in questions}
    for row in rows:
        aov = row["aov"]
        integrator = groups.get(aov)
        if integrator is None or aov not in spread:
            continue
        xa = renders[(row["a"], row["a_preset"])].aovs[aov].data
        xb = renders[(row["b"], row["b_preset"])].aovs[aov].data
        weight = A.pixel_weight(xa.astype(np.float64) - xb, spread[aov],
                                regions.get(row["region"]))
        decided_var = A.decided_variance(row["delta"], row["mse_a"], row["mse_b"],
                                         row["z_threshold"], EQUIVALENCE_REL, EQUIVALENCE_ABS)
        questions[integrator].append((A.question_lambda(decided_var, row["se"] ** 2), weight,
                                      not pair_decided(row)))
        counted[integrator]["pairs"] += 1
        counted[integrator]["open_pairs"] += not pair_decided(row)
    for render in renders.values():
        for aov, found in render.aovs.items():
            integrator = groups.get(aov)
            if integrator is None or aov not in spread or aov not in reference.aovs:
                continue
            r, v = reference.aovs[aov].data, reference.aovs[aov].variance
            for region in RANKING_REGIONS:
                if region not in regions:
                    continue
                mse, se = M.mse_debiased(found.data, r, v, regions[region])
                target = RESOLVED_REL_STDERR * mse
                if mse <= 0 or se <= target:
                    continue
                error = np.sqrt(np.maximum((found.data.astype(np.float64) - r) ** 2 - v, 0.0))
                weight = A.pixel_weight(error, spread[aov], regions[region])
                questions[integrator].append((A.question_lambda(target ** 2, se ** 2), weight,
                                              True))
                counted[integrator]["open_mses"] += 1
    counts = {}
    for integrator, found in questions.items():
        weight = A.combined_weight((lam, u) for lam, u, _ in found) \
            if any(is_open for _, _, is_open in found) else None
        counts[integrator] = A.allocate(weight, budget, shape)
    return counts, counted


def rounds_job(stage: StageJobs) -> tuple[JobId, str]:
    """(the job, its key) under which ``--until-resolved`` records a stage's finished rounds:
    ``DIR/_jobs/<stage>/reference/<preset>.rounds.json``. The key holds what the rounds
    depend on: the scene, the reference's settings but its spp, the first spp, the time
    budget, the jobs and the edge band."""
    options = stage.options
    settings = stage._reference_settings(spp=1)
    key = job_key(kind="until-resolved", digest=stage.digest, settings=settings.to_json(),
                  first=options.spp or UNTIL_START_SPP, budget=_time_budget(options),
                  jobs=[list(j) for j in stage.jobs()], band=options.edge_band_px,
                  materials=options.reference_materials, allocation=options.allocation)
    return JobId(stage.name, REFERENCE, f"{options.reference_preset}.rounds"), key


def resume_point(stage: StageJobs) -> tuple[int, list[dict]]:
    """(the spp of the stage's next ``--until-resolved`` round, its rounds recorded before):
    the first spp and none without a record (`rounds_job`); after a finished run its last
    round again (every job of it is recorded, so it only re-decides)."""
    job, key = rounds_job(stage)
    record = read_record(stage.options.out, job, key)
    rounds = list(record["rounds"]) if record is not None else []
    if rounds and rounds[-1]["stop"]:
        rounds.pop()
    return (2 * rounds[-1]["spp"] if rounds else stage.options.spp or UNTIL_START_SPP), rounds


def resumed_line(name: str, spp: int, rounds: list[dict]) -> str:
    return (f"{name}: resumed at {spp} spp after {len(rounds)} recorded round(s) "
            f"({', '.join(str(r['spp']) for r in rounds)} spp)")


def until_resolved_rounds(paths: list[str], run_round, out: Path, options: ScoreOptions,
                          console=None) -> tuple[Batch, dict, dict]:
    """``--until-resolved`` over an executor that runs whole rounds (the Dask cluster):
    ``run_round(paths, spp)`` runs those stages' graphs with the reference at ``spp`` (None:
    each stage's `resume_point`, which the workers read from its rounds record) and returns
    their `gipipe.jobs.Batch`. Here, on the client: each stage's rankings from what the round
    wrote under ``out``, its `round_verdict`, its rounds record (the key comes from the
    workers, which load the scene), and the stages still open go on at twice their spp.
    Returns (the batch of every stage's last round, stage -> decided rankings, stage ->
    rounds)."""
    total, done, ranked, rounds = Batch(), {}, {}, {}
    todo: dict[str, int | None] = {str(p): None for p in paths}
    while todo:
        groups: dict[int | None, list[str]] = {}
        for path, spp in todo.items():
            groups.setdefault(spp, []).append(path)
        todo = {}
        for spp, group in groups.items():
            batch = run_round(group, spp)
            total.failures += batch.failures
            total.input_errors = total.input_errors or batch.input_errors
            total.ran, total.skipped = total.ran + batch.ran, total.skipped + batch.skipped
            total.workers.update(batch.workers)
            for stage in batch.stages:
                info = stage.summary
                history = rounds.setdefault(stage.name, list(info["recorded_rounds"]))
                if spp is None and history and console is not None:
                    console.print(resumed_line(stage.name, info["reference_spp"], history))
                rows = decide_rankings(stage_rankings(out, stage.name, stage.records,
                                                      options.reference_preset,
                                                      info["regions"], info["reference_spp"]))
                history.append(round_verdict(rows, info["reference_spp"],
                                             info["reference_seconds"], options,
                                             info.get("adaptive_round")))
                write_record(out, JobId(*info["rounds_job"]), info["rounds_key"], [],
                             rounds=history)
                if console is not None:
                    console.print(round_line(stage.name, history[-1]))
                done[stage.path], ranked[stage.name] = stage, rows
                if history[-1]["stop"] is None:
                    todo[stage.path] = 2 * info["reference_spp"]
    total.stages = [done[str(p)] for p in paths if str(p) in done]
    return total, ranked, rounds


def _time_budget(options: ScoreOptions) -> float:
    return options.time_budget_s if options.time_budget_s is not None else UNTIL_TIME_BUDGET_S


def round_verdict(rows: list[dict], spp: int, seconds: float, options: ScoreOptions,
                  adaptive: dict | None = None) -> dict:
    """One ``--until-resolved`` round of a stage from its decided rankings ``rows``: spp (per
    pixel spent so far, on average), seconds (the reference time so far), pairs, open, stop
    (None: double the spp), allocation; an adaptive round adds what its estimate is made of
    (``adaptive``: `StageJobs.adaptive_round`)."""

    budget = _time_budget(options)
    open_pairs = sum(not pair_decided(r) for r in rows)
    if not rows:
        stop = "no pair to rank"
    elif not open_pairs:
        stop = "decided"
    elif 2 * seconds > budget:
        stop = f"time budget {budget:g} s"
    elif 2 * spp > MAX_SPP:
        stop = f"sample cap {MAX_SPP} spp"
    else:
        stop = None
    return {"spp": spp, "seconds": seconds, "pairs": len(rows), "open": open_pairs,
            "stop": stop, "allocation": options.allocation, **(adaptive or {})}


def round_line(name: str, found: dict) -> str:
    """The console line of one round."""
    batch = found.get("batch_samples") or {}
    where = "; ".join(f"{i}: {n} samples, {found['batch_pixels_over_floor'][i]} pixels over "
                      f"the floor, at most {found['batch_max_spp'][i]} spp"
                      for i, n in sorted(batch.items()))
    return (f"{name}: reference {found['spp']} spp, {found['seconds']:.2f} s: "
            f"{found['pairs'] - found['open']} of {found['pairs']} pairs decided"
            + (f" (last batch {where})" if where else "")
            + (f" (stop: {found['stop']})" if found["stop"] else ""))


def unresolved_pairs(rows: list[dict]) -> list[str]:
    """"stage: backend/preset aov" of every MSE whose standard error is not small against it."""
    return sorted({f"{r['stage']}: {r['backend']}/{r['preset']} {r['aov']}"
                   for r in rows if r["metric"] == "mse" and r["region"] == "all"
                   and r.get("resolved") is False})


def print_summary(summary: ScoreSummary, console=None) -> None:
    """Where the CSV is, which rankings the reference's noise does not support, what failed."""
    from rich.console import Console
    from rich.markup import escape

    console = console or Console(stderr=True, width=160)
    for line in summary.failures:
        console.print(f"[red]failed[/]: {escape(line)}")
    lines = ranking_lines(summary.rankings)
    if lines:
        threshold = summary.rankings[0]["z_threshold"]
        console.print(f"rankings by debiased MSE ('<' decided at |z| > {threshold:.2f}, Sidak "
                      f"over {len(summary.rankings)} pairs; '~' a tie at that level):")
        for line in lines:
            console.print(f"  {escape(line)}")
    for stage, rounds in summary.rounds.items():
        last = rounds[-1]
        console.print(f"{escape(stage)}: reference {last['spp']} spp per reference, "
                      f"{last['seconds']:.2f} s over {len(rounds)} rounds "
                      f"({' -> '.join(str(r['spp']) for r in rounds)} spp); "
                      f"{last['pairs'] - last['open']} of {last['pairs']} pairs decided "
                      f"({escape(str(last['stop']))})")
    if summary.unresolved:
        console.print(f"[yellow]note[/]: MSE standard error over {RESOLVED_REL_STDERR:.0%} of the "
                      "value (more --spp to quote these errors): "
                      + escape(", ".join(summary.unresolved)))
    for line in summary.skipped:
        console.print(f"[yellow]skipped[/] (--skip-unavailable): {escape(line)}",
                      soft_wrap=True)
    console.print(f"{len(summary.rows)} rows, {summary.jobs_run} jobs run, "
                  f"{summary.jobs_skipped} reused: "
                  + (escape(str(summary.metrics_csv)) if summary.metrics_csv else
                     "nothing scored, no metrics.csv written")
                  + (f", {escape(str(summary.rankings_csv))}" if summary.rankings_csv else ""))
