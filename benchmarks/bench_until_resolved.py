"""Reference time to a decided ranking: ``gipipe score --until-resolved`` with adaptive and with
whole-frame allocation, against fixed-spp runs (not a test; run it and read it).

    .venv/bin/python benchmarks/bench_until_resolved.py [--quick] [--resolution 32]
        [--fixed-spp 256,1024] [--stages stages/wall_foot.usda,stages/cornell_box.usda]
        [--markdown]

Every method scores every available backend on each stage on its own (``--no-flip``: FLIP is
metric time, not reference time; seed 0; a fresh reference cache each, so every reference is
path traced):

- ``adaptive``: ``--until-resolved`` (``--allocation adaptive``): a 16-spp whole-frame pilot,
  then batches spread over pixels by the Neyman weights of the open questions;
- ``whole-frame``: ``--until-resolved --allocation whole-frame``: every pixel's spp doubles;
- ``fixed N``: one run at N spp per reference (default 256, `make gate`'s, and 1024).

Printed per stage and method: the reference samples spent per pixel (per reference, on average;
for until-resolved the ladder's last rung, which counts the pilot), the seconds spent in
reference renders (the batches' recorded render seconds), the whole score's wall time
(renders and metrics; until-resolved repeats the metrics each round), the pairs decided, and
whether the decided verdicts are identical to the whole-frame loop's (the same pairs decided,
the same way). The goal: adaptive >= 5x less reference time than whole-frame on the Cornell
box, with identical verdicts. A warm-up run at 2 spp per stage first compiles Mitsuba's kernels
(the first render of a process pays that), and a batch of per-pixel samples per stage compiles the
adaptive batches' kernels (for both material modes), so no timed run does; ``--repeat N`` runs
each method N times and prints the median times (at 24-32 px a reference render takes ~0.05 s,
and on shared cores one preemption moves it by more). Exit code 1 when
adaptive and whole-frame decide a pair differently.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gipipe.scoring.score import ScoreOptions, pair_decided, run_score  # noqa: E402


def _run(stage, out: Path, resolution: int, **options):
    os.environ["GIPIPE_CACHE"] = str(out / "cache")
    started = time.perf_counter()
    summary = run_score([stage], ScoreOptions(out=out / "score",
                                              resolution=(resolution, resolution),
                                              flip=False, seed=0, **options))
    return summary, time.perf_counter() - started


def _warm_up(stage, resolution: int) -> None:
    """Compile the kernels of the adaptive batches (`ReferenceBackend.render_samples`) for
    ``stage``: a few samples per pixel, in both material modes."""
    import numpy as np

    from gipipe.scoring import score
    from gipipe.backends.registry import get_backend
    from gipipe.scene import load_stage

    backend = get_backend("reference")
    scene = load_stage(stage, resolution=(resolution, resolution))
    counts = {k: np.full((resolution, resolution), 2) for k in ("ao", "path")}
    for materials in ("auto", "diffuse"):
        settings = backend.settings_for("default", scene, cache_dir="off", materials=materials,
                                        pixel_sampling=score.SCORE_PIXEL_SAMPLING)
        backend.render_samples(scene, settings, counts)


def _verdicts(rankings) -> dict:
    """(aov, region, lower, higher) of every decided pair -> its verdict; the pair is keyed by
    name order so every run names it alike."""
    found = {}
    for row in rankings:
        if not pair_decided(row):
            continue
        a, b = (row["a"], row["a_preset"]), (row["b"], row["b_preset"])
        key = (row["aov"], row["region"], *sorted((a, b)))
        found[key] = f"{a[0]}<{b[0]}" if row["verdict"] == "a_better" else "equivalent"
    return found


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="16 px")
    parser.add_argument("--resolution", type=int, default=32)
    parser.add_argument("--fixed-spp", default="256,1024", help="comma-separated spp")
    parser.add_argument("--stages", default="stages/wall_foot.usda,stages/cornell_box.usda")
    parser.add_argument("--markdown", action="store_true", help="also print a markdown table")
    parser.add_argument("--time-budget", type=float, default=None,
                        help="--until-resolved's reference seconds per stage (default 600)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs per stage and method; the times are their medians (a run "
                             "repeats the same samples and verdicts)")
    args = parser.parse_args(argv)
    if args.quick:
        args.resolution = 16
    stages = [ROOT / s for s in args.stages.split(",")]
    methods = {"adaptive": dict(until_resolved=True, allocation="adaptive",
                                time_budget_s=args.time_budget),
               "whole-frame": dict(until_resolved=True, allocation="whole-frame",
                                   time_budget_s=args.time_budget)}
    methods.update({f"fixed {n}": dict(spp=n) for n in (int(v) for v in
                                                          args.fixed_spp.split(","))})
    table, disagreements = [], 0
    print(f"{args.resolution}x{args.resolution}, every backend, --no-flip, seed 0")
    print(f"{'stage':16s} {'method':12s} {'spp':>6s} {'ref s':>8s} {'wall s':>8s} "
          f"{'decided':>9s} {'identical':>9s}  ladder")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for stage in stages:
            _run(stage, tmp / "warm" / stage.stem, args.resolution, spp=2)
            _warm_up(stage, args.resolution)
            found = {}
            for method, options in methods.items():
                runs = [_run(stage, tmp / stage.stem / f"{method.replace(' ', '')}-{k}",
                             args.resolution, **options) for k in range(args.repeat)]
                summary = runs[0][0]
                seconds = statistics.median(sum(r.reference_seconds.values()) for r, _ in runs)
                wall = statistics.median(w for _, w in runs)
                if summary.exit_code != 0 or not summary.rankings:
                    print(f"{stage.stem:16s} {method:12s} failed or nothing ranked: "
                          f"{summary.failures[:2]}")
                    continue
                rounds = summary.rounds.get(stage.stem)
                spp = rounds[-1]["spp"] if rounds else options["spp"]
                verdicts = _verdicts(summary.rankings)
                found[method] = verdicts
                pairs = len(summary.rankings)
                table.append({"stage": stage.stem, "method": method, "spp": spp,
                              "seconds": seconds,
                              "wall": wall, "decided": len(verdicts), "pairs": pairs,
                              "ladder": " -> ".join(str(r["spp"]) for r in rounds)
                              + ("" if rounds[-1]["stop"] == "decided"
                                 else f" (stop: {rounds[-1]['stop']})") if rounds else ""})
            base = found.get("whole-frame")
            for row in table:
                if row["stage"] != stage.stem:
                    continue
                mine = found.get(row["method"])
                row["identical"] = None if base is None or mine is None else mine == base
                if row["method"] == "adaptive" and base is not None and mine is not None:
                    both = set(mine) & set(base)
                    disagree = [k for k in both if mine[k] != base[k]]
                    disagreements += len(disagree)
                    for key in disagree:
                        print(f"  DISAGREE {stage.stem} {key}: adaptive {mine[key]}, "
                              f"whole-frame {base[key]}")
                print(f"{row['stage']:16s} {row['method']:12s} {row['spp']:6d} "
                      f"{row['seconds']:8.2f} {row['wall']:8.1f} "
                      f"{row['decided']:4d}/{row['pairs']:<4d} {str(row['identical']):>9s}  "
                      f"{row['ladder']}")
            adaptive = next((r for r in table if r["stage"] == stage.stem
                             and r["method"] == "adaptive"), None)
            whole = next((r for r in table if r["stage"] == stage.stem
                          and r["method"] == "whole-frame"), None)
            if adaptive and whole and adaptive["seconds"] > 0:
                print(f"{stage.stem}: whole-frame / adaptive reference time "
                      f"{whole['seconds'] / adaptive['seconds']:.1f}x, spp "
                      f"{whole['spp'] / adaptive['spp']:.1f}x")
    if args.markdown:
        print("\n| stage | method | reference spp | reference s | wall s | decided | "
              "verdicts = whole-frame's |")
        print("|---|---|---:|---:|---:|---:|---|")
        for row in table:
            same = {True: "yes", False: "no", None: "-"}[row["identical"]]
            print(f"| {row['stage']} | {row['method']} | {row['spp']} | {row['seconds']:.2f} | "
                  f"{row['wall']:.1f} | {row['decided']} of {row['pairs']} | {same} |")
    return 1 if disagreements else 0


if __name__ == "__main__":
    sys.exit(main())
