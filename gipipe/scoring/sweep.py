"""``gipipe sweep``: what accuracy costs in time.

Scores every preset of every requested backend (the `gipipe.scoring.score` job machinery, so a sweep
resumes and shares ``--out`` safely like a score), plus the reference itself at 1, 4, 16, ...
samples per pixel below its own setting (backend ``reference``, preset ``spp<N>``, another seed,
never from the cache: their render time is the point). Then:

    DIR/metrics.csv     every row, as `gipipe score` writes it
    DIR/pareto.csv      stage, backend, preset, aov, metric, time_ms, error, on_front,
                        flicker (a shot's: its error is the mean over frames, flicker the
                        whole shot's `gipipe.scoring.temporal` flicker; empty for a single frame),
                        bake_ms (the one-off bake, empty when there is none)
    DIR/plots/<stage>_<aov>_<metric>.png / .svg
                        error vs time, log-log: each backend's presets joined (a marker
                        per preset, named in the legend), the Pareto front (dashed), the reference's measured convergence and its ideal
                        error ~ spp^-p line (p = 1 for squared errors, 1/2 otherwise), which
                        shows the time at which ray tracing overtakes each approximation.
                        A shot's points have marker area proportional to their flicker, the
                        third quantity a shot trades. A baked run also shows its one-off bake:
                        a hollow marker at the bake's time, joined to its per-frame point.

A point is on the front when no other point of its (stage, aov, metric) is at least as fast and
at least as accurate, and strictly better in one. Time is the per-frame ``time_ms`` (a bake's
one-off ``bake_ms`` is not in it).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gipipe.backends.registry import available_backends, get_backend
from gipipe.io.atomic import atomic_path
from gipipe.io.outputs import REFERENCE, safe_name
from gipipe.io.pareto import FILE as PARETO_FILE, pareto_points, parse_spp, write_pareto
from gipipe.scoring.score import ScoreOptions, ScoreSummary, default_backends, run_score

log = logging.getLogger("gipipe")

# Metrics the plots show (the front is computed for `PARETO_METRICS`).
PLOT_METRICS = ("relmse", "flip_ldr", "flip_hdr")
SQUARED_ERRORS = frozenset({"mse", "relmse"})  # Monte Carlo: error ~ 1/spp (others ~ 1/sqrt)
FLICKER_MARKER_AREA = 400.0   # points^2 of the marker of a plot's most flickering run


@dataclass
class SweepSummary:
    score: ScoreSummary
    pareto_csv: Path | None   # None: nothing was scored
    plots: list[Path]


def reference_spp_ladder(spp: int) -> tuple[int, ...]:
    """1, 4, 16, ... strictly below ``spp`` (the full-spp point is the reference-noise job)."""
    ladder, n = [], 1
    while n < spp:
        ladder.append(n)
        n *= 4
    return tuple(ladder)


# One marker per preset of a backend (the colour is the backend's): each point is named in the
# legend, never by a label beside it, so presets that land on one spot stay readable.
PRESET_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "*", "h", "p")
LEGEND_ROWS = 22   # legend entries per column beside the plot (7 pt text on a 4.4 inch figure)


def duration_text(ms: float) -> str:
    """A duration for a legend: ``0.802 s``, ``15 s``, ``3.48 min``, ``49 min``."""
    return f"{ms / 1000:.3g} s" if ms < 100_000 else f"{ms / 60_000:.3g} min"


def plot_pareto(points: list[dict], folder: Path,
                reference_spp: dict[str, int] | None = None) -> list[Path]:
    """One log-log plot per (stage, aov, metric in PLOT_METRICS); PNG and SVG. Returns paths.
    reference_spp: stage -> spp of each of the two references the errors are measured against
    (named on the error axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    groups: dict[tuple, list[dict]] = {}
    for p in points:
        if p["metric"] in PLOT_METRICS:
            groups.setdefault((p["stage"], p["aov"], p["metric"]), []).append(p)
    for (stage, aov, metric), group in sorted(groups.items()):
        fig = pareto_figure(stage, aov, metric, group, (reference_spp or {}).get(stage))
        if fig is None:
            continue
        for suffix in (".png", ".svg"):
            path = folder / f"{safe_name(stage)}_{safe_name(aov)}_{safe_name(metric)}{suffix}"
            with atomic_path(path) as tmp:
                fig.savefig(tmp, format=suffix[1:])
            written.append(path)
        plt.close(fig)
    return written


def pareto_figure(stage: str, aov: str, metric: str, group: list[dict],
                  reference_spp: int | None = None):
    """The matplotlib figure of one (stage, aov, metric) group of pareto points (None when
    fewer than two have an error above 0): each backend a colour, its presets joined in time
    order, each preset a marker named in the legend beside the axes; the reference's measured
    ladder (its spp in the legend), its ideal convergence, the Pareto front."""
    import matplotlib.pyplot as plt

    positive = [p for p in group if p["error"] > 0]
    if len(positive) < 2:
        return None
    fig, ax = plt.subplots(figsize=(8.4, 4.4), dpi=110, layout="constrained")   # resized below
    backends = sorted({p["backend"] for p in positive}, key=lambda b: (b == REFERENCE, b))
    most_flicker = max((p["flicker"] for p in positive if p.get("flicker") is not None),
                       default=0.0)
    for backend in backends:
        line = sorted((p for p in positive if p["backend"] == backend),
                      key=lambda p: p["time_ms"])
        t = [p["time_ms"] for p in line]
        e = [p["error"] for p in line]
        if backend == REFERENCE:
            ladder = sorted(n for n in (parse_spp(p["preset"]) for p in line) if n)
            (drawn,) = ax.plot(t, e, marker="s", color="black", lw=1.2,
                               label=f"reference, measured at {', '.join(map(str, ladder))} spp")
        else:
            (drawn,) = ax.plot(t, e, lw=1.0)
            presets = sorted({p["preset"] for p in line})
            for p in sorted(line, key=lambda p: p["preset"]):
                marker = PRESET_MARKERS[presets.index(p["preset"]) % len(PRESET_MARKERS)]
                ax.plot([p["time_ms"]], [p["error"]], ls="", marker=marker, ms=6,
                        color=drawn.get_color(), markeredgecolor="white", markeredgewidth=0.5,
                        label=f"{backend} {p['preset']}")
                if p.get("bake_ms"):
                    # The one-off bake beside the per-frame cost: same error, the bake's time.
                    ax.plot([p["time_ms"], p["bake_ms"]], [p["error"], p["error"]], ls=":",
                            lw=0.8, color=drawn.get_color())
                    ax.plot([p["bake_ms"]], [p["error"]], ls="", marker=marker, ms=6,
                            mfc="none", color=drawn.get_color(), gid="bake",
                            label=f"{backend} {p['preset']}: one-off bake "
                                  f"{duration_text(p['bake_ms'])}")
        sized = [p for p in line if p.get("flicker") is not None]
        if sized and most_flicker > 0:
            # A shot: marker area proportional to the run's flicker, the plot's largest
            # FLICKER_MARKER_AREA (a steady run keeps its plain dot).
            ax.scatter([p["time_ms"] for p in sized], [p["error"] for p in sized],
                       s=[FLICKER_MARKER_AREA * p["flicker"] / most_flicker for p in sized],
                       color=drawn.get_color(), alpha=0.35, zorder=drawn.get_zorder() + 1,
                       gid="flicker")
    _ideal_reference_line(ax, [p for p in positive if p["backend"] == REFERENCE], metric,
                          min(p["error"] for p in positive))
    front = sorted((p for p in positive if p["on_front"]), key=lambda p: p["time_ms"])
    if front:
        ax.step([p["time_ms"] for p in front], [p["error"] for p in front], where="post",
                ls="--", color="grey", lw=1.0, label="Pareto front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    if most_flicker > 0:
        ax.scatter([], [], s=FLICKER_MARKER_AREA, color="grey", alpha=0.35,
                   label=f"area ~ flicker (largest {most_flicker:.3g})")
    baked = any(p.get("bake_ms") for p in positive if p["backend"] != REFERENCE)
    ax.set_xlabel("time per frame [ms]" + ("; hollow markers: the one-off bake" if baked else ""))
    against = f"the mean of 2 references at {reference_spp} spp" if reference_spp else \
        "the reference"
    ax.set_ylabel(f"{metric} vs {against}")
    ax.set_title(f"{stage}: {aov}")
    ax.grid(True, which="both", alpha=0.3)
    columns = max(1, math.ceil(len(ax.get_legend_handles_labels()[1]) / LEGEND_ROWS))
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
              ncols=columns)
    fig.set_size_inches(6.4 + 2.0 * columns, 4.4)   # the axes keep their width beside the key
    return fig


def _ideal_reference_line(ax, reference_points: list[dict], metric: str,
                         lowest_error: float) -> None:
    """error = c * spp^-p, drawn against time. c comes from the lowest-spp point (the one the
    full-spp reference's own noise disturbs least); ms per sample from the highest-spp point
    (the first render of a process also pays Mitsuba's kernel compilation). Drawn down to a
    third of the lowest error in the plot."""
    pts = sorted((p for p in reference_points if parse_spp(p["preset"])),
                 key=lambda p: parse_spp(p["preset"]))
    if not pts:
        return
    power = 1.0 if metric in SQUARED_ERRORS else 0.5
    first, last = pts[0], pts[-1]
    ms_per_spp = last["time_ms"] / parse_spp(last["preset"])
    start = parse_spp(first["preset"]) / 4
    stop = parse_spp(first["preset"]) * (first["error"] / (lowest_error / 3)) ** (1 / power)
    spp = np.logspace(math.log10(start), math.log10(max(stop, start * 10)), 50)
    error = first["error"] * (spp / parse_spp(first["preset"])) ** -power
    ax.plot(spp * ms_per_spp, error, ls=":", color="black", lw=0.8,
            label=f"reference ideal (error ~ spp^-{power:g})")


def run_sweep(stages, options: ScoreOptions, console=None, executor=None) -> SweepSummary:
    """Score every preset of every backend (and ``options.preset_files``) plus the reference
    ladder; write pareto.csv, plots."""

    backends = options.backends or default_backends()
    # an unknown name is left to run_score, which refuses it before any render (or skips it)
    presets = {name: tuple(get_backend(name).presets) for name in backends
               if name in available_backends()}
    for name, files in (options.preset_files or {}).items():   # --preset FILE.toml
        presets[name] = presets.get(name, ()) + tuple(files)
    reference = get_backend(REFERENCE)
    spp = options.spp or reference.settings_for(options.reference_preset).to_dict().get("spp", 1)
    options = ScoreOptions(out=options.out, backends=options.backends, preset=None,
                           resolution=options.resolution, spp=options.spp,
                           reference_preset=options.reference_preset,
                           edge_band_px=options.edge_band_px, presets=presets,
                           preset_files=options.preset_files,
                           reference_spps=reference_spp_ladder(int(spp)),
                           scheduler=options.scheduler, flip=options.flip,
                           reference_materials=options.reference_materials,
                           until_resolved=options.until_resolved,
                           time_budget_s=options.time_budget_s, frames=options.frames,
                           skip_unavailable=options.skip_unavailable,
                           allocation=options.allocation)
    summary = run_score(stages, options, console, executor)
    if not summary.rows:   # every stage failed: no empty pareto.csv either
        return SweepSummary(summary, None, [])
    points = pareto_points(summary.rows)
    out = Path(options.out)
    pareto_csv = write_pareto(out / PARETO_FILE, points)
    reference_spp: dict[str, int] = {}
    for row in summary.rows:
        if row.get("reference_spp"):
            reference_spp[row["stage"]] = max(reference_spp.get(row["stage"], 0),
                                              int(row["reference_spp"]))
    plots = plot_pareto(points, out / "plots", reference_spp)
    return SweepSummary(summary, pareto_csv, plots)
