"""The CI regression gate: a score folder against a baseline folder, judged by what changed.

``gipipe gate OUT_DIR --baseline BASELINE_DIR [--rules RULES.toml] [--update]`` (`gate_folder`,
`write_folder_baseline`). The baseline keeps each approximation's images and the mean reference
with its variance, and a run fails where

- an approximation's paired difference delta = MSE(new, r) - MSE(old, r) against the *run's*
  mean reference r (`gipipe.scoring.metrics.mse_delta`: the reference's noise in the two MSEs
  cancels but for 2 mean((new - old) e)) has |z| above the Sidak threshold over every gated test at
  family-wise level `IMAGE_GATE_ALPHA` **and** |delta| exceeds the practical tolerance
  ``abs + rel * MSE(old, r)`` (``[images]`` in the rules file). Better counts as a change too:
  a significant improvement also fails (status ``improvement``), so the baseline is refreshed
  together with the change that moved it. A Monte Carlo backend's (the bake's) own noise is
  added to the standard error, estimated from the two renders' difference;
- the reference, a new Monte Carlo estimate whatever the seed and the CPU, is compared with
  the baseline's by `gipipe.scoring.metrics.compare_estimates`: every variance raised to a float32
  round-off floor, a per-pixel Welch test at the Sidak level finds outlier pixels (more than
  `REFERENCE_OUTLIER_FRACTION` of them fail), and a pooled z per AOV and channel over the other
  pixels, Sidak-corrected with the rows above, sees a bias of every pixel;
- with the baseline's seed, as an extra signal, the reference and a Monte Carlo backend repeat
  their random numbers, so a pixel channel that moves by more than `REFERENCE_REPEAT_REL` of its
  value has moved, and more than `REFERENCE_REPEAT_FRACTION` of them moving fails: that limit
  is measured against what another CPU's vector width moves;
- the run's reference replaced NaN/Inf values (``reference_non_finite`` in its metrics.csv):
  it is biased, and nothing scored against it holds (status ``biased-reference``).

``reference-noise`` images are not gated; timings never are. Findings are a `GateReport`
(metric ``mse_delta`` for approximations; ``outlier_fraction``, ``pooled_z`` and
``moved_fraction`` for the reference).

Rules file (TOML), every key optional::

    [images]             # the practical tolerance of every approximation
    rel = 0.01           # fraction of MSE(old, r)
    abs = 1e-7           # in the AOV's squared unit
    [images.backends.ssao]
    rel = 0.02           # one backend's own tolerance

The metrics-CSV gate (``gipipe gate METRICS.csv --baseline BASE.csv``) is retired
(`CSV_GATE_RETIRED`): a CSV holds one value and one standard error per row, so it can only
compare two runs unpaired, and a sound test of that kind misses every planted change of
docs/scoring.md while the old tolerance test failed on a seed change.

Exit codes (``gipipe gate``): 0 pass, 1 a failing finding, 2 bad input.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gipipe import __version__
from gipipe.backends.registry import get_backend, is_monte_carlo
from gipipe.errors import GipipeError
from gipipe.io.aovs import is_variance_layer, variance_layer
from gipipe.io.atomic import write_json
from gipipe.io.csv import read_metrics
from gipipe.io.exr import read_layers, write_layers
from gipipe.io.outputs import NOISE_BACKEND, REFERENCE, output_dir, safe_name
from gipipe.io.regions import read_regions
from gipipe.render import load_reference, read_result
from gipipe.scoring import metrics as M

# One line, so that a CI log that ran the retired command says what to run instead.
CSV_GATE_RETIRED = (
    "{path}: the metrics-CSV gate is retired (unpaired numbers cannot tell a change from "
    "reference noise: docs/scoring.md, 'The gate'); gate the score folder instead: gipipe gate "
    "OUT_DIR --baseline BASELINE_DIR (--update writes the baseline folder; docs/ci.md)")


class RulesError(GipipeError):
    """A rules file that cannot be used (exit code 2)."""


@dataclass(frozen=True)
class Finding:
    """One gated test. status: pass | regression | improvement | missing | not-finite
    | biased-reference (value: the reference's count of non-finite values)."""

    key: tuple[str, ...]            # (stage, backend, preset, aov, region, metric)
    status: str
    baseline: float | None
    value: float | None
    tolerance: float | None = None
    z: float | None = None          # the paired or pooled z, where the test computes one

    @property
    def fails(self) -> bool:
        # Improvements fail too: significant change either way (module doc).
        return self.status in ("regression", "improvement", "missing", "not-finite",
                               "biased-reference")

    @property
    def label(self) -> str:
        return "/".join(k for k in self.key if k)


@dataclass
class GateReport:
    findings: list[Finding]

    @property
    def passed(self) -> bool:
        return not any(f.fails for f in self.findings)

    def by_status(self, *statuses: str) -> list[Finding]:
        return [f for f in self.findings if f.status in statuses]

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for f in self.findings:
            out[f.status] = out.get(f.status, 0) + 1
        return out


# --------------------------------------------------------------------------------------------
# Image gates over EXR files (the standard Blender / Mitsuba image tests)
# --------------------------------------------------------------------------------------------

def gate_images(test_path, reference_path, method: str) -> list[tuple[str, "object"]]:
    """Apply `gipipe.scoring.metrics.blender_gate` or `mitsuba_gate` to every layer the two EXRs
    share (``<layer>_var`` layers are the variances the Mitsuba test uses). Returns
    (layer, result)."""

    if method not in ("blender", "mitsuba"):
        raise GipipeError(f"--image-test {method!r}: expected blender or mitsuba")
    try:
        test, _ = read_layers(test_path)
        ref, _ = read_layers(reference_path)
    except OSError as exc:
        raise GipipeError(str(exc)) from None
    shared = [name for name in test if name in ref and not is_variance_layer(name)]
    if not shared:
        raise GipipeError(f"{test_path} and {reference_path} share no image layer")
    results = []
    for name in shared:
        if method == "blender":
            result = M.blender_gate(test[name], ref[name])
        else:
            result = M.mitsuba_gate(test[name], ref[name], test.get(variance_layer(name)),
                                          ref.get(variance_layer(name)))
        results.append((name, result))
    return results


# --------------------------------------------------------------------------------------------
# The score-folder gate: what changed, judged against the reference's noise (module doc)
# --------------------------------------------------------------------------------------------

IMAGE_GATE_ALPHA = 0.01      # family-wise level over every gated row of a run
IMAGE_GATE_REL = 0.01        # practical tolerance: 1 % of the baseline's MSE ...
IMAGE_GATE_ABS = 1e-7        # ... plus this (float32 round-off of near-perfect images)
BASELINE_FILE = "baseline.json"
REFERENCE_FILE = "reference.exr"


@dataclass(frozen=True)
class ImageRules:
    """The folder gate's practical tolerance, ``abs + rel * MSE(old, r)``, per backend."""

    rel: float = IMAGE_GATE_REL
    abs: float = IMAGE_GATE_ABS
    backends: dict = field(default_factory=dict)   # backend -> (rel, abs)

    def tolerance(self, backend: str, baseline_mse: float) -> float:
        rel, abs_ = self.backends.get(backend, (self.rel, self.abs))
        return abs_ + rel * abs(baseline_mse)


def load_image_rules(path: str | Path | None) -> ImageRules:
    """``[images]`` (rel, abs) and ``[images.backends.NAME]`` (rel, abs) of a rules file."""
    if path is None:
        return ImageRules()
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise RulesError(f"{path}: cannot read: {exc}") from None
    unknown = sorted(set(data) - {"images"})
    if unknown:
        raise RulesError(f"{path}: unknown table(s) {', '.join(unknown)}; valid: images"
                         + (" (default and metrics were the retired metrics-CSV gate's)"
                            if set(unknown) & {"default", "metrics"} else ""))
    table = data.get("images", {})
    if not isinstance(table, dict):
        raise RulesError(f"{path}: [images] must be a table")

    def numbers(where: str, t: dict, base: tuple[float, float]) -> tuple[float, float]:
        unknown = sorted(set(t) - {"rel", "abs", "backends"})
        if unknown:
            raise RulesError(f"{path}: [{where}]: unknown key(s) {', '.join(unknown)}; "
                             "valid: rel, abs, backends")
        out = list(base)
        for index, key in enumerate(("rel", "abs")):
            if key in t:
                v = t[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or \
                        not math.isfinite(v) or v < 0:
                    raise RulesError(f"{path}: [{where}] {key} = {v!r}: expected a number >= 0")
                out[index] = float(v)
        return out[0], out[1]

    rel, abs_ = numbers("images", table, (IMAGE_GATE_REL, IMAGE_GATE_ABS))
    backends = {}
    for name, t in table.get("backends", {}).items():
        if not isinstance(t, dict) or "backends" in t:
            raise RulesError(f"{path}: [images.backends.{name}] must be a table of rel, abs")
        backends[name] = numbers(f"images.backends.{name}", t, (rel, abs_))
    return ImageRules(rel, abs_, backends)


def _scored_jobs(out: Path) -> dict[str, list[tuple[str, str]]]:
    """stage -> [(backend, preset)] of the approximations a score folder holds (its
    metrics.csv), without the reference and its noise twin."""
    jobs: dict[str, set] = {}
    for row in read_metrics(Path(out) / "metrics.csv"):
        if row["backend"] not in (REFERENCE, NOISE_BACKEND):
            jobs.setdefault(row["stage"], set()).add((row["backend"], row["preset"]))
    return {stage: sorted(found) for stage, found in jobs.items()}


# With the baseline's seed a reference repeats its random numbers, so besides the Monte Carlo
# tests it is compared as a near-deterministic image, an extra signal: a pixel channel "moved"
# when it differs by more than this relative amount (float round-off of another CPU's vector
# width stays far below, but for the pixels whose paths branch the other way; one bounce fewer
# of eight moves the Cornell box's indirect pixels by ~0.4 % on average).
REFERENCE_REPEAT_REL = 1e-4
# ... and the repeat fails when more than this fraction of pixel channels moved. Not 0: the
# LLVM JIT compiles for the host's vector width and ISA, and the lanes' FMA contraction and
# reduction order follow it, so on another CPU a path that grazes an edge can branch the other
# way and some pixels move by their own noise. Measured on the CI stages at seed 0 against a
# baseline made at 8 lanes: 0.29-0.59 % of the Cornell box's indirect / beauty channels at 16
# and 4 lanes on one AVX-512 machine, 0.49-1.07 % against the baseline made on an AVX2 machine.
# Planted changes move far more (half the bake's AO samples: 25-69 %; one bounce fewer of
# eight: 48-56 %), so the limit sits between, about 5x over the widest spread measured.
REFERENCE_REPEAT_FRACTION = 0.05
# A reference fails when more than this fraction of its pixels are outliers (Welch's test at
# the Sidak level, `gipipe.scoring.metrics.compare_estimates`): pixels whose primary ray passes
# through a crease of the geometry may hit either wall on a CPU of another vector width.
REFERENCE_OUTLIER_FRACTION = 0.02


def _biased_references(out: Path, preset: str) -> list[Finding]:
    """A ``biased-reference`` finding per (stage, AOV) whose reference replaced NaN/Inf values
    by 0 (``reference_non_finite`` of the run's metrics.csv rows; value: the count)."""
    try:
        rows = read_metrics(Path(out) / "metrics.csv")
    except (OSError, GipipeError):
        return []   # the stages' findings say what is missing
    counts: dict[tuple[str, str], int] = {}
    for row in rows:
        count = row.get("reference_non_finite") or 0
        if count > 0:
            where = (row["stage"], row["aov"])
            counts[where] = max(counts.get(where, 0), int(count))
    return [Finding((stage, REFERENCE, preset, aov, "all", "non_finite"), "biased-reference",
                    None, float(count)) for (stage, aov), count in sorted(counts.items())]


def _is_monte_carlo(backend: str) -> bool:

    try:
        return is_monte_carlo(get_backend(backend))
    except GipipeError:   # a backend this installation lacks: judged by its images alone
        return False


def _seed(settings_json: str):
    import json

    try:
        return json.loads(settings_json).get("seed")
    except (ValueError, AttributeError):
        return None


def _size(image: np.ndarray) -> str:
    return f"{image.shape[1]}x{image.shape[0]}" + (f"x{image.shape[2]}" if image.ndim == 3 else "")


def _spp(settings_json: str):
    import json

    try:
        spp = json.loads(settings_json).get("spp")
    except (ValueError, AttributeError):
        return None
    return int(spp) if isinstance(spp, (int, float)) and spp >= 1 else None


def _moved_fraction(new: np.ndarray, old: np.ndarray) -> float:
    """Fraction of pixel channels of ``new`` that differ from ``old`` by more than
    `REFERENCE_REPEAT_REL` of their magnitude (plus 1e-7 absolute)."""
    a, b = new.astype(np.float64), old.astype(np.float64)
    limit = REFERENCE_REPEAT_REL * (np.abs(a) + np.abs(b)) + 1e-7
    return float(np.mean(np.abs(a - b) > limit))


def write_folder_baseline(out, baseline, reference_preset: str = "default") -> Path:
    """Store what `gate_folder` needs from the score folder ``out`` in ``baseline``: each
    approximation's AOVs (``<stage>/<backend>/<preset>.exr``), the stage's mean reference with its
    variance layers (``<stage>/reference.exr``), and ``baseline.json`` (what made it). Files of
    stages or jobs no longer scored are removed."""
    import shutil


    out, baseline = Path(out), Path(baseline)
    jobs = _scored_jobs(out)
    staging = baseline.with_name(baseline.name + ".new")
    shutil.rmtree(staging, ignore_errors=True)
    for stage, pairs in jobs.items():
        folder = staging / safe_name(stage)
        reference = load_reference(out, stage, reference_preset)
        layers = dict(reference.images)
        layers.update({variance_layer(k): v for k, v in reference.variances.items()})
        write_layers(folder / REFERENCE_FILE, layers, {"gipipe:settings": reference.settings_json})
        for backend, preset in pairs:
            render = read_result(output_dir(out, stage, backend, preset))
            write_layers(folder / safe_name(backend) / f"{safe_name(preset)}.exr", render.images,
                         {"gipipe:settings": render.settings_json})
    write_json(staging / BASELINE_FILE, {
        "gipipe_version": __version__, "reference_preset": reference_preset,
        "jobs": {stage: [list(p) for p in pairs] for stage, pairs in jobs.items()}})
    shutil.rmtree(baseline, ignore_errors=True)
    staging.rename(baseline)
    return baseline


def gate_folder(out, baseline, rules: ImageRules | None = None) -> GateReport:
    """Gate the score folder ``out`` against a baseline folder (`write_folder_baseline`); see
    the module doc. Raises `GipipeError` (exit 2) when either cannot be read."""
    import json


    rules = rules or ImageRules()
    out, baseline = Path(out), Path(baseline)
    try:
        manifest = json.loads((baseline / BASELINE_FILE).read_text())
        jobs = {stage: [tuple(p) for p in pairs] for stage, pairs in manifest["jobs"].items()}
        preset = manifest.get("reference_preset", "default")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise GipipeError(f"{baseline / BASELINE_FILE}: not a gate baseline ({exc}); make one "
                          "with gipipe gate OUT --baseline DIR --update") from None
    tests: list[dict] = []   # every gated statistic, decided once the family size is known
    findings = _biased_references(out, preset)
    for stage, pairs in jobs.items():
        try:
            old_ref, old_meta = read_layers(baseline / safe_name(stage) / REFERENCE_FILE)
        except (OSError, ValueError) as exc:
            raise GipipeError(f"{baseline}: stage {stage}: {exc}") from None
        try:
            reference = load_reference(out, stage, preset)
        except (OSError, ValueError):   # the run did not score this stage
            findings.append(Finding((stage, REFERENCE, preset, "*", "all", "pooled_z"),
                                    "missing", None, None))
            findings += [Finding((stage, b, p, "*", "surfaces", "mse_delta"), "missing", None,
                                 None) for b, p in pairs]
            continue
        same_seed = _seed(reference.settings_json) is not None and \
            _seed(reference.settings_json) == _seed(old_meta.get("gipipe:settings", "{}"))
        samples = (_spp(reference.settings_json), _spp(old_meta.get("gipipe:settings", "{}")))
        for aov, image in reference.images.items():
            if aov not in old_ref:
                continue
            key = (stage, REFERENCE, preset, aov, "all")
            if image.shape != old_ref[aov].shape:
                raise GipipeError(
                    f"{baseline / safe_name(stage) / REFERENCE_FILE}: {aov} is "
                    f"{_size(old_ref[aov])}, the run's {_size(image)}: score at the baseline's "
                    "--resolution, or write a new baseline with --update")
            result = M.compare_estimates(image, old_ref[aov], reference.variances.get(aov),
                                         old_ref.get(variance_layer(aov)), *samples)
            findings.append(Finding(key + ("outlier_fraction",), "pass"
                                    if result.outlier_fraction <= REFERENCE_OUTLIER_FRACTION
                                    else "regression", None, result.outlier_fraction,
                                    REFERENCE_OUTLIER_FRACTION))
            worst = float(result.pooled_z[np.argmax(np.abs(result.pooled_z))])   # signed
            tests.append({"key": key + ("pooled_z",), "z": worst, "delta": None,
                          "baseline": 0.0, "value": worst, "count": result.pooled_z.size})
            if same_seed:   # the same random numbers: an extra signal (module doc)
                moved = _moved_fraction(image, old_ref[aov])
                findings.append(Finding(key + ("moved_fraction",), "pass"
                                        if moved <= REFERENCE_REPEAT_FRACTION else "regression",
                                        None, moved, REFERENCE_REPEAT_FRACTION))
        # Approximations are gated on the surfaces (GI, not the filter mismatch at emitters
        # and the background, which a change to an approximation never moves anyway).
        regions = read_regions(out, stage)
        region = "surfaces" if "surfaces" in regions else "all"
        mask = regions[region]
        for backend, job_preset in pairs:
            key = (stage, backend, job_preset)
            try:
                old, old_meta = read_layers(baseline / safe_name(stage) / safe_name(backend)
                                            / f"{safe_name(job_preset)}.exr")
            except OSError as exc:
                raise GipipeError(f"{baseline}: {'/'.join(key)}: {exc}") from None
            try:
                render = read_result(output_dir(out, stage, backend, job_preset))
            except (OSError, ValueError):
                findings += [Finding(key + (aov, region, "mse_delta"), "missing", None, None)
                             for aov in old]
                continue
            new = render.images
            # A Monte Carlo backend (bake) with the baseline's seed repeats its random numbers:
            # like the reference, any move is a change (half the AO samples moves every texel
            # but not the MSE beyond its own seed-to-seed spread).
            repeats = _is_monte_carlo(backend) and _seed(render.settings_json) is not None and \
                _seed(render.settings_json) == _seed(old_meta.get("gipipe:settings", "{}"))
            for aov, old_image in old.items():
                if repeats and aov in new:
                    moved = _moved_fraction(new[aov], old_image)
                    findings.append(Finding(key + (aov, "all", "moved_fraction"),
                                            "pass" if moved <= REFERENCE_REPEAT_FRACTION
                                            else "regression", None, moved,
                                            REFERENCE_REPEAT_FRACTION))
                row_key = key + (aov, region, "mse_delta")
                if aov not in new or aov not in reference.variances:
                    findings.append(Finding(row_key, "missing", None, None))
                    continue
                if not np.all(np.isfinite(new[aov])):
                    findings.append(Finding(row_key, "not-finite", None, math.nan))
                    continue
                r, v = reference.aovs[aov].data, reference.variances[aov]
                delta, se = M.mse_delta(new[aov], old_image, r, v, mask)
                if _is_monte_carlo(backend):
                    # Two renders with other seeds, or with one seed on a CPU of another
                    # vector width: their own noise moves delta too (0 for a bit-exact repeat).
                    se = math.hypot(se, M.mse_delta_self_noise(new[aov], old_image, r, mask))
                before = M.mse(old_image, r, mask)
                z = delta / se if se > 0 else (0.0 if delta == 0 else math.copysign(math.inf,
                                                                                     delta))
                tests.append({"key": row_key, "z": z, "delta": delta, "baseline": before,
                              "value": before + delta,
                              "tolerance": rules.tolerance(backend, before)})
    # A pooled reference test counts once per channel it tests.
    threshold = M.sidak_z(sum(t.get("count", 1) for t in tests), IMAGE_GATE_ALPHA)
    for t in tests:
        if t["delta"] is None:   # the reference's pooled test: significance alone
            status = "regression" if abs(t["z"]) > threshold else "pass"
            findings.append(Finding(t["key"], status, t["baseline"], t["value"], threshold,
                                    t["z"]))
            continue
        changed = abs(t["z"]) > threshold and abs(t["delta"]) > t["tolerance"]
        status = "pass" if not changed else ("regression" if t["delta"] > 0 else "improvement")
        findings.append(Finding(t["key"], status, t["baseline"], t["value"], t["tolerance"],
                                t["z"]))
    return GateReport(findings)


# --------------------------------------------------------------------------------------------
# Console output
# --------------------------------------------------------------------------------------------

def print_gate(report: GateReport, run_path, baseline_path, console=None) -> None:
    """A rich table of the regressions, failures and improvements, then a one-line verdict."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = console or Console(width=160)
    shown = report.by_status("regression", "missing", "not-finite", "biased-reference",
                             "improvement")
    if shown:
        table = Table(title=f"gipipe gate: {escape(str(run_path))} vs {escape(str(baseline_path))}")
        with_z = any(f.z is not None for f in shown)
        for column in ("status", "stage", "backend", "preset", "aov", "region", "metric",
                       "baseline", "run", "tolerance") + (("z",) if with_z else ()):
            table.add_column(column, justify="right" if column in ("baseline", "run",
                                                                  "tolerance", "z") else "left")
        style = {"regression": "red", "missing": "red", "not-finite": "red",
                 "biased-reference": "red", "improvement": "green"}
        for f in sorted(shown, key=lambda f: (f.status != "improvement", f.key), reverse=True):
            cells = [f"[{style[f.status]}]{f.status}[/]"] + [escape(k) for k in f.key]
            cells += ["" if v is None else f"{v:.6g}" for v in (f.baseline, f.value, f.tolerance)]
            if with_z:
                cells.append("" if f.z is None else f"{f.z:.3g}")
            table.add_row(*cells)
        console.print(table)
    counts = report.counts()
    summary = ", ".join(f"{counts[s]} {s}" for s in ("pass", "improvement", "regression",
                                                      "missing", "not-finite",
                                                      "biased-reference") if counts.get(s))
    verdict = "[green]PASS[/]" if report.passed else "[red]FAIL[/]"
    console.print(f"{verdict}: {summary or 'no rows'}")


def print_image_gate(results, console=None) -> None:
    from rich.console import Console

    console = console or Console(width=160)
    for name, result in results:
        verdict = "[green]pass[/]" if result.passed else "[red]FAIL[/]"
        console.print(f"{verdict} {name}: {result.detail}")
