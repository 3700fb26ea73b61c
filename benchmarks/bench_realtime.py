"""How fast the real-time backends are, pass by pass, and what GTAO buys over SSAO.

For every real-time backend the registry can import (raster, ssao, ssdo, gtao, hbao) and each of
its presets, on one stage at 1280x720 (``--resolution``):
  1. ms per pass (median of ``--frames`` frames after a warm-up frame; wall clock around
     ``ctx.finish()`` on llvmpipe, GL timer queries on a real GPU: the ``clock`` column), and the
     cost ratio of the AO pass to the G-buffer pass;
  2. how the AO pass grows with samples (ssao/ssdo: ``samples``; gtao: ``slices`` x 3 steps x 2
     sides): the exponent of a log-log fit (1 = linear) and the fixed + per-sample costs;
  3. the speed-up of ``downsampling=1`` over full resolution at equal samples (ssao, ssdo;
     target >= 3x), on the AO pass, on everything after the G-buffer, and on the effect's own
     passes (after the G-buffer less the raster pass' direct light, which both modes run at
     full resolution); full and half renders alternate, best of ``max(--repeat, 3)`` each, so a
     change of load hits both alike;
  4. GTAO vs SSAO AO error against the reference (``reference`` backend, Mitsuba) on the same
     stage at ``--error-resolution``, each preset paired with its frame time from (1), so the
     two can be compared at roughly equal time.

Not a test: it prints tables (rich) and, with ``--json``, writes the figures.

    .venv/bin/python benchmarks/bench_realtime.py                      # this machine, 1280x720
    .venv/bin/python benchmarks/bench_realtime.py --resolution 1920x1080 --skip-error   # a GPU
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

import gipipe  # noqa: F401  (drjit's LLVM before anything imports mitsuba)
from gipipe.backends.registry import available_backends, get_backend
from gipipe.scene.effects import EffectPlan
from gipipe.errors import GipipeError
from gipipe.scene import load_stage

ROOT = Path(__file__).resolve().parents[1]
# Every registered backend that rasterises in moderngl (a new one is benchmarked the day it is
# registered).
REALTIME = tuple(n for n in available_backends()
                 if type(get_backend(n)).__module__.startswith("gipipe.backends.gl"))
# What each backend is asked to compute here: its AO (plus SSDO's bounce), or raster's light;
# any other backend its AO.
PLANS = {"raster": {"direct"}, "ssdo": {"ao", "indirect"}}
# The knob that sets the per-pixel sample count, its sweep, and samples per pixel it means.
SAMPLE_SWEEPS = {
    "ssao": ("samples", (8, 16, 32, 64), lambda v: v),
    "ssdo": ("samples", (8, 16, 32), lambda v: v),
    "gtao": ("slices", (1, 2, 4, 8), lambda v: 2 * 3 * v),   # steps fixed at 3, two sides
    "hbao": ("directions", (2, 4, 8, 16), lambda v: 6 * v),  # steps fixed at 6
}
SAMPLE_SWEEP_FIXED = {"gtao": {"steps": 3}, "hbao": {"steps": 6}}
NOT_AFTER_GBUFFER = ("gbuffer", "shadow")


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--resolution {text!r}: expected WIDTHxHEIGHT, e.g. 1280x720")
    return w, h


def realtime_backends(names) -> dict:
    """name -> backend instance for the real-time backends that import and can run here."""
    found, known = {}, available_backends()
    for name in names:
        if name not in known:
            continue
        try:
            backend = get_backend(name)
            backend.check_available()
        except (ImportError, GipipeError) as exc:
            print(f"skipping {name}: {exc}", file=sys.stderr)
            continue
        found[name] = backend
    return found


def timing_overrides(backend, frames: int) -> dict:
    fields = set(backend.Settings.__dataclass_fields__)
    out = {}
    if "frames" in fields:
        out["frames"] = frames
    if "warmup" in fields:
        out["warmup"] = 1
    return out


REPEAT = 1  # set from --repeat


def run(backend, scene, preset: str, frames: int, repeat: int | None = None, **overrides):
    """Render ``repeat`` (default ``--repeat``) times; keep the render with the smallest total
    (each already a per-pass median over ``frames``). On a CPU shared with other jobs the
    smallest is the least disturbed."""
    plan = EffectPlan(frozenset(PLANS.get(backend.name, {"ao"})) & backend.effects, "authored",
                      {})
    settings = backend.settings_for(preset, scene, **timing_overrides(backend, frames), **overrides)
    results = [backend.render(scene, settings, plan) for _ in range(repeat or REPEAT)]
    return min(results, key=lambda r: r.time_ms)


def downsampling_pair(backend, scene, frames: int, rounds: int):
    """(full, half): 16-sample renders at ``downsampling`` 0 and 1, alternating for ``rounds``
    rounds; of each, the render with the smallest after-G-buffer total (the least disturbed)."""
    renders = {0: [], 1: []}
    for _ in range(rounds):
        for downsampling in (0, 1):
            renders[downsampling].append(run(backend, scene, "default", frames, repeat=1,
                                             samples=16, downsampling=downsampling))
    full, half = (min(renders[d], key=lambda r: after_gbuffer_ms(r.timings_ms)) for d in (0, 1))
    return full, half


def ao_pass_ms(timings: dict) -> float:
    return float(timings.get("ao", float("nan")))


def after_gbuffer_ms(timings: dict) -> float:
    return float(sum(v for k, v in timings.items() if k not in NOT_AFTER_GBUFFER))


def effect_passes_ms(timings: dict) -> float:
    """The screen-space effect's own passes: after the G-buffer, without the raster pass'
    direct light (which the composition needs at full resolution in both modes)."""
    return float(sum(v for k, v in timings.items() if k not in NOT_AFTER_GBUFFER + ("direct",)))


def fit_cost(samples, ms) -> dict:
    """log-log exponent (1 = linear) and the least-squares line ms = fixed + per_sample * n."""
    n, t = np.asarray(samples, float), np.asarray(ms, float)
    exponent = float(np.polyfit(np.log(n), np.log(t), 1)[0])
    per_sample, fixed = (float(v) for v in np.polyfit(n, t, 1))
    return {"exponent": exponent, "fixed_ms": fixed, "per_sample_ms": per_sample}


def masked_errors(ao: np.ndarray, reference: np.ndarray) -> dict:
    e = ao.astype(np.float64) - reference
    return {"rmse": float(np.sqrt(np.mean(e * e))), "bias": float(np.mean(e)),
            "mae": float(np.mean(np.abs(e)))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stage", default=str(ROOT / "stages" / "cornell_box.usda"))
    ap.add_argument("--resolution", default="1280x720", help="WIDTHxHEIGHT for timings")
    ap.add_argument("--frames", type=int, default=5, help="timed frames per render (median)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="renders per configuration; the fastest is kept (shared CPUs)")
    ap.add_argument("--backends", default=",".join(REALTIME))
    ap.add_argument("--error-resolution", default="256x144",
                    help="WIDTHxHEIGHT of the reference comparison (Mitsuba is the slow part)")
    ap.add_argument("--reference-spp", type=int, default=512)
    ap.add_argument("--skip-error", action="store_true", help="no reference comparison")
    ap.add_argument("--skip-presets", action="store_true",
                    help="no ms-per-pass table of the presets (nor the error table: it uses it)")
    ap.add_argument("--skip-sweeps", action="store_true", help="no cost-vs-samples sweep")
    ap.add_argument("--skip-downsampling", action="store_true",
                    help="no downsampling=1 vs full resolution comparison")
    ap.add_argument("--json", help="write every figure to this file")
    args = ap.parse_args(argv)
    global REPEAT
    REPEAT = max(1, args.repeat)

    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(120, Console().width))
    resolution = parse_resolution(args.resolution)
    scene = load_stage(args.stage, resolution=resolution)
    backends = realtime_backends([b.strip() for b in args.backends.split(",") if b.strip()])
    if not backends:
        console.print("no real-time backend can run here")
        return 1
    from gipipe.backends.gl.context import renderer_name

    device = renderer_name()
    console.print(f"[bold]{scene.name}[/] at {resolution[0]}x{resolution[1]}, {args.frames} frames "
                  f"(median) after 1 warm-up, best of {REPEAT}, renderer: {device}")
    figures: dict = {"stage": scene.name, "resolution": list(resolution), "device": device,
                     "frames": args.frames, "repeat": REPEAT, "presets": {}, "sweeps": {}, "downsampling": {},
                     "error": {}}

    # 1. ms per pass, every preset ------------------------------------------------------------
    table = Table(title="ms per pass (median)")
    for column in ("backend", "preset", "clock", "passes (ms)", "total ms", "AO / G-buffer"):
        table.add_column(column, justify="left" if column in ("backend", "preset", "passes (ms)",
                                                             "clock") else "right")
    for name, backend in backends.items():
        for preset in () if args.skip_presets else backend.presets:
            result = run(backend, scene, preset, args.frames)
            t = result.timings_ms
            ratio = ao_pass_ms(t) / t["gbuffer"] if "gbuffer" in t and "ao" in t else float("nan")
            figures["presets"][f"{name}/{preset}"] = {"timings_ms": t, "clock": result.clock,
                                                      "total_ms": result.time_ms,
                                                      "ao_over_gbuffer": ratio}
            table.add_row(name, preset, result.clock,
                          ", ".join(f"{k} {v:.1f}" for k, v in t.items()),
                          f"{result.time_ms:.1f}", "-" if math.isnan(ratio) else f"{ratio:.2f}")
    if not args.skip_presets:
        console.print(table)

    if not args.skip_sweeps:
        # 2. cost vs samples ------------------------------------------------------------------
        table = Table(title="AO pass cost vs samples per pixel")
        for column in ("backend", "knob", "samples/px", "AO pass ms", "exponent",
                       "fixed + per sample"):
            table.add_column(column, justify="right")
        for name, (knob, values, samples_of) in SAMPLE_SWEEPS.items():
            if name not in backends:
                continue
            samples, ms = [], []
            for value in values:
                overrides = {knob: value, **SAMPLE_SWEEP_FIXED.get(name, {})}
                result = run(backends[name], scene, "default", args.frames, **overrides)
                samples.append(samples_of(value))
                ms.append(ao_pass_ms(result.timings_ms))
            fit = fit_cost(samples, ms)
            figures["sweeps"][name] = {"knob": knob, "values": list(values), "samples": samples,
                                       "ao_ms": ms, **fit}
            table.add_row(name, knob, " ".join(map(str, samples)),
                          " ".join(f"{v:.1f}" for v in ms), f"{fit['exponent']:.2f}",
                          f"{fit['fixed_ms']:.1f} + {fit['per_sample_ms']:.2f} n")
        console.print(table)

    # 3. downsampling speed-up ----------------------------------------------------------------
    downsampled = [n for n in ("ssao", "ssdo") if n in backends and "downsampling" in
                   backends[n].Settings.__dataclass_fields__]
    if downsampled and not args.skip_downsampling:
        table = Table(title="downsampling=1 vs full resolution, equal samples (target >= 3x)")
        for column in ("backend", "samples", "AO pass full / half ms", "speed-up AO pass",
                       "after G-buffer full / half ms", "speed-up",
                       "effect passes full / half ms", "speed-up "):
            table.add_column(column, justify="right")
        lines = []
        for name in downsampled:
            backend = backends[name]
            full, half = downsampling_pair(backend, scene, args.frames, max(REPEAT, 3))
            a_full, a_half = ao_pass_ms(full.timings_ms), ao_pass_ms(half.timings_ms)
            e_full, e_half = after_gbuffer_ms(full.timings_ms), after_gbuffer_ms(half.timings_ms)
            x_full, x_half = effect_passes_ms(full.timings_ms), effect_passes_ms(half.timings_ms)
            figures["downsampling"][name] = {
                "samples": 16, "full": full.timings_ms, "half": half.timings_ms,
                "speedup_ao_pass": a_full / a_half, "speedup_after_gbuffer": e_full / e_half,
                "speedup_effect_passes": x_full / x_half}
            table.add_row(name, "16", f"{a_full:.1f} / {a_half:.1f}", f"{a_full / a_half:.2f}x",
                          f"{e_full:.1f} / {e_half:.1f}", f"{e_full / e_half:.2f}x",
                          f"{x_full:.1f} / {x_half:.1f}", f"{x_full / x_half:.2f}x")
            for label, result in (("full", full), ("half", half)):
                lines.append(f"  {name} {label}: " + ", ".join(
                    f"{k} {v:.1f}" for k, v in result.timings_ms.items()))
        console.print(table)
        console.print("after G-buffer: every pass but gbuffer and shadow (so the raster pass' "
                      "direct light, the same in both, counts); effect passes: also without "
                      "direct. ms per pass:\n" + "\n".join(lines))

    # 4. AO error vs the reference at roughly equal time ------------------------------------
    if not args.skip_error and not args.skip_presets and {"ssao", "gtao"} & set(backends):
        error_resolution = parse_resolution(args.error_resolution)
        try:
            reference_backend = get_backend("reference")
            reference_backend.check_available()
        except (ImportError, GipipeError) as exc:
            console.print(f"no reference comparison: {exc}")
            reference_backend = None
        if reference_backend is not None:
            small = load_stage(args.stage, resolution=error_resolution)
            plan = EffectPlan(frozenset({"ao"}), "authored", {})
            started = time.perf_counter()
            ref = reference_backend.render(
                small, reference_backend.settings_for("default", small, spp=args.reference_spp),
                plan)
            reference = ref.aovs["ao"].data.astype(np.float64)
            ref_sigma = float(np.sqrt(np.mean(ref.aovs["ao"].variance)))
            console.print(f"reference AO: {error_resolution[0]}x{error_resolution[1]}, "
                          f"{args.reference_spp} spp, {time.perf_counter() - started:.1f} s, "
                          f"rms standard error {ref_sigma:.4f} (an RMSE floor)")
            rows = []
            for name in ("ssao", "gtao"):
                if name not in backends:
                    continue
                backend = backends[name]
                for preset in backend.presets:
                    if backend.settings_for(preset, small).to_dict().get("multi_bounce"):
                        continue  # its ao is not the contract's (multi-bounce is brighter)
                    result = run(backend, small, preset, 1)
                    errors = masked_errors(result.aovs["ao"].data, reference)
                    timed = figures["presets"][f"{name}/{preset}"]
                    rows.append((name, preset, timed["total_ms"], after_gbuffer_ms(
                        timed["timings_ms"]), errors))
                    figures["error"][f"{name}/{preset}"] = {
                        **errors, "frame_ms": timed["total_ms"],
                        "ao_effect_ms": after_gbuffer_ms(timed["timings_ms"])}
            figures["error"]["_reference"] = {"resolution": list(error_resolution),
                                              "spp": args.reference_spp, "rms_sigma": ref_sigma}
            table = Table(title=f"AO error vs reference ({error_resolution[0]}x"
                                f"{error_resolution[1]}), time at {resolution[0]}x{resolution[1]}")
            for column in ("backend", "preset", "frame ms", "AO effect ms", "RMSE", "bias", "MAE"):
                table.add_column(column, justify="right")
            for name, preset, frame_ms, effect_ms, e in sorted(rows, key=lambda r: r[3]):
                table.add_row(name, preset, f"{frame_ms:.1f}", f"{effect_ms:.1f}",
                              f"{e['rmse']:.4f}", f"{e['bias']:+.4f}", f"{e['mae']:.4f}")
            console.print(table)
            # Pair each GTAO preset with the SSAO preset closest in AO-effect time.
            ssao_rows = [r for r in rows if r[0] == "ssao"]
            if ssao_rows:
                table = Table(title="GTAO vs SSAO at roughly equal time (AO effect ms)")
                for column in ("gtao preset", "ms", "RMSE", "ssao preset", "ms", "RMSE",
                               "GTAO better"):
                    table.add_column(column, justify="right")
                pairs = []
                for g in (r for r in rows if r[0] == "gtao"):
                    s = min(ssao_rows, key=lambda r: abs(math.log(r[3] / g[3])))
                    better = g[4]["rmse"] < s[4]["rmse"]
                    pairs.append({"gtao": g[1], "gtao_ms": g[3], "gtao_rmse": g[4]["rmse"],
                                  "ssao": s[1], "ssao_ms": s[3], "ssao_rmse": s[4]["rmse"],
                                  "gtao_better": better})
                    table.add_row(g[1], f"{g[3]:.1f}", f"{g[4]['rmse']:.4f}", s[1], f"{s[3]:.1f}",
                                  f"{s[4]['rmse']:.4f}", "yes" if better else "no")
                figures["error"]["_pairs"] = pairs
                console.print(table)

    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2, default=float))
        console.print(f"figures written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
