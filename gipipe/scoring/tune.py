"""``gipipe tune``: the settings of one real-time backend with the lowest AO error against the
reference over a set of stages, under a time budget per frame (docs/tuning.md).

The error of a setting is the mean over the stages of its AO ``mse_debiased`` on the
``surfaces`` region, with its standard error (sqrt(sum se_i^2) / n), exactly as ``gipipe score``
writes them to metrics.csv: every trial is a `gipipe.scoring.score.run_score` job, so the reference
is path traced once per stage (the reference cache, and the job records under ``DIR/trials``) and
the search renders only the backend; a rerun of the same command resumes.

The search, over `search_space` (the fields the backend tunes, each with the values it tries):

1. **Grid.** Every built-in preset, and the product of the grid fields' values (the fields that
   set the cost: slices x steps x denoise passes for GTAO, samples x blur x resolution for
   SSAO) over the backend's defaults. With ``--fields`` only those fields move: the grid of
   the grid fields among them, and only the built-in presets that differ from the defaults in
   those fields alone (`_Search.seed_presets`).
2. **Local search.** Coordinate (compass) search from the best: every tuned field moved to its
   neighbouring value on each side, all polled at once; move to the best decided improvement;
   when a poll finds none, poll half-way to those neighbours until a poll finds none.

The incumbent starts at the ``default`` preset (or the cheapest setting within the budget when
the default is over it). A setting replaces it only when the paired ranking test of
``gipipe score``'s rankings.csv (`gipipe.scoring.score.rank_pairs` per stage, deltas and standard
errors combined over the stages as the means are, `gipipe.scoring.score.decide_rankings`: Sidak over
the round's comparisons at `gipipe.scoring.score.RANKING_ALPHA`) decides it is better, by more than
that test's practical tolerance (``equivalent``): a difference within the reference's noise is a
tie, and neither a tie nor an equivalent setting is an improvement. Settings over the budget
(their mean time per frame over the stages) are tried and listed, never chosen.

Each stage is scored through a layer over it that asks for AO alone (`ao_layers`): the error is
the AO's, and so is the time per frame.

A stage that is a shot (``--frames``, or ``--frames stage``: its time range, `gipipe.shot`) is
scored per frame: its error is the frames' mean (their standard errors combined as above), and each
setting's AO flicker over the shot (metrics.csv's ``shot`` row, `gipipe.scoring.temporal`) is
reported beside it. Flicker is not optimised: ``--max-flicker`` only rules settings out, as the
budget does.

Outputs under ``--out DIR``:

    DIR/<backend>-tuned.toml   the chosen settings as a preset file (`gipipe.presets`)
    DIR/tune.csv               every setting tried: its values, error, stderr, time, the
                               comparison with the incumbent of its round, the verdict
                               (and its flicker, where stages are shots)
    DIR/ladder.csv             the tuned preset against every built-in one, on the tuning
                               stages and on the ``--check`` stages
    DIR/trials/                the search's score folder (one job per setting and stage)
    DIR/metrics.csv, rankings.csv, <stage>/...   a score of the built-in presets and
                               ``<backend>-tuned`` (from the file) on every stage, as
                               ``gipipe score`` writes it (``gipipe report DIR`` works)
"""
from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gipipe import __version__
from gipipe.backends.registry import available_backends, get_backend
from gipipe.configure import configure_stage
from gipipe.errors import GipipeError, SettingsError
from gipipe.io.aovs import FILE as AOVS_FILE
from gipipe.io.atomic import write_text
from gipipe.io.csv import cell as _cell
from gipipe.io.outputs import output_dir
from gipipe.io.regions import read_regions
from gipipe.jobs import job_paths
from gipipe.presets import load_preset_file, write_preset_file
from gipipe.progress import batch_progress
from gipipe.render import load_reference, no_effects_message, read_result
from gipipe.scene import load_stage
from gipipe.scoring.score import (REFERENCE, ScoreOptions, decide_rankings, expand_stages,
                                  rank_pairs, run_score)
from gipipe.scoring.temporal import SHOT_FRAME
from gipipe.shot import ShotFrame, parse_frames, shot_units

log = logging.getLogger("gipipe")

AOV = "ao"
TUNE_REGION = "surfaces"      # the region rankings.csv ranks
                              # (`gipipe.scoring.score.RANKING_REGIONS`)
# Small by default: a tuning run renders every setting on every stage; the reference is path
# traced once per stage and cached.
DEFAULT_RESOLUTION = (64, 64)
DEFAULT_SPP = 256
DEFAULT_MAX_EVALS = 300       # settings rendered (the built-in presets and the grid included)
# Timed frames per render (the backends' per-pass median over them; their default is 3): the
# budget compares wall-clock times, and on a shared llvmpipe machine a median of 3 frames
# moved by 2-4x between renders of one setting. The frames are identical images, so only the
# timing changes (and at 64x64 a frame costs a few ms against ~0.5 s of scoring per job).
TIMED_FRAMES = 9
TRIALS_DIR = "trials"
LAYERS_DIR = "stages"          # the AO-only layers over the stages (`ao_layers`)
START_PRESET = "default"


class TuneError(GipipeError):
    """Bad ``gipipe tune`` input, or a search with nothing to choose: one line."""


# --------------------------------------------------------------------------------------------
# The search space
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Knob:
    """One tuned setting and the values the search tries (ascending for numbers); grid: one of
    the fields whose values' product is the grid (the fields that set the cost)."""

    name: str
    values: tuple
    grid: bool = False

    @property
    def numeric(self) -> bool:
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.values)

    def neighbours(self, value, halve: bool = False) -> list:
        """The values next to ``value`` on each side (``halve``: half-way to them; integers move
        by one at least); for choices and flags, every other value. Both ends lie in the
        declared range, so every value between them does too."""
        if not self.numeric:
            return [v for v in self.values if v != value]
        below = [v for v in self.values if v < value][-1:]
        above = [v for v in self.values if v > value][:1]
        out = []
        for target in below + above:
            if halve and all(isinstance(v, int) for v in self.values):
                target = value + int(math.copysign(max(1, abs(round((target - value) / 2))),
                                                   target - value))
            elif halve:
                target = float(f"{(value + target) / 2:.6g}")
            if target != value:
                out.append(target)
        return list(dict.fromkeys(out))


def search_space(backend: str) -> dict[str, Knob]:
    """Name -> `Knob` of every setting ``backend`` tunes: the fields declared with ``tune=``
    (`gipipe.backends.base.setting`, which checks the values against the field's range and
    choices). The ``cost=True`` ones (the grid's) come first; within each group the fields the
    backend's own class declares come before those it inherits (a base shared with other
    backends: the blur, the kernel), each class's in declaration order. `TuneError` when it
    tunes none.

    The declarations tune the quality knobs only: not the AO radius (the stage defines it),
    the seeds, the timed frames, or the switches that change what ``ao`` means (GTAO's
    multi-bounce)."""

    settings_class = get_backend(backend).Settings
    tuned = [(name, d) for name, d in settings_class.declarations().items() if d.tune is not None]
    if not tuned:
        raise TuneError(f"--backend {backend}: no tunable settings declared; tunable: "
                        f"{', '.join(tunable_backends())}")

    def inherited(name: str) -> int:
        """How far up the class tree the field was first declared (0: the backend's class)."""
        return max(depth for depth, c in enumerate(settings_class.__mro__)
                   if name in vars(c).get("__annotations__", {}))

    ordered = sorted(tuned, key=lambda t: (not t[1].cost, inherited(t[0])))
    return {name: Knob(name, d.tune, d.cost) for name, d in ordered}


def tunable_backends() -> list[str]:
    """The registered backends whose settings declare tuned fields (imports each backend)."""

    return [name for name in sorted(available_backends()) if any(
        d.tune is not None for d in get_backend(name).Settings.declarations().values())]


# --------------------------------------------------------------------------------------------
# Trials
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)   # identity: a trial is one setting, tried once
class Trial:
    """One setting tried. values: the settings that differ from the backend's defaults."""

    label: str
    values: dict
    phase: str                          # "preset" | "grid" | "local" | "half-way"
    round: int
    stage_errors: dict[str, tuple[float, float]] = field(default_factory=dict)  # (mse, se)
    stage_times: dict[str, float] = field(default_factory=dict)                 # ms per frame
    comparison: dict | None = None      # the combined ranking row against the incumbent
    verdict: str = ""                   # better | tie | worse | over budget | start | ...
    chosen: bool = False
    stage_flicker: dict[str, float] = field(default_factory=dict)  # AO flicker of each shot

    @property
    def error(self) -> float:
        return sum(e for e, _ in self.stage_errors.values()) / len(self.stage_errors)

    @property
    def stderr(self) -> float:
        return math.sqrt(sum(s * s for _, s in self.stage_errors.values())) / len(self.stage_errors)

    @property
    def time_ms(self) -> float:
        return sum(self.stage_times.values()) / len(self.stage_times)

    @property
    def flicker(self) -> float | None:
        """The mean AO flicker over the stages that are shots (None: none is)."""
        values = list(self.stage_flicker.values())
        return sum(values) / len(values) if values else None

    def on(self, stages) -> "Trial":
        """This trial with the errors, times and flicker of ``stages`` (names) only."""
        return Trial(self.label, self.values, self.phase, self.round,
                     {s: self.stage_errors[s] for s in stages},
                     {s: self.stage_times[s] for s in stages}, self.comparison, self.verdict,
                     self.chosen, {s: self.stage_flicker[s] for s in stages
                                   if s in self.stage_flicker})


def canonical(backend, values: dict) -> dict:
    """``values`` checked by the backend's Settings and reduced to what differs from its
    defaults (so two spellings of one setting are one trial); `SettingsError` when invalid."""
    settings = backend.Settings.from_dict(values).to_dict()
    defaults = backend.Settings().to_dict()
    return {k: v for k, v in settings.items() if defaults[k] != v}


def trial_key(values: dict) -> str:
    return json.dumps(values, sort_keys=True)


def trial_label(backend, values: dict) -> str:
    """The built-in preset with these values (``default`` first), else ``t-<hash>``."""
    names = [START_PRESET] + [n for n in backend.presets if n != START_PRESET]
    for name in names:
        if name in backend.presets and canonical(backend, backend.presets[name]) == values:
            return name
    return "t-" + hashlib.sha256(trial_key(values).encode()).hexdigest()[:8]


@dataclass
class TuneOptions:
    """``gipipe tune``'s options (docs/tuning.md). budget_ms: mean time per frame allowed
    (None: any); fields: the tuned fields (None: all of `search_space`); frames: ``--frames``
    (`gipipe.shot`: START:END[:STEP] or ``stage``; None: every stage is one frame);
    max_flicker: the mean AO flicker over the shots allowed (None: any)."""

    out: Path
    backend: str
    budget_ms: float | None = None
    fields: tuple[str, ...] | None = None
    max_evals: int = DEFAULT_MAX_EVALS
    check: tuple = ()
    resolution: tuple[int, int] | None = DEFAULT_RESOLUTION
    spp: int | None = DEFAULT_SPP
    seed: int | None = None
    frames: str | None = None           # --frames: every stage as this shot
    max_flicker: float | None = None    # AO flicker allowed (None: any)


@dataclass
class TuneResult:
    preset_file: Path
    tuned: Trial
    trials: list[Trial]
    ladder: list[dict]                  # ladder.csv rows
    tune_csv: Path
    ladder_csv: Path
    z_note: str


def check_options(stages, options: TuneOptions):
    """Bad ``gipipe tune`` input as one line, before anything renders. Returns (backend,
    knobs, stage paths, check paths)."""

    backend = get_backend(options.backend)
    if backend.monte_carlo or AOV not in backend.effects:
        raise TuneError(f"--backend {options.backend}: tune searches a real-time backend's AO "
                        f"settings; {options.backend} is "
                        + ("a Monte Carlo renderer" if backend.monte_carlo else "without AO"))
    knobs = search_space(options.backend)
    if options.fields is not None:
        unknown = [f for f in options.fields if f not in knobs]
        if unknown or not options.fields:
            raise TuneError(f"--fields: {options.backend} does not tune "
                            f"{', '.join(unknown) or 'nothing'}; tunable: {', '.join(knobs)}")
        knobs = {name: knobs[name] for name in options.fields}
    if options.budget_ms is not None and not (math.isfinite(options.budget_ms)
                                              and options.budget_ms > 0):
        raise TuneError(f"--budget-ms {options.budget_ms:g}: must be a time in ms > 0")
    if options.max_flicker is not None and not (math.isfinite(options.max_flicker)
                                                  and options.max_flicker > 0):
        raise TuneError(f"--max-flicker {options.max_flicker:g}: must be an AO flicker > 0")
    if options.frames is not None:

        parse_frames(options.frames)          # bad text: one line naming --frames
    if options.max_evals < 1:
        raise TuneError(f"--max-evals {options.max_evals}: must be >= 1")
    if options.spp is not None and options.spp < 1:
        raise TuneError(f"--spp {options.spp}: must be >= 1")
    paths, checks = expand_stages(stages), expand_stages(options.check)
    for path in paths + checks:
        if not path.is_file():
            raise TuneError(f"{path}: no such stage file")
    both = {p.resolve() for p in paths} & {p.resolve() for p in checks}
    if both:
        raise TuneError(f"--check {sorted(both)[0]}: also a tuning stage; held-out stages "
                        "must be others")
    names = [p.stem for p in paths + checks]
    if len(set(names)) != len(names):
        twice = next(n for n in names if names.count(n) > 1)
        raise TuneError(f"{next(p for p in paths + checks if p.stem == twice)}: given twice (or "
                        f"two stages named {twice!r}); every stage needs its own name in --out")
    if options.max_flicker is not None:

        units = [] if options.frames is None else shot_units(paths, options.frames)
        if sum(isinstance(u, ShotFrame) for u in units) < 2:
            raise TuneError(f"--max-flicker {options.max_flicker:g}: no tuning stage is a shot "
                            "of two frames or more; give --frames START:END, or --frames stage "
                            "for a stage's time range")
    return backend, knobs, paths, checks


# --------------------------------------------------------------------------------------------
# Scoring trials with gipipe.scoring.score
# --------------------------------------------------------------------------------------------

class _Scorer:
    """Scores settings of one backend on a set of stages into one score folder.

    A stage that is a shot (``--frames``, or ``--frames stage``: its time range, `gipipe.shot`) is
    scored frame by frame as ``gipipe score`` does; its error is the mean of its frames' (the
    ``mean`` row of metrics.csv), their standard errors combined as sqrt(sum se_f^2) / n, its
    time the frames' mean, and its flicker the ``shot`` row's AO flicker."""

    def __init__(self, backend, paths: list[Path], out: Path, options: TuneOptions):

        self.backend, self.paths, self.out, self.options = backend, paths, out, options
        self.reference_backend = REFERENCE
        self.references: dict[tuple, Any] = {}
        self.regions: dict[tuple, dict] = {}
        self.renders: dict[tuple, Any] = {}
        self.stages = [p.stem for p in paths]
        # stage -> its frames' labels (None: a single frame, no frame folder)
        self.frames: dict[str, list[str | None]] = {stage: [] for stage in self.stages}
        for unit in shot_units(paths, options.frames):
            self.frames[Path(unit).stem].append(getattr(unit, "label", None))

    @property
    def jobs_per_setting(self) -> int:
        """One job per stage, or per frame of a shot."""
        return sum(len(frames) for frames in self.frames.values())

    def score(self, trials: list[Trial]) -> int:
        """Render and score ``trials`` (recorded jobs are reused); fills their errors, times
        and flicker. Returns how many (setting, frame) jobs rendered (the others were
        recorded)."""
        from rich.console import Console


        if not trials:
            return 0
        name = self.backend.name
        rendered = sum(not job_paths(self.out, stage, name, t.label, frame)[0].exists()
                       for t in trials for stage in self.stages for frame in self.frames[stage])
        files = {t.label: t.values for t in trials if t.label not in self.backend.presets}
        timing = {"frames": TIMED_FRAMES} if "frames" in self.backend.Settings.names() else {}
        options = ScoreOptions(out=self.out, backends=(name,),
                               presets={name: tuple(t.label for t in trials)},
                               preset_files={name: files}, overrides={name: timing},
                               resolution=self.options.resolution, spp=self.options.spp,
                               flip=False, seed=self.options.seed, frames=self.options.frames)
        quiet = logging.getLogger("gipipe")
        level = quiet.level
        quiet.setLevel(max(level, logging.WARNING))   # one log line per render is noise here
        try:
            summary = run_score(self.paths, options, console=Console(stderr=True, quiet=True))
        finally:
            quiet.setLevel(level)
        if summary.failures:
            error = TuneError(summary.failures[0])
            error.exit_code = summary.exit_code
            raise error
        by_label = {t.label: t for t in trials}
        found: dict[tuple, dict] = {}   # (label, stage, frame) -> {metric: value, "time_ms"}
        for row in summary.rows:
            trial = by_label.get(row["preset"])
            if row["backend"] != name or trial is None or row["aov"] != AOV \
                    or row["region"] != TUNE_REGION:
                continue
            frame = row.get("frame") or None
            if row["metric"] == "flicker" and frame == SHOT_FRAME:
                trial.stage_flicker[row["stage"]] = float(row["value"])
            elif row["metric"] in ("mse_debiased", "mse_stderr") \
                    and frame in self.frames[row["stage"]]:
                cell = found.setdefault((trial.label, row["stage"], frame), {})
                cell[row["metric"]] = float(row["value"])
                cell["time_ms"] = float(row["time_ms"])
        for path, stage in zip(self.paths, self.stages):
            for trial in trials:
                cells = [found.get((trial.label, stage, frame), {})
                         for frame in self.frames[stage]]
                if not all("mse_debiased" in c and "mse_stderr" in c for c in cells):
                    raise TuneError(f"{path}: no AO error on the {TUNE_REGION} region for "
                                    f"{name} (no surface in view?)")
                n = len(cells)
                trial.stage_errors[stage] = (
                    sum(c["mse_debiased"] for c in cells) / n,
                    math.sqrt(sum(c["mse_stderr"] ** 2 for c in cells)) / n)
                trial.stage_times[stage] = sum(c["time_ms"] for c in cells) / n
        return rendered

    def _render(self, stage: str, label: str, frame: str | None):

        key = (stage, label, frame)
        if key not in self.renders:
            self.renders[key] = read_result(output_dir(self.out, stage, self.backend.name,
                                                       label, frame))
        return self.renders[key]

    def _reference(self, stage: str, frame: str | None):
        """The mean reference this backend's rows were scored against: the materials=diffuse
        one where score rendered it for a Lambertian backend (`gipipe.scoring.score`, Materials)."""

        key = (stage, frame)
        if key not in self.references:
            preset = "default"
            diffuse = f"{preset}-diffuse"
            if self.backend.shading == "diffuse" and (output_dir(
                    self.out, stage, self.reference_backend, diffuse, frame) / AOVS_FILE).exists():
                preset = diffuse
            self.references[key] = load_reference(self.out, stage, preset, frame)
            self.regions[key] = read_regions(self.out, stage, frame)
        return self.references[key], self.regions[key]

    def compare(self, challenger: Trial, incumbent: Trial, stages=None) -> dict:
        """The ranking row of ``challenger`` against ``incumbent`` over ``stages`` (names; all
        by default): per stage (per frame of a shot, then their mean, as the errors are)
        `gipipe.scoring.score.rank_pairs`; delta = mean of the stages' deltas (challenger minus
        incumbent), se = sqrt(sum se_i^2) / n, as the trials' errors are combined."""

        name = self.backend.name
        stages = list(stages or self.stages)
        challenger, incumbent = challenger.on(stages), incumbent.on(stages)
        deltas, variances, split = [], [], []
        for stage in stages:
            frame_deltas, frame_variances = [], []
            for frame in self.frames[stage]:
                reference, regions = self._reference(stage, frame)
                renders = {(name, t.label): self._render(stage, t.label, frame)
                           for t in (challenger, incumbent)}
                rows = [r for r in rank_pairs(stage, renders, reference, regions,
                                              (TUNE_REGION,)) if r["aov"] == AOV]
                if not rows:
                    raise TuneError(f"{stage}: no {TUNE_REGION} pixels with a reference "
                                    "variance to rank settings by")
                row = rows[0]
                sign = 1.0 if row["a_preset"] == challenger.label else -1.0
                frame_deltas.append(sign * row["delta"])
                frame_variances.append(row["se"] ** 2)
                split.append(abs(row["split_z"]))
            n_frames = len(frame_deltas)
            deltas.append(sum(frame_deltas) / n_frames)
            variances.append(sum(frame_variances) / n_frames ** 2)
        n = len(deltas)
        delta, se = sum(deltas) / n, math.sqrt(sum(variances)) / n
        a, b = (challenger, incumbent) if delta <= 0 else (incumbent, challenger)
        return {"stage": "+".join(stages), "aov": AOV, "region": TUNE_REGION,
                "a": name, "a_preset": a.label, "b": name, "b_preset": b.label,
                "mse_a": a.error, "mse_b": b.error, "delta": -abs(delta), "se": se,
                "z": -abs(delta) / se if se > 0 else (0.0 if delta == 0 else -math.inf),
                "split_z": max(split), "heavy_tailed": False,
                "challenger": challenger.label, "incumbent": incumbent.label,
                "signed_delta": delta}


def decide(rows: list[dict]) -> list[dict]:
    """`gipipe.scoring.score.decide_rankings` on one round's comparisons (Sidak over them), with the
    challenger's ``outcome``: better or worse (decided, and by more than rankings.csv's practical
    tolerance), equivalent (``equivalent``: within that tolerance, 1 % of the larger MSE), or
    tie (not decided: within the reference's noise)."""

    decide_rankings(rows)
    for row in rows:
        if row["equivalent"]:
            row["outcome"] = "equivalent"
        elif row["verdict"] != "a_better":
            row["outcome"] = "tie"
        else:
            row["outcome"] = "better" if row["a_preset"] == row["challenger"] else "worse"
    return rows


# --------------------------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------------------------

class _Search:
    def __init__(self, backend, knobs: dict[str, Knob], scorer: _Scorer, options: TuneOptions,
                 console):
        self.backend, self.knobs, self.scorer = backend, knobs, scorer
        self.options, self.console = options, console
        self.trials: dict[str, Trial] = {}   # key -> trial, in the order tried
        self.round = 0
        self.progress = None   # (a `gipipe.progress.batch_progress`, its task): settings scored

    def trial(self, values: dict, phase: str) -> Trial | None:
        """The trial of ``values`` (an existing one, or a new one; None when the backend's
        Settings reject them or the evaluation budget is spent)."""

        try:
            values = canonical(self.backend, values)
        except SettingsError:
            return None
        key = trial_key(values)
        if key in self.trials:
            return self.trials[key]
        if len(self.trials) >= self.options.max_evals:
            return None
        found = Trial(trial_label(self.backend, values), values, phase, self.round)
        self.trials[key] = found
        return found

    def within_budget(self, trial: Trial) -> bool:
        return self.options.budget_ms is None or trial.time_ms <= self.options.budget_ms

    def within_flicker(self, trial: Trial) -> bool:
        """Flicker is reported, not optimised: ``--max-flicker`` only rules settings out (a
        setting whose shots gave no flicker row is not ruled out)."""
        limit, flicker = self.options.max_flicker, trial.flicker
        return limit is None or flicker is None or flicker <= limit

    def eligible(self, trial: Trial) -> bool:
        return self.within_budget(trial) and self.within_flicker(trial)

    def run_round(self, candidates: list[Trial], incumbent: Trial | None) -> Trial | None:
        """Score ``candidates``; the incumbent after comparing them with ``incumbent`` (the
        start of the search when None)."""
        fresh = [t for t in candidates if not t.stage_errors]
        rendered = self.scorer.score(fresh)
        if self.progress is not None:
            progress, task = self.progress
            progress.update(task, completed=sum(bool(t.stage_errors)
                                                for t in self.trials.values()))
        for t in candidates:
            if not self.within_budget(t):
                t.verdict = "over budget"
            elif not self.within_flicker(t):
                t.verdict = "over flicker"
        eligible = [t for t in candidates if self.eligible(t)]
        if incumbent is None:
            start = self.trials.get(trial_key(canonical(self.backend, {})))
            if start is None or not self.eligible(start):
                if not eligible:
                    raise TuneError(self._nothing_eligible(candidates))
                start = min(eligible, key=lambda t: (t.time_ms, t.error))
            start.verdict, incumbent = "start", start
        challengers = [t for t in eligible if t is not incumbent]
        rows = decide([self.scorer.compare(t, incumbent) for t in challengers])
        for t, row in zip(challengers, rows):
            t.comparison, t.verdict = row, row["outcome"]
        better = [t for t, row in zip(challengers, rows) if row["outcome"] == "better"]
        best = min(better, key=lambda t: (t.error, t.time_ms)) if better else incumbent
        self.console.print(
            f"round {self.round}: {len(candidates)} settings ({rendered} renders, "
            f"{len(fresh) * self.scorer.jobs_per_setting - rendered} from earlier runs), "
            f"{len(better)} decided better than {incumbent.label}; incumbent {best.label} "
            f"{best.error:.4g} +- {best.stderr:.2g}, {best.time_ms:.3g} ms")
        return best

    def _nothing_eligible(self, candidates: list[Trial]) -> str:
        """The one line of a first round in which no setting meets the limits."""
        fast = [t for t in candidates if self.within_budget(t)]
        if not fast:
            cheapest = min(candidates, key=lambda t: t.time_ms)
            return (f"--budget-ms {self.options.budget_ms:g}: no setting is that fast; the "
                    f"fastest tried ({cheapest.label}: {_settings_text(cheapest.values)}) took "
                    f"{cheapest.time_ms:.3g} ms")
        steadiest = min(fast, key=lambda t: t.flicker)
        return (f"--max-flicker {self.options.max_flicker:g}: no setting"
                + (" within the budget" if self.options.budget_ms is not None else "")
                + f" flickers that little; the least ({steadiest.label}: "
                f"{_settings_text(steadiest.values)}) gave {steadiest.flicker:.3g}")

    def seed_presets(self) -> list[dict]:
        """The built-in presets the grid starts with: all of them, or with ``--fields`` those
        that differ from the defaults in those fields only (always ``default``): a search
        asked to tune some fields never changes the others."""
        presets = [dict(values) for values in self.backend.presets.values()]
        if self.options.fields is None:
            return presets
        return [{}] + [values for values in presets
                       if set(canonical(self.backend, values)) <= set(self.knobs)]

    def run(self) -> Trial:
        backend = self.backend
        seeds = [self.trial(values, "preset") for values in self.seed_presets()]
        grid_knobs = [k for k in self.knobs.values() if k.grid]
        grid = [self.trial(dict(zip((k.name for k in grid_knobs), point)), "grid")
                for point in itertools.product(*(k.values for k in grid_knobs))]
        candidates = list(dict.fromkeys(t for t in seeds + grid if t is not None))
        incumbent = self.run_round(candidates, None)
        halve = False
        while True:
            self.round += 1
            phase = "half-way" if halve else "local"
            polled = []
            for knob in self.knobs.values():
                value = backend.Settings.from_dict(incumbent.values).to_dict()[knob.name]
                for target in knob.neighbours(value, halve):
                    found = self.trial({**incumbent.values, knob.name: target}, phase)
                    if found is not None and found is not incumbent:
                        polled.append(found)
            polled = list(dict.fromkeys(polled))
            if not polled:
                if halve:
                    break
                halve = True
                continue
            moved = self.run_round(polled, incumbent)
            if moved is incumbent:
                if halve or len(self.trials) >= self.options.max_evals:
                    break
                halve = True
            else:
                incumbent = moved
        incumbent.chosen = True
        return incumbent


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------

def run_tune(stages, options: TuneOptions, console=None) -> TuneResult:
    """Search, write the preset file, score it against the built-in presets (module doc)."""
    from rich.console import Console


    console = console or Console(stderr=True, width=160)
    backend, knobs, sources, check_sources = check_options(stages, options)
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    paths = ao_layers(sources, out, backend.name)
    checks = ao_layers(check_sources, out, backend.name)
    search = _Search(backend, knobs, _Scorer(backend, paths, out / TRIALS_DIR, options), options,
                     console)
    # Settings scored of at most --max-evals (the search may stop sooner: the estimate of the
    # time left is an upper bound).
    with batch_progress(console) as progress:
        search.progress = progress, progress.add_task(f"tune {backend.name}",
                                                      total=options.max_evals, unit="settings")
        tuned = search.run()
    trials = list(search.trials.values())
    resolution = "x".join(map(str, options.resolution)) if options.resolution else "stage's"
    budget = "none" if options.budget_ms is None else f"{options.budget_ms:g} ms"
    flicker_limit = "none" if options.max_flicker is None else f"{options.max_flicker:g}"
    shot_frames = options.frames or "the stages' own time ranges"
    preset_path = write_preset_file(out / f"{backend.name}-tuned.toml", backend.name,
                                    tuned.values, [
        f"gipipe tune {__version__}: {backend.name} settings with the lowest mean AO error "
        f"(mse_debiased, {TUNE_REGION})",
        f"stages: {', '.join(str(p) for p in sources)}; resolution {resolution}; reference "
        f"{options.spp or 'its preset'} spp; budget {budget} per frame",
        f"error {tuned.error:.6g} +- {tuned.stderr:.2g} at {tuned.time_ms:.4g} ms per frame "
        f"({len(trials)} settings tried, DIR/tune.csv)"] + ([
        f"frames {shot_frames}; AO flicker "
        f"{tuned.flicker:.4g} (mean over the shots; max {flicker_limit})"]
        if tuned.flicker is not None else []))
    tuned_file = load_preset_file(preset_path, backend.name)   # what --preset FILE will read
    tune_csv = write_trials_csv(out / "tune.csv", trials, knobs)
    ladder = score_ladder(backend, tuned_file, paths, checks, out, options)
    ladder_csv = write_ladder_csv(out / "ladder.csv", ladder)
    thresholds = sorted({round(t.comparison["z_threshold"], 2) for t in trials if t.comparison})
    levels = (f"{thresholds[0]:.2f}" + (f"-{thresholds[-1]:.2f}" if len(thresholds) > 1 else "")
              if thresholds else "the Sidak threshold")
    note = ("a setting replaces the incumbent only when the paired ranking test of rankings.csv "
            f"decides it better (|z| > {levels}, Sidak over each round's comparisons) by more "
            "than 1 %; 'tie': within the reference's noise, 'equivalent': within 1 %: neither "
            "is an improvement")
    return TuneResult(preset_path, tuned, trials, ladder, tune_csv, ladder_csv, note)


def ao_layers(paths: list[Path], out: Path, backend: str) -> list[Path]:
    """For each stage, ``out/stages/<stem>.usda``: a layer over it that asks for AO alone
    (`gipipe.configure.configure_stage`; a stage that asks for no AO is refused), so that
    neither the reference nor the backend spends time on light transport the AO error does not
    see, and the time per frame is the AO's."""

    layers = []
    for path in paths:
        scene = load_stage(path, resolution=(8, 8))
        if AOV not in scene.effects.requested:
            raise TuneError(f"{path}: the stage asks for no AO, which tune measures; "
                            + no_effects_message(scene, backend).split("); ", 1)[-1])
        layers.append(configure_stage(path, effects=[AOV],
                                      into=out / LAYERS_DIR / f"{path.stem}.usda"))
    return layers


def score_ladder(backend, tuned_file, paths: list[Path], checks: list[Path], out: Path,
                 options: TuneOptions) -> list[dict]:
    """Score every built-in preset and the tuned one (from its file) on the tuning and the
    check stages into ``out`` (metrics.csv, rankings.csv as ``gipipe score`` writes them);
    ladder rows: each preset's error per stage set and its comparison with the tuned preset
    (Sidak over the built-in presets of that set)."""
    scorer = _Scorer(backend, paths + checks, out, options)
    builtin = [Trial(name, canonical(backend, values), "preset", 0)
               for name, values in backend.presets.items()]
    tuned = Trial(tuned_file.label, canonical(backend, tuned_file.values), "tuned", 0)
    scorer.score(builtin + [tuned])
    rows = []
    for stage_set, set_paths in (("tune", paths), ("check", checks)):
        if not set_paths:
            continue
        names = [p.stem for p in set_paths]
        comparisons = decide([scorer.compare(t, tuned, names) for t in builtin])
        for trial, c in [(tuned, None)] + list(zip(builtin, comparisons)):
            trial = trial.on(names)
            rows.append({"stages": stage_set, "stage_names": "+".join(names),
                         "preset": trial.label, "error": trial.error, "stderr": trial.stderr,
                         "time_ms": trial.time_ms, "flicker": trial.flicker,
                         "delta": None if c is None else c["signed_delta"],
                         "delta_se": None if c is None else c["se"],
                         "z": None if c is None else _signed_z(c),
                         "z_threshold": None if c is None else c["z_threshold"],
                         "equivalent": None if c is None else c["equivalent"],
                         "verdict": "tuned" if c is None else
                         {"better": "better than tuned", "worse": "worse than tuned",
                          "tie": "tie", "equivalent": "equivalent"}[c["outcome"]]})
    return rows


def _signed_z(comparison: dict) -> float:
    """z of the challenger minus the incumbent (negative: the challenger is lower)."""
    return math.copysign(abs(comparison["z"]), comparison["signed_delta"])


def _settings_text(values: dict) -> str:
    return " ".join(f"{k}={_short(v)}" for k, v in sorted(values.items())) or "(defaults)"


def _short(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value).lower() \
        if isinstance(value, bool) else str(value)


TRIAL_COLUMNS = ("label", "phase", "round", "settings", "error", "stderr", "time_ms",
                 "within_budget", "compared_with", "delta", "delta_se", "z", "z_threshold",
                 "equivalent", "verdict", "chosen")


def write_trials_csv(path: Path, trials: list[Trial], knobs: dict[str, Knob]) -> Path:
    """tune.csv: one row per setting tried (columns `TRIAL_COLUMNS`, then one per tuned field,
    then ``mse_<stage>`` per stage; where stages are shots, then ``flicker`` (the mean over
    the shots) and ``flicker_<stage>`` per shot); floats as ``repr``."""

    stages = list(dict.fromkeys(s for t in trials for s in t.stage_errors))
    shots = list(dict.fromkeys(s for t in trials for s in t.stage_flicker))
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(TRIAL_COLUMNS + tuple(knobs) + tuple(f"mse_{s}" for s in stages)
                    + (("flicker",) + tuple(f"flicker_{s}" for s in shots) if shots else ()))
    for t in trials:
        c = t.comparison or {}
        writer.writerow([
            t.label, t.phase, t.round, json.dumps(t.values, sort_keys=True), repr(t.error),
            repr(t.stderr), repr(t.time_ms), t.verdict != "over budget", c.get("incumbent", ""),
            _cell(c.get("signed_delta")), _cell(c.get("se")),
            _cell(_signed_z(c) if c else None),
            _cell(c.get("z_threshold")), _cell(c.get("equivalent")), t.verdict,
            "true" if t.chosen else "false"]
            + [_cell(t.values[k]) if k in t.values else "" for k in knobs]
            + [_cell(t.stage_errors[s][0]) if s in t.stage_errors else "" for s in stages]
            + ([_cell(t.flicker)] + [_cell(t.stage_flicker.get(s)) for s in shots]
               if shots else []))
    write_text(path, buffer.getvalue())
    return path


LADDER_COLUMNS = ("stages", "stage_names", "preset", "error", "stderr", "time_ms", "delta",
                  "delta_se", "z", "z_threshold", "equivalent", "verdict")


def write_ladder_csv(path: Path, rows: list[dict]) -> Path:
    """ladder.csv: `LADDER_COLUMNS`, and ``flicker`` where a stage set holds shots."""

    columns = LADDER_COLUMNS + (("flicker",) if any(r["flicker"] is not None for r in rows)
                                else ())
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row[c]) for c in columns])
    write_text(path, buffer.getvalue())
    return path


def _number(value: float | None) -> str:
    return "" if value is None else f"{value:.3g}"


def print_tune(result: TuneResult, console=None, rows: int = 20) -> None:
    """The settings tried (the ``rows`` lowest errors and the chosen one), the tuned preset
    against the built-in ones on each stage set, and where the files are."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = console or Console(width=160)
    trials = sorted(result.trials, key=lambda t: (t.verdict in ("over budget", "over flicker"),
                                                  t.error))
    shown = trials[:rows]
    if result.tuned not in shown:
        shown.append(result.tuned)
    table = Table(title=f"gipipe tune: {len(result.trials)} settings tried, {len(shown)} "
                        "lowest errors shown (all in tune.csv)",
                  caption=escape(result.z_note))
    shots = any(t.flicker is not None for t in result.trials)
    numbers = ("AO MSE +- SE", "ms/frame") + (("AO flicker",) if shots else ())
    for column in ("setting", "phase", "settings") + numbers + (
            "vs incumbent: delta +- SE (z)", "verdict"):
        table.add_column(column, justify="right" if column in numbers else "left")
    for t in shown:
        c = t.comparison
        versus = "" if c is None else (f"{c['incumbent']}: {c['signed_delta']:+.3g} +- "
                                       f"{c['se']:.2g} ({_signed_z(c):+.3g})")
        flicker = [_number(t.flicker)] if shots else []
        table.add_row(("* " if t.chosen else "") + t.label, t.phase,
                      escape(_settings_text(t.values)), f"{t.error:.4g} +- {t.stderr:.2g}",
                      f"{t.time_ms:.3g}", *flicker, escape(versus), t.verdict)
    console.print(table)
    for stage_set in ("tune", "check"):
        rows_ = [r for r in result.ladder if r["stages"] == stage_set]
        if not rows_:
            continue
        ladder = Table(title=f"{escape(rows_[0]['preset'])} against the built-in "
                             f"presets on the {'tuning' if stage_set == 'tune' else 'held-out'} "
                             f"stages ({escape(rows_[0]['stage_names'])})")
        shots = any(r["flicker"] is not None for r in rows_)
        for column in ("preset", "AO MSE +- SE", "ms/frame") + (("AO flicker",) if shots
                                                                 else ()) + (
                "delta vs tuned +- SE (z)", "verdict"):
            ladder.add_column(column)
        for r in sorted(rows_, key=lambda r: r["time_ms"]):
            versus = "" if r["delta"] is None else \
                f"{r['delta']:+.3g} +- {r['delta_se']:.2g} ({r['z']:+.3g})"
            flicker = [_number(r["flicker"])] if shots else []
            ladder.add_row(escape(r["preset"]), f"{r['error']:.4g} +- {r['stderr']:.2g}",
                           f"{r['time_ms']:.3g}", *flicker, versus, r["verdict"])
        console.print(ladder)
    console.print(f"tuned preset: {escape(str(result.preset_file))} "
                  f"({escape(_settings_text(result.tuned.values))}); "
                  f"{escape(str(result.tune_csv))}, {escape(str(result.ladder_csv))}")
