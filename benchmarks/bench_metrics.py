"""What scoring one 1280x720 AOV costs, metric by metric, against the cheapest backend's frame.

Renders the Cornell box at 1280x720 with every available real-time backend, ``--repeat`` times
each (the frame time is the median of the backend's own per-pass timers), then times the exact
calls `gipipe.scoring.score.score_aovs` makes for one AOV: the FLIP map, the SSIM map, the all-pixel
rows and the ``edges`` rows (both reusing those maps), and the error maps written beside the render.

The reference role is played by the cheapest backend's own AOV, the test by a copy of it
perturbed by 1 % (+0.001): the metric cost does not depend on the size of the error, but HDR-FLIP's
cost does depend on the *reference*, which picks the exposure range, and a real render keeps the
black background that makes the Cornell box's range so wide (see the exposures line).

Prints, per AOV, each part, "all metrics" and "all but FLIP" as ratios to that frame (the
metrics should take well under the frame; FLIP dominates, so both ratios are shown).

    .venv/bin/python benchmarks/bench_metrics.py [--stage stages/cornell_box.usda] [--repeat 3]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import gipipe  # noqa: F401  (drjit LLVM before anything imports mitsuba)
from gipipe.scoring import metrics as M
from gipipe.backends.registry import available_backends
from gipipe.render import render_scene
from gipipe.scene import load_stage

ROOT = Path(__file__).resolve().parents[1]


def timed(function, repeat: int) -> float:
    """Median wall time of ``function()`` in ms over ``repeat`` calls."""
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        samples.append((time.perf_counter() - start) * 1e3)
    return statistics.median(samples)


def metric_costs(test: np.ndarray, reference: np.ndarray, aov: str, band: np.ndarray | None,
                 repeat: int) -> tuple[dict[str, float], float]:
    """{part: ms} for the calls score_aovs makes, and the ms of FLIP work among them."""
    mode = M.flip_mode(aov)
    peak = M.default_peak(reference, aov == "ao")
    flip = M.flip_map(test, reference, mode)
    ssim = M.ssim_map(test, reference, peak)
    costs = {
        f"FLIP map ({mode.upper()})": timed(lambda: M.flip_map(test, reference, mode), repeat),
        "SSIM map": timed(lambda: M.ssim_map(test, reference, peak), repeat),
        "all-pixel rows (maps reused)": timed(
            lambda: M.score_image(test, reference, aov, None, flip, ssim), repeat),
    }
    flip_work = costs[f"FLIP map ({mode.upper()})"] + timed(lambda: M.flip_statistics(flip),
                                                            repeat)
    if band is not None and band.any():
        costs["edges rows (maps reused)"] = timed(
            lambda: M.score_image(test, reference, aov, band, flip, ssim), repeat)
        flip_work += timed(lambda: M.flip_statistics(flip, band), repeat)
    costs["error maps"] = timed(lambda: M.error_maps(test, reference), repeat)
    costs["  of which mse+rmse+relmse+smape+psnr"] = timed(
        lambda: M.pointwise_metrics(test, reference, peak=peak), repeat)
    return costs, flip_work


def exposure_line(reference: np.ndarray) -> str:
    """Why HDR-FLIP costs what it does on this reference."""
    p = M.hdr_flip_exposures(reference)
    luminance = reference @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    return (f"HDR-FLIP exposures {p['numExposures']} (c = {p['startExposure']:.2f} .. "
            f"{p['stopExposure']:.2f}): max luminance {luminance.max():.3g}, median "
            f"{np.median(luminance):.3g}, {np.mean(luminance <= 0):.0%} of pixels black")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", default=str(ROOT / "stages" / "cornell_box.usda"))
    parser.add_argument("--resolution", default="1280x720")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--aovs", default="ao,beauty", help="AOVs to time (comma-separated)")
    args = parser.parse_args(argv)
    w, h = (int(v) for v in args.resolution.split("x"))
    print(f"{os.cpu_count()} CPUs, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"load average {os.getloadavg()[0]:.1f}")
    scene = load_stage(args.stage, resolution=(w, h))
    backends = sorted(n for n in available_backends() if n not in ("reference", "bake"))
    if not backends:
        print("no real-time backend available", file=sys.stderr)
        return 1
    frames, frame_ms = {}, {}
    for name in backends:
        results = [render_scene(scene, name) for _ in range(max(args.repeat, 1))]
        if not results[-1].aovs:
            continue
        frames[name] = results[-1]
        frame_ms[name] = statistics.median(r.time_ms for r in results)
        print(f"{name:8s} frame {frame_ms[name]:9.1f} ms (median of {len(results)}, "
              f"{results[-1].clock}); aovs {', '.join(results[-1].aovs)}")
    try:
        from gipipe.scoring.regions import depth_for_edges

        depth = depth_for_edges(scene)
        band = None if depth is None else M.edge_band(depth)
    except Exception as exc:  # the benchmark still measures the rest
        print(f"no edge band: {exc}", file=sys.stderr)
        band = None
    print(f"\nmetric cost per AOV at {w}x{h}, scored on the cheapest backend that produced it "
          f"(median of {args.repeat}):")
    for aov in args.aovs.split(","):
        producers = [n for n in frames if aov in frames[n].aovs]
        if not producers:
            print(f"  {aov}: no backend produced it")
            continue
        name = min(producers, key=lambda n: frame_ms[n])
        reference = frames[name].aovs[aov].data.astype(np.float32)
        test = np.clip(reference * 1.01 + 0.001, 0, None).astype(np.float32)
        if aov != "ao":
            print(f"  {aov:9s} {exposure_line(reference)}")
        costs, flip = metric_costs(test, reference, aov, band, args.repeat)
        for part, ms in costs.items():
            print(f"  {aov:9s} {part:38s} {ms:9.1f} ms")
        total = sum(ms for part, ms in costs.items() if not part.startswith(" "))
        frame = frame_ms[name]
        print(f"  {aov:9s} {'all metrics':38s} {total:9.1f} ms = {total / frame:5.2f}x the "
              f"{name} frame ({frame:.1f} ms); FLIP {flip / total:.0%} of it")
        print(f"  {aov:9s} {'all but FLIP':38s} {total - flip:9.1f} ms = "
              f"{(total - flip) / frame:5.2f}x the {name} frame")
    print(f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
