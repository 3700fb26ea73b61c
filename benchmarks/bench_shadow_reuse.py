"""What rendering static shadow maps once per shot saves (`gipipe.backends.gl.shadow_cache`).

    nice .venv/bin/python benchmarks/bench_shadow_reuse.py [--before OLD_CHECKOUT] [--repeat N]

Two measurements, each run as its own ``gipipe`` process on this checkout and, with
``--before``, on another checkout of gipipe (e.g. ``git worktree add /tmp/old main`` from
before the change), each with a fresh reference cache (``GIPIPE_CACHE``) and a fresh Dr.Jit
kernel cache (``DRJIT_CACHE_DIR``), so every run does the same work, compilation included; the
checkouts take turns, ``--repeat`` times, and each figure is the best of its runs:

- the demo shot: ``gipipe score stages/hallway_walk.usda`` with the Makefile's
  ``DEMO_SHOT_SCORE`` flags (16 frames; raster, gtao, hbao, bake; reference included), wall
  seconds of the whole command;
- the Cornell box as a 16-frame shot (``gipipe render --frames 0:15 --backend raster`` at
  96x72, default preset): the wall seconds of the command and raster's per-frame ms, the
  median over frames of ``total_ms`` less the one-off passes (``static_*``, ``bake*``), and
  the one-off ms, from each frame's ``timings.json`` (the same two figures for raster in the
  demo shot).

Prints each figure and, with ``--before``, the ratio before / after.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


def demo_shot_flags(root: Path) -> list[str]:
    """The Makefile's DEMO_SHOT_SCORE flags (the demo shot's score command)."""
    text = (root / "Makefile").read_text()
    found = re.search(r"^DEMO_SHOT_SCORE :=(.*?)(?<!\\)\n", text, re.M | re.S)
    if found is None:
        sys.exit(f"{root / 'Makefile'}: no DEMO_SHOT_SCORE")
    return found.group(1).replace("\\\n", " ").split()


def run(code: Path, args: list[str], scratch: Path) -> float:
    """Wall seconds of ``gipipe ARGS`` with ``code``'s package, a fresh GIPIPE_CACHE."""
    env = dict(os.environ, PYTHONPATH=str(code), GIPIPE_CACHE=str(scratch / "cache"),
               DRJIT_CACHE_DIR=str(scratch / "drjit"))
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "gipipe", *args], cwd=code, env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seconds = time.perf_counter() - started
    if done.returncode:
        sys.exit(f"gipipe {' '.join(args)} ({code}) failed:\n{done.stderr[-2000:]}")
    return seconds


def one_off(name: str) -> bool:
    return name.startswith(("bake", "static_"))


def raster_frames(out: Path, folder: str) -> tuple[float, float]:
    """(median per-frame ms, median one-off ms) over the frames raster wrote in
    ``out/folder/f*``."""
    frame_ms, once_ms = [], []
    for path in sorted(out.glob(f"{folder}/f*/timings.json")):
        passes = json.loads(path.read_text())["passes_ms"]
        frame_ms.append(sum(v for k, v in passes.items() if not one_off(k)))
        once_ms.append(sum(v for k, v in passes.items() if one_off(k)))
    if not frame_ms:
        sys.exit(f"{out}: no raster frames written")
    return statistics.median(frame_ms), statistics.median(once_ms)


def measure(code: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        shot = run(code, ["score", "stages/hallway_walk.usda", *demo_shot_flags(code),
                          "--out", str(scratch / "hw")], scratch)
        box = run(code, ["render", "stages/cornell_box.usda", "--backend", "raster",
                         "--frames", "0:15", "--resolution", "96x72", "--out",
                         str(scratch / "box")], scratch)
        walk_ms, walk_once_ms = raster_frames(scratch / "hw", "hallway_walk/raster/low")
        frame_ms, once_ms = raster_frames(scratch / "box", "cornell_box/raster/default")
    return {"hallway_walk score s": shot, "hallway_walk raster per-frame ms": walk_ms,
            "hallway_walk raster one-off ms": walk_once_ms, "cornell_box 16 frames s": box,
            "cornell_box raster per-frame ms": frame_ms, "cornell_box raster one-off ms": once_ms}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, help="another gipipe checkout to compare with")
    parser.add_argument("--repeat", type=int, default=1, help="runs per checkout (best kept)")
    args = parser.parse_args()
    runs: dict[str, list[dict]] = {"after": [], "before": []}
    for _ in range(max(1, args.repeat)):
        if args.before:
            runs["before"].append(measure(args.before.resolve()))
        runs["after"].append(measure(HERE))
    after = {k: min(r[k] for r in runs["after"]) for k in runs["after"][0]}
    before = {k: min(r[k] for r in runs["before"]) for k in after} if args.before else None
    for name, value in after.items():
        line = f"{name:34s} after {value:10.1f}"
        if before is not None:
            line += f"   before {before[name]:10.1f}"
            if after[name] > 0:
                line += f"   before / after {before[name] / after[name]:6.2f}"
        print(line)


if __name__ == "__main__":
    main()
