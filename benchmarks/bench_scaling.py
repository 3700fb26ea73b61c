"""How cost grows with the work (it should grow no faster than the work). Not a test.

    .venv/bin/python benchmarks/bench_scaling.py [--quick] [--only load,realtime,...] [--json F]

Each row times one kind of work at several sizes and fits ``time = c * size^p`` by least
squares on log-log axes; ``p`` is printed (1.0 = linear). What each row expects:

| row | size | expected p |
|---|---|---|
| load | triangles, 1e3..1e6 (one ``.usdc``, meshes of <= 20k triangles) | 1 |
| <backend> frame / ao pass | pixels, 256^2..1920x1080 (cornell_box) | <= 1 (fixed: shadow map) |
| <backend> ao pass vs samples | ssao/ssdo ``samples``, gtao ``slices`` (512^2) | <= 1 |
| reference vs spp / pixels | samples per pixel; pixels (cornell_box, cache off) | 1 |
| bake vs texels | atlas texels (wall_foot, ``texels_per_diagonal``) | 1 |
| batch vs workers | Dask LocalCluster workers 1, 2 (same batch) | -1 (ideal speed-up) |

A row whose exponent is above its expectation by more than `SUPERLINEAR_MARGIN` is flagged
``SUPER-LINEAR``: a bug to explain or fix. Fixed costs (shader set-up, a shadow map whose size
does not follow the window, kernel launches) pull exponents below 1 at small sizes; that is
not a bug. Times: the backends' own per-pass timings (median of frames after warm-up for the
real-time ones), best of ``--repeat``; load time is process CPU time (like bench_load.py);
the batch row is wall time. The machine is shared: `uptime` is printed first and last.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import gipipe  # noqa: F401  (before pxr/drjit, as everywhere)

ROOT = Path(__file__).resolve().parents[1]
CORNELL = ROOT / "stages" / "cornell_box.usda"
WALL_FOOT = ROOT / "stages" / "wall_foot.usda"
SUPERLINEAR_MARGIN = 0.15   # exponent above expectation by more than this: flagged
REALTIME = ("raster", "ssao", "ssdo", "gtao")
SAMPLE_SETTING = {"ssao": "samples", "ssdo": "samples", "gtao": "slices"}

SIZES = {  # default run / --quick
    "triangles": ([1_000, 10_000, 100_000, 1_000_000], [1_000, 10_000, 100_000]),
    "pixels": ([(256, 256), (512, 512), (1280, 720), (1920, 1080)], [(256, 256), (512, 512)]),
    "samples": ([4, 8, 16, 32], [4, 16]),
    "slices": ([1, 2, 4, 8], [1, 4]),
    "spp": ([16, 64, 256], [4, 16]),
    "ref_pixels": ([(64, 64), (128, 128), (256, 256)], [(32, 32), (64, 64)]),
    "texels_per_diagonal": ([64, 128, 256, 512], [32, 64, 128]),
    "workers": ([1, 2], [1, 2]),
}


def fit_exponent(sizes, times) -> float:
    """Slope of log(time) against log(size) (least squares)."""
    x, y = np.log(np.asarray(sizes, float)), np.log(np.asarray(times, float))
    return float(np.polyfit(x, y, 1)[0])


class Table:
    def __init__(self):
        self.rows = []

    def add(self, name: str, unit: str, sizes, times_ms, expected: float, note: str = ""):
        p = fit_exponent(sizes, times_ms)
        if expected < 0:  # a speed-up row: falling short of the ideal is not super-linear cost
            flag = "ok" if p <= expected + SUPERLINEAR_MARGIN else "below ideal"
        else:
            flag = "SUPER-LINEAR" if p > expected + SUPERLINEAR_MARGIN else "ok"
        row = {"row": name, "size": unit, "sizes": [float(s) for s in sizes],
               "ms": [round(float(t), 3) for t in times_ms], "exponent": round(p, 3),
               "expected": expected, "verdict": flag, "note": note}
        self.rows.append(row)
        points = ", ".join(f"{_short(s)}: {_ms(t)}" for s, t in zip(sizes, times_ms))
        print(f"| {name} | {unit} | {points} | {p:.2f} | {expected:g} | {flag} |"
              + (f" {note}" if note else ""), flush=True)


def _short(value: float) -> str:
    value = float(value)
    if value >= 1e6:
        return f"{value / 1e6:.3g}M"
    if value >= 1e3:
        return f"{value / 1e3:.3g}k"
    return f"{value:g}"


def _ms(t: float) -> str:
    return f"{t:.3g} ms" if t < 1000 else f"{t / 1000:.3g} s"


def _best(fn, repeat: int) -> float:
    return min(fn() for _ in range(max(1, repeat)))


# --------------------------------------------------------------------------------------------
# load time vs triangles
# --------------------------------------------------------------------------------------------

def build_grid_stage(path: Path, triangles: int) -> int:
    """A .usdc of square grid meshes (<= 20k triangles each) with about ``triangles``
    triangles, a camera and a distant light; returns the exact triangle count."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, Vt

    meshes = max(1, triangles // 20_000)
    quads = max(1, round(math.sqrt(triangles / meshes / 2)))
    s = np.linspace(0.0, 1.0, quads + 1)
    a, b = np.meshgrid(s, s, indexing="ij")
    points = Vt.Vec3fArray.FromNumpy(
        np.stack([a.ravel(), np.zeros(a.size), b.ravel()], 1).astype(np.float32))
    n = quads + 1
    i, j = np.meshgrid(np.arange(quads), np.arange(quads), indexing="ij")
    v0 = (i * n + j).ravel()
    indices = Vt.IntArray.FromNumpy(
        np.stack([v0, v0 + 1, v0 + n + 1, v0 + n], 1).ravel().astype(np.int32))
    counts = Vt.IntArray.FromNumpy(np.full(quads * quads, 4, np.int32))
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    side = math.ceil(math.sqrt(meshes))
    for k in range(meshes):
        mesh = UsdGeom.Mesh.Define(stage, f"/World/M{k}")
        mesh.CreatePointsAttr(points)
        mesh.CreateFaceVertexCountsAttr(counts)
        mesh.CreateFaceVertexIndicesAttr(indices)
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.AddTranslateOp().Set(Gf.Vec3d(k % side, 0.0, k // side))
    camera = UsdGeom.Camera.Define(stage, "/World/Camera")
    camera.AddTranslateOp().Set(Gf.Vec3d(side / 2, side, side * 2))
    UsdLux.DistantLight.Define(stage, "/World/Sun").CreateIntensityAttr(1.0)
    stage.GetRootLayer().Save()
    del Sdf
    return meshes * quads * quads * 2


def bench_load(table: Table, quick: bool, repeat: int, tmp: Path) -> None:
    from gipipe.scene import load_stage

    counts, times = [], []
    for target in SIZES["triangles"][quick]:
        path = tmp / f"grid_{target}.usdc"
        counts.append(build_grid_stage(path, target))

        def once():
            start = time.process_time()
            scene = load_stage(path, require_camera=False)
            scene.triangles()
            return 1e3 * (time.process_time() - start)

        times.append(_best(once, repeat))
    table.add("load_stage + triangles()", "triangles", counts, times, 1.0)


# --------------------------------------------------------------------------------------------
# real-time backends vs pixels and samples
# --------------------------------------------------------------------------------------------

def _frame(scene, backend: str, **overrides):
    from gipipe.render import render_scene

    result = render_scene(scene, backend, "default", frames=3, warmup=1, **overrides)
    return result.timings_ms


def bench_realtime(table: Table, quick: bool, repeat: int, backends) -> None:
    from gipipe.scene import load_stage

    resolutions = SIZES["pixels"][quick]
    scenes = {r: load_stage(CORNELL, resolution=r) for r in resolutions}
    pixels = [w * h for w, h in resolutions]
    for backend in backends:
        frames = [min((_frame(scenes[r], backend) for _ in range(max(1, repeat))),
                      key=lambda t: sum(t.values())) for r in resolutions]
        table.add(f"{backend} frame", "pixels", pixels, [sum(t.values()) for t in frames], 1.0,
                  "frame = " + " + ".join(frames[0]))
        if "ao" in frames[0]:
            table.add(f"{backend} ao pass", "pixels", pixels, [t["ao"] for t in frames], 1.0)
    scene = load_stage(CORNELL, resolution=(512, 512))
    for backend in (b for b in backends if b in SAMPLE_SETTING):
        field = SAMPLE_SETTING[backend]
        counts = SIZES["slices" if field == "slices" else "samples"][quick]
        ao = [_best(lambda c=c: _frame(scene, backend, **{field: c})["ao"], repeat)
              for c in counts]
        table.add(f"{backend} ao pass", field, counts, ao, 1.0, "512x512")


# --------------------------------------------------------------------------------------------
# the reference vs spp and pixels; bake vs texels
# --------------------------------------------------------------------------------------------

def _reference_ms(resolution, spp: int) -> float:
    """Render passes only (ao + path, no translation); the second of two identical renders,
    so kernel compilation for this size and seed is not in it."""
    from gipipe.render import render_scene
    from gipipe.scene import load_stage

    scene = load_stage(CORNELL, resolution=resolution)
    for _ in range(2):
        t = render_scene(scene, "reference", spp=spp, seed=1, cache_dir="off").timings_ms
    return t.get("ao", 0.0) + t.get("path", 0.0)


def bench_reference(table: Table, quick: bool, repeat: int) -> None:
    spps = SIZES["spp"][quick]
    table.add("reference", "spp", spps,
              [_best(lambda s=s: _reference_ms((64, 64), s), repeat) for s in spps], 1.0,
              "64x64")
    resolutions = SIZES["ref_pixels"][quick]
    table.add("reference", "pixels", [w * h for w, h in resolutions],
              [_best(lambda r=r: _reference_ms(r, 16), repeat) for r in resolutions], 1.0,
              "16 spp")


def bench_bake(table: Table, quick: bool, repeat: int) -> None:
    from gipipe.render import render_scene
    from gipipe.scene import load_stage

    scene = load_stage(WALL_FOOT, resolution=(64, 64))
    render_scene(scene, "bake", "low", ao_samples=64, texels_per_diagonal=16.0, seed=1)  # JIT
    texels, times = [], []
    for density in SIZES["texels_per_diagonal"][quick]:
        best = math.inf
        for r in range(max(1, repeat)):  # another density or seed: the lightmap cache misses
            result = render_scene(scene, "bake", "low", ao_samples=64, seed=1 + r,
                                  texels_per_diagonal=float(density))
            best = min(best, result.metadata["bake_ms"])
        texels.append(result.metadata["atlas"]["texels"])
        times.append(best)
    table.add("bake (ao, 64 rays/texel)", "texels", texels, times, 1.0, "wall_foot")


# --------------------------------------------------------------------------------------------
# batch wall time vs Dask workers
# --------------------------------------------------------------------------------------------

BATCH_STAGES = ("wall_foot", "lone_plane", "parallel_planes", "cornell_box")
BATCH_RESOLUTION = ((128, 128), (64, 64))   # default / --quick
BATCH_SPP = (64, 16)


def _one_core() -> int:
    """On a worker: confine Dr.Jit's thread pool to one thread (llvmpipe: LP_NUM_THREADS)."""
    import gipipe  # noqa: F401  (before drjit)
    import drjit as dr

    dr.set_thread_count(1)
    return os.getpid()


def _batch_wall_s(workers: int, quick: bool, one_core: bool) -> tuple[float, float]:
    """Wall time of one score batch on a fresh LocalCluster of ``workers`` processes (one
    thread each), after a warm-up batch (imports, kernel compilation) on the same cluster.
    one_core: every worker renders on one core (Dr.Jit and llvmpipe each use all cores
    otherwise), so what is measured is how well jobs spread over workers.
    Returns (wall s, summed task compute s): their ratio says how busy the workers were, and
    the summed time against one worker's says how much concurrent tasks slowed each other."""
    from distributed import Client, LocalCluster, get_task_stream

    from gipipe.distributed import run_on_cluster
    from gipipe.scoring.score import ScoreOptions, run_score
    from rich.console import Console

    stages = [ROOT / "stages" / f"{s}.usda" for s in BATCH_STAGES[:2 if quick else 4]]
    with tempfile.TemporaryDirectory() as tmp:
        env = {"GIPIPE_CACHE": str(Path(tmp) / "cache")}
        if one_core:
            env["LP_NUM_THREADS"] = "1"
        with LocalCluster(n_workers=workers, processes=True, threads_per_worker=1,
                          dashboard_address=":0", env=env, silence_logs=40) as cluster:
            client = Client(cluster, set_as_default=False)
            if one_core:
                client.run(_one_core)
            console = Console(file=open(os.devnull, "w"))

            def batch(out: str, resolution):
                options = ScoreOptions(out=Path(tmp) / out, backends=("ssao", "gtao"),
                                       resolution=resolution, spp=BATCH_SPP[quick],
                                       scheduler=cluster.scheduler_address)
                summary = run_score(stages, options, console, run_on_cluster)
                assert summary.exit_code == 0, summary.failures

            batch("warm", (16, 16))
            with get_task_stream(client=client) as stream:
                start = time.perf_counter()
                batch("timed", BATCH_RESOLUTION[quick])
                wall = time.perf_counter() - start
            busy = sum(ss["stop"] - ss["start"] for task in stream.data
                       for ss in task["startstops"] if ss["action"] == "compute")
            client.close()
            return wall, busy


def bench_workers(table: Table, quick: bool) -> None:
    counts = SIZES["workers"][quick]
    w, h = BATCH_RESOLUTION[quick]
    for one_core in (False, True):
        runs = [_batch_wall_s(n, quick, one_core) for n in counts]
        times = [1e3 * wall for wall, _ in runs]
        (wall1, busy1), (wall_n, busy_n) = runs[0], runs[-1]
        table.add("score batch (Dask)" + (", 1 core per worker" if one_core else ""),
                  "workers", counts, times, -1.0,
                  f"{2 if quick else 4} stages x (reference, noise, ssao, gtao), {w}x{h}, "
                  f"{BATCH_SPP[quick]} spp; speed-up {wall1 / wall_n:.2f}x on "
                  f"{os.cpu_count()} CPUs; {counts[-1]} workers busy "
                  f"{100 * busy_n / (counts[-1] * wall_n):.0f} % of the wall time; summed task "
                  f"time {busy_n / busy1:.2f}x one worker's")


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "load average: %.2f, %.2f, %.2f" % os.getloadavg()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer, smaller sizes")
    parser.add_argument("--only", default="load,realtime,reference,bake,workers")
    parser.add_argument("--backends", default=",".join(REALTIME))
    parser.add_argument("--repeat", type=int, default=1, help="best of N per point")
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args(argv)
    only = set(args.only.split(","))
    table = Table()
    print(f"# before: {uptime()}; {os.cpu_count()} CPUs", flush=True)
    print("| row | size | points | exponent | expected | verdict |")
    print("|---|---|---|---|---|---|")
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        if "load" in only:
            bench_load(table, args.quick, args.repeat, Path(tmp))
        if "realtime" in only:
            bench_realtime(table, args.quick, args.repeat,
                           [b for b in args.backends.split(",") if b])
        if "reference" in only:
            bench_reference(table, args.quick, args.repeat)
        if "bake" in only:
            bench_bake(table, args.quick, args.repeat)
        if "workers" in only:
            bench_workers(table, args.quick)
    print(f"# after: {uptime()}; {time.perf_counter() - started:.0f} s", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(table.rows, indent=1))
    for verdict, meaning in (("SUPER-LINEAR", "super-linear (explain or fix)"),
                             ("below ideal", "speed-up below ideal")):
        flagged = [r["row"] + " vs " + r["size"] for r in table.rows if r["verdict"] == verdict]
        if flagged:
            print(f"# {meaning}: " + "; ".join(flagged))
    return 0


if __name__ == "__main__":
    sys.exit(main())
