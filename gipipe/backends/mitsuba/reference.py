"""The path-traced reference (Mitsuba 3): what every approximation is scored against.

It is simple on purpose and says how right it is: every AOV comes with a per-pixel variance of
its estimate (layer ``<aov>_var``) and the result records the mean relative standard error.

Integrators (`gipipe.backends.mitsuba.integrators`), chosen from the effect plan:
    ``ao`` in the plan                          -> gipipe_ao (light shapes occlude as geometry)
    direct / indirect / emission in the plan    -> gipipe_path, max depth 1 (emission only),
                                                   2 (direct) or bounces + 2 (indirect)
An AO-only plan never runs a path tracer. The log says which integrator ran and why.

Pixels: ``pixel_sampling="box"`` (default) spreads camera samples uniformly over each pixel
(the box filter, an antialiased image); ``"centre"`` sends every camera ray through the pixel
centre, the point a rasteriser samples, so that scored against a GL backend an edge pixel holds
no filter mismatch (what `gipipe score` renders, docs/scoring.md).

Noise: ``spp`` samples per pixel, or with ``target_error > 0`` batches of ``spp`` samples until
the mean relative standard error is at most ``target_error`` or ``time_budget_s`` runs out
(``metadata["stop_reason"]`` says which). Mean relative standard error of an AOV =
mean over pixels and channels of sqrt(variance) / mean over pixels and channels of |value|.

Per-pixel sample counts: `ReferenceBackend.render_samples` traces a given number of samples in
each pixel (per integrator: ``counts["ao"]``, ``counts["path"]``), continuing each pixel's
sample indices from ``first``, and returns their sums (`PixelMoments`: per pixel the mean and
the variance of the mean, as a whole-frame render gives). A sample's random numbers depend on
the seed, its pixel and its index only (`integrators.sample_streams`), so batches of any shape
add up to the same samples as one call; `gipipe score --until-resolved` spends its samples
where the ranking's open questions are this way (docs/scoring.md). A whole-frame render at a
fixed ``spp`` keeps its own random-number stream (the one `render_moments` has always drawn),
so its images do not change.
"""
from __future__ import annotations

import importlib
import math
import sys
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from gipipe.backends.base import (Backend, ContractProfile, RenderResult, Settings,
                                  ao_radius_setting, setting)
from gipipe.backends.mitsuba import cache
from gipipe.backends.mitsuba.cache import REFERENCE_VERSION
from gipipe.backends.mitsuba.translate import build_mitsuba_scene, is_principled, set_variant
from gipipe.errors import BackendUnavailable
from gipipe.io.atomic import atomic_path
from gipipe.llvm import LLVMNotFound, require_libllvm
from gipipe.scene.effects import AO_DEFINITION, DEFAULT_AO_RADIUS_FRACTION, EFFECTS, SHADED_EFFECTS

MAX_SPP = 1 << 20           # per AOV: target_error never asks for more than this
PIXEL_SAMPLINGS = ("box", "centre")   # ReferenceSettings.pixel_sampling


@dataclass(frozen=True)
class ReferenceSettings(Settings):
    """Settings of the ``reference`` backend (docs/settings.md: the table). What names this
    machine rather than the picture (the cache, the variant, the wavefront) is not read from
    the stage."""

    spp: int = setting(64, unit="samples per pixel", range=f"[1, {MAX_SPP}]", role="spp",
                       doc="per batch when target_error > 0")
    seed: int = setting(0, role="seed",
                        doc="random seed; the same seed and settings give the same image")
    bounces: int = setting(8, range="[0, 1024]", doc="diffuse bounces for indirect (1 = one "
                           "bounce, what SSDO approximates)")
    rr_depth: int = setting(5, range="[1, inf)", doc="path depth from which Russian roulette "
                            "may end paths (unbiased)")
    target_error: float = setting(0.0, unit="relative standard error", range="[0, inf)",
                                  doc="add batches until the mean relative standard error is "
                                      "at most this; 0 = off")
    # Batches run until there are at least 2 spp (a variance) whatever the budget.
    time_budget_s: float = setting(600.0, unit="seconds", range="(0, inf)",
                                   doc="wall-clock budget for target_error batches")
    cache_dir: str = setting("", stage=False, role="cache",
                             doc="cache folder; \"\" = $GIPIPE_CACHE or ~/.cache/gipipe; "
                                 "\"off\" disables the cache")
    variant: str = setting("llvm_ad_rgb", stage=False, doc="Mitsuba variant: llvm_ad_rgb "
                           "(CPU), or cuda_ad_rgb where a GPU is there")
    ao_radius: float = ao_radius_setting()
    materials: str = setting("auto", choices=("auto", "diffuse"),
                             doc="auto: principled BSDF when metallic > 0 or roughness < 0.5, "
                                 "else Lambertian; diffuse: every material Lambertian")
    # ~200 bytes each.
    max_wavefront: int = setting(1 << 23, unit="samples", range=f"[1, {1 << 26}]", stage=False,
                                 doc="samples traced at once (bounds the memory)")
    # The GL backends sample each pixel at its centre: "centre" removes the filter mismatch
    # of a box-filtered reference at every edge (docs/reference.md, Noise).
    pixel_sampling: str = setting("box", choices=PIXEL_SAMPLINGS, role="pixel_sampling",
                                  doc="where camera rays go in a pixel: box = uniform over its "
                                      "square (the box filter, an antialiased image); centre = "
                                      "through the pixel centre, as a rasteriser samples "
                                      "(gipipe score renders centre)")


class ReferenceBackend(Backend):
    name: ClassVar[str] = "reference"
    Settings: ClassVar[type[Settings]] = ReferenceSettings
    presets: ClassVar[dict] = {
        "default": {},
        "preview": {"spp": 16},
        "high": {"spp": 1024},
        "converged": {"spp": 64, "target_error": 0.01, "time_budget_s": 1800.0},
    }
    effects: ClassVar[frozenset[str]] = frozenset(EFFECTS)
    monte_carlo = True
    description: ClassVar[str] = "Mitsuba 3 path tracer with per-pixel variance (the reference)"
    contract_profile: ClassVar[ContractProfile] = ContractProfile(
        "preview", {"spp": 64, "bounces": 2, "cache_dir": "off"}, ao_drop=0.08)
    code_version: ClassVar[int] = REFERENCE_VERSION

    def principled_materials(self, scene, settings) -> list[str]:
        """Paths of the materials these settings render with a principled BSDF (none with
        ``materials="diffuse"``, nor for a plan without an effect a BSDF shades: AO and emission
        read no material, so their images are the same either way): where the reference and a
        diffuse-only backend differ by material, not by light transport."""

        if settings.materials == "diffuse" or not scene.effects.requested & SHADED_EFFECTS:
            return []
        return [m.path for m in scene.materials if is_principled(m)]

    def check_available(self, variant: str = "llvm_ad_rgb") -> None:

        if variant.startswith("llvm"):
            try:
                require_libllvm()
            except LLVMNotFound as exc:
                raise BackendUnavailable(f"reference: {exc}") from None
        try:
            import mitsuba as mi
        except Exception as exc:  # ImportError, or a broken native library
            raise BackendUnavailable(f"reference: cannot import mitsuba ({exc}); install it "
                                     "with: pip install mitsuba") from None
        if variant not in mi.variants():
            raise BackendUnavailable(f"reference: Mitsuba variant {variant} is not available "
                                     f"here (available: {', '.join(mi.variants())})")

    @staticmethod
    def integrator_of(aov: str) -> str:
        """The integrator that renders ``aov`` (the keys of `render_samples`' counts)."""
        return integrator_of(aov)

    def render_samples(self, scene, settings: ReferenceSettings, counts: dict,
                       first: dict | None = None) -> "PixelMoments":
        """Trace ``counts[integrator]`` ((h, w) integers) samples per pixel, sample indices
        from ``first[integrator]`` on (default 0), for the integrators the stage's plan runs
        (`integrator_of`: ``ao``, ``path``; one left out of ``counts`` traces nothing). No
        cache: the sums are the caller's to keep (`PixelMoments`)."""
        self.check_available(settings.variant)
        plan = scene.effects.restricted(self.effects)
        return render_pixel_samples(scene, settings, plan, self.ao_radius(scene, settings),
                                    counts, first or {})

    def _render(self, scene, settings: ReferenceSettings, plan, *,
                ao_radius: float) -> RenderResult:

        self.check_available(settings.variant)
        result = RenderResult(self.name, "", settings)
        root = cache.cache_root(settings.cache_dir)
        key = None
        if root is not None:
            started = time.perf_counter()
            key = cache.cache_key(scene, settings, plan)
            hit = cache.load(root, key)
            if hit is not None:
                for name, (data, variance, unit) in hit["aovs"].items():
                    result.add(name, data, variance=variance)
                result.metadata.update(hit["metadata"], cache="hit", cache_key=key,
                                       rendered_timings_ms=hit["timings_ms"])
                result.timings_ms["cache_load"] = 1e3 * (time.perf_counter() - started)
                result.log.extend(hit["log"])
                result.log.append(f"cache hit {key[:12]} under {root}: nothing rendered")
                return result
        rendered = render_reference(scene, settings, plan, ao_radius)
        rendered.metadata.update(cache="miss" if root is not None else "off")
        if root is not None:
            rendered.metadata["cache_key"] = key
            path = cache.store(root, key, rendered)
            rendered.log.append(f"stored in the cache as {path}")
        return rendered


def load_integrators(variant: str):
    """The integrators module, bound to ``variant`` (re-imported if the variant changed)."""

    set_variant(variant)
    module = sys.modules.get("gipipe.backends.mitsuba.integrators")
    if module is None:
        return importlib.import_module("gipipe.backends.mitsuba.integrators")
    if getattr(module, "_variant", None) != variant:
        module = importlib.reload(module)
    return module


def relative_standard_error(mean: np.ndarray, variance: np.ndarray) -> float:
    """mean(sqrt(variance)) / mean(|mean|) over pixels and channels (0 for a black image)."""
    level = float(np.mean(np.abs(mean)))
    return float(np.mean(np.sqrt(np.maximum(variance, 0.0)))) / level if level > 0 else 0.0


class _Accumulator:
    """Running per-pixel sums of sample values and their squares, per AOV."""

    def __init__(self):
        self.sums: dict[str, list[np.ndarray]] = {}
        self.count = 0

    def add(self, sums: dict, count: int) -> None:
        for name, (s1, s2) in sums.items():
            if name in self.sums:
                self.sums[name][0] += s1
                self.sums[name][1] += s2
            else:
                self.sums[name] = [s1.copy(), s2.copy()]
        self.count += count

    def estimate(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variance of the mean) per pixel; the variance is 0 with a single sample."""
        s1, s2 = self.sums[name]
        n = self.count
        mean = s1 / n
        sample_var = np.maximum(s2 - s1 * mean, 0.0) / max(n - 1, 1)
        return mean, sample_var / n

    def worst_error(self, names) -> float:
        return max((relative_standard_error(*self.estimate(n)) for n in names), default=0.0)


def _render_until_done(label, mi_scene, sensor, integrator, names, settings, deadline, progress,
                       integrators_mod) -> tuple[_Accumulator, str, float]:
    """Batches of ``spp`` samples until the plan's target is met (see module doc)."""
    acc = _Accumulator()
    batch = 0
    started = time.perf_counter()
    while True:
        sums, n = integrators_mod.render_moments(mi_scene, sensor, integrator, settings.spp,
                                                 settings.seed * 7919 + batch,
                                                 settings.max_wavefront,
                                                 settings.pixel_sampling)
        acc.add(sums, n)
        batch += 1
        # One sample per pixel says nothing about the variance: never stop on it.
        error = acc.worst_error(names) if acc.count >= 2 else math.inf
        if progress is not None:
            progress(label, acc.count, error)
        if settings.target_error <= 0:
            note = " (variance unknown with 1 spp; reported as 0)" if acc.count < 2 else ""
            return acc, f"spp {settings.spp} rendered{note}", time.perf_counter() - started
        if error <= settings.target_error:
            return acc, (f"target error {settings.target_error:g} reached ({error:.4g}) at "
                         f"{acc.count} spp"), time.perf_counter() - started
        per_batch = (time.perf_counter() - started) / batch
        if acc.count >= 2 and time.perf_counter() + per_batch > deadline:
            return acc, (f"time budget {settings.time_budget_s:g} s ran out at {acc.count} spp "
                         f"(error {error:.4g} > target {settings.target_error:g})"), \
                time.perf_counter() - started
        if acc.count + settings.spp > MAX_SPP:
            return acc, f"sample cap {MAX_SPP} spp reached (error {error:.4g})", \
                time.perf_counter() - started


def _progress_reporter(settings):
    """A rich progress bar on a terminal when target_error batches are used, else None."""
    if settings.target_error <= 0 or not sys.stderr.isatty():
        return None, None
    from rich.progress import Progress

    bar = Progress(transient=True)
    bar.start()
    tasks: dict[str, int] = {}

    def report(label, spp, error):
        if label not in tasks:
            tasks[label] = bar.add_task(label, total=1.0)
        done = min(1.0, settings.target_error / error) if error > 0 else 1.0
        bar.update(tasks[label], completed=done,
                   description=f"{label}: {spp} spp, rel. error {error:.4g}")

    return report, bar


def render_reference(scene, settings: ReferenceSettings, plan, ao_radius: float) -> RenderResult:
    """Render the plan's AOVs (no cache): see the module doc. ``ao_radius``: world units
    (`gipipe.backends.base.Backend.ao_radius`)."""

    integrators_mod = load_integrators(settings.variant)
    import mitsuba as mi

    result = RenderResult("reference", "default", settings)
    aovs = plan.aovs
    radiance = [a for a in aovs if a != "ao"]
    deadline = time.perf_counter() + settings.time_budget_s
    progress, bar = _progress_reporter(settings)
    integrators_run, errors, spp_used, stops = [], {}, {}, {}
    frame = None
    try:
        if aovs:
            # One translation (one BVH) serves both integrators. With emitters: light shapes
            # occlude AO like any geometry (AOV contract); the AO integrator never evaluates an
            # emitter.
            started = time.perf_counter()
            translated = build_mitsuba_scene(scene, with_emitters=True,
                                             materials=settings.materials,
                                             variant=settings.variant)
            result.timings_ms["translate"] = 1e3 * (time.perf_counter() - started)
            frame = translated
            result.log.extend(f"translation: {w}" for w in translated.warnings)
        if "ao" in aovs:
            radius = ao_radius
            why = "settings ao_radius" if settings.ao_radius else (
                "gipipe:ao:radius" if scene.settings.ao_radius_authored else
                f"default: {DEFAULT_AO_RADIUS_FRACTION:g} x the scene diagonal")
            integrator = mi.load_dict({"type": "gipipe_ao",
                                       "radius": translated.length_to_mitsuba(radius)})
            acc, stop, seconds = _render_until_done("ao", translated.mi_scene, translated.sensor,
                                                    integrator, ["ao"], settings, deadline,
                                                    progress, integrators_mod)
            result.timings_ms["ao"] = 1e3 * seconds
            mean, var = acc.estimate("ao")
            _add(result, "ao", mean, var)
            errors["ao"] = relative_standard_error(mean, var)
            spp_used["ao"], stops["ao"] = acc.count, stop
            integrators_run.append("gipipe_ao")
            result.log.append(
                f"ran gipipe_ao ({AO_DEFINITION}; radius {radius:g} world units from {why}) "
                f"because ao is in the plan ({plan.reasons.get('ao', plan.source)}); {stop}")
        if radiance:
            integrator, depth_why = _path_integrator(settings, aovs)
            acc, stop, seconds = _render_until_done("path", translated.mi_scene, translated.sensor,
                                                    integrator, radiance, settings, deadline,
                                                    progress, integrators_mod)
            result.timings_ms["path"] = 1e3 * seconds
            for name in radiance:
                mean, var = acc.estimate(name)
                _add(result, name, mean, var)
                errors[name] = relative_standard_error(mean, var)
                spp_used[name], stops[name] = acc.count, stop
            integrators_run.append("gipipe_path")
            asked = [e for e in ("direct", "indirect", "emission") if e in aovs]
            result.log.append(
                f"ran gipipe_path ({depth_why}, Russian roulette from depth {settings.rr_depth}) "
                f"for {', '.join(radiance)} because the plan asks for {', '.join(asked)} ("
                + "; ".join(f"{e}: {plan.reasons.get(e, plan.source)}" for e in asked)
                + f"); lights: {', '.join(translated.emitters) or 'none'}; {stop}")
        else:
            result.log.append("no path tracer: the plan asks for no radiance AOV "
                              f"(only {', '.join(aovs) or 'nothing'})")
    finally:
        if bar is not None:
            bar.stop()
    result.metadata.update({
        "integrators": integrators_run,
        "mean_relative_standard_error": max(errors.values(), default=0.0),
        "relative_standard_error": errors,
        "spp": spp_used,
        "stop_reason": stops,
        "variant": settings.variant,
        "mitsuba": mi.__version__,
    })
    if frame is not None:
        result.metadata["frame"] = {"centre": frame.centre.tolist(), "scale": frame.scale}
    return result


def _path_integrator(settings: ReferenceSettings, aovs):
    """(gipipe_path for the plan's AOVs, why its max depth)."""
    import mitsuba as mi

    if "indirect" in aovs:
        max_depth = settings.bounces + 2
        depth_why = f"max depth {max_depth} = {settings.bounces} bounces + 2"
    elif "direct" in aovs:
        max_depth, depth_why = 2, "max depth 2: direct lighting only"
    else:
        max_depth, depth_why = 1, "max depth 1: emission only"
    return mi.load_dict({"type": "gipipe_path", "max_depth": max_depth,
                         "rr_depth": settings.rr_depth}), depth_why


def integrator_of(aov: str) -> str:
    """The integrator that renders ``aov``: ``ao`` (gipipe_ao) or ``path`` (gipipe_path)."""
    return "ao" if aov == "ao" else "path"


@dataclass
class PixelMoments:
    """Per-pixel sample counts and sums of one or more batches of `render_pixel_samples`.

    counts: integrator (`integrator_of`) -> (h, w) int64 samples per pixel;
    sums: AOV -> (sum, sum of squares) of the sample values, (h, w) or (h, w, 3) float64;
    seconds: render wall time of the batches."""

    counts: dict[str, np.ndarray]
    sums: dict[str, tuple[np.ndarray, np.ndarray]]
    seconds: float = 0.0
    log: list[str] = field(default_factory=list)

    def merged(self, other: "PixelMoments") -> "PixelMoments":
        """The samples of both (independent batches: counts and sums add)."""
        counts = {k: self.counts.get(k, 0) + other.counts.get(k, 0)
                  for k in {*self.counts, *other.counts}}
        sums = dict(self.sums)
        for name, (s1, s2) in other.sums.items():
            sums[name] = (sums[name][0] + s1, sums[name][1] + s2) if name in sums else (s1, s2)
        return PixelMoments(counts, sums, self.seconds + other.seconds, self.log + other.log)

    def estimate(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variance of the mean) per pixel of AOV ``name``, as `_Accumulator.estimate`
        but with each pixel's own count; both 0 where a pixel has no sample, the variance 0
        where it has one."""
        s1, s2 = self.sums[name]
        n = self.counts[integrator_of(name)].astype(np.float64)
        if s1.ndim == 3:
            n = n[..., None]
        mean = s1 / np.maximum(n, 1.0)
        sample_var = np.maximum(s2 - s1 * mean, 0.0) / np.maximum(n - 1.0, 1.0)
        return mean, sample_var / np.maximum(n, 1.0)

    def result(self, settings: ReferenceSettings) -> RenderResult:
        """The estimate as a reference render (AOVs with ``<aov>_var``, non-finite values set to
        0 and counted as `render_reference` does); ``metadata["samples"]``: total samples per
        integrator, ``metadata["spp"]``: mean samples per pixel per AOV."""
        result = RenderResult("reference", "default", settings)
        for name in self.sums:
            mean, var = self.estimate(name)
            _add(result, name, mean, var)
        result.timings_ms["samples"] = 1e3 * self.seconds
        result.metadata["samples"] = {k: int(v.sum()) for k, v in self.counts.items()}
        result.metadata["spp"] = {name: float(self.counts[integrator_of(name)].mean())
                                  for name in self.sums}
        result.log.extend(self.log)
        return result

    def save(self, path) -> None:
        """One ``.npz`` (float64 sums: merging batches read back loses nothing)."""

        arrays = {f"counts/{k}": v for k, v in self.counts.items()}
        for name, (s1, s2) in self.sums.items():
            arrays[f"sum/{name}"], arrays[f"sum_sq/{name}"] = s1, s2
        with atomic_path(path) as tmp, open(tmp, "wb") as handle:
            np.savez_compressed(handle, seconds=np.float64(self.seconds), **arrays)

    @classmethod
    def load(cls, path) -> "PixelMoments":
        with np.load(path) as data:
            counts = {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith("counts/")}
            sums = {k.split("/", 1)[1]: (data[k], data["sum_sq/" + k.split("/", 1)[1]])
                    for k in data.files if k.startswith("sum/")}
            return cls(counts, sums, float(data["seconds"]))


def render_pixel_samples(scene, settings: ReferenceSettings, plan, ao_radius: float,
                         counts: dict, first: dict) -> PixelMoments:
    """`ReferenceBackend.render_samples` (no cache): one translation, then each integrator the
    plan runs over its own per-pixel counts."""

    integrators_mod = load_integrators(settings.variant)
    import mitsuba as mi

    started = time.perf_counter()
    aovs = plan.aovs
    wanted = {integrator_of(a) for a in aovs} & set(counts)
    found = PixelMoments({}, {})
    if not wanted:
        return found
    translated = build_mitsuba_scene(scene, with_emitters=True, materials=settings.materials,
                                     variant=settings.variant)
    found.log.extend(f"translation: {w}" for w in translated.warnings)
    w, h = (int(v) for v in translated.sensor.film().size())
    for name in sorted(wanted):
        if name == "ao":
            integrator = mi.load_dict({"type": "gipipe_ao",
                                       "radius": translated.length_to_mitsuba(ao_radius)})
        else:
            integrator, _ = _path_integrator(settings, aovs)
        n = np.asarray(counts[name], np.int64)
        start = np.asarray(first.get(name, np.zeros((h, w), np.int64)), np.int64)
        sums = integrators_mod.render_pixel_moments(
            translated.mi_scene, translated.sensor, integrator, n, start, settings.seed,
            settings.max_wavefront, settings.pixel_sampling)
        found.counts[name] = n
        found.sums.update((k, v) for k, v in sums.items() if k in aovs)
        found.log.append(f"gipipe_{name}: {int(n.sum())} samples over {int((n > 0).sum())} "
                         f"pixels (per-pixel counts, seed {settings.seed})")
    found.seconds = time.perf_counter() - started
    return found


def _add(result: RenderResult, name: str, mean: np.ndarray, variance: np.ndarray):
    """Add an AOV. A non-finite value (mean or variance) becomes 0 rather than leak into every
    metric, and is counted: ``metadata["non_finite"][name]`` goes into timings.json and the
    ``reference_non_finite`` column of metrics.csv, and `gipipe gate` fails a reference with
    any. The integrators produce none on finite input (tests/test_reference_finite.py); a count
    above 0 means a scene value (e.g. a huge emission) overflowed float32, or a bug."""
    bad = ~np.isfinite(mean) | ~np.isfinite(variance)
    count = int(bad.sum())
    result.metadata.setdefault("non_finite", {})[name] = count
    if count:
        result.log.append(f"{name}: {count} non-finite value(s) set to 0 (a biased pixel; "
                          "counted in timings.json)")
        mean = np.where(bad, 0.0, mean)
        variance = np.where(bad, 0.0, variance)
    result.add(name, mean, variance=variance)
