"""How much gipipe's reference costs over Mitsuba itself (not a test; run it and read it).

    .venv/bin/python benchmarks/bench_reference.py [--resolution 256] [--spp 64] [--repeats 3]
                                                   [--triangles 1000000]

1. The Cornell box (stages/cornell_box.usda) rendered by the reference backend (translation +
   gipipe_path with the emission/direct/indirect split and per-pixel variance; no AO pass, no
   cache) against Mitsuba's own ``path`` integrator on the same scene written natively as a
   Mitsuba dict (tests/test_reference_backend.py), same spp, resolution and max depth.
   Target: ratio <= 1.05. Kernels are compiled in a warm-up run first; runs alternate and the
   best of ``--repeats`` is kept (the machine is shared). CPU time (all threads) is printed
   beside wall time because it is less disturbed by other processes.
2. Translation time of a stage with ~1M triangles (one grid mesh), beyond `load_stage`.
   Target: under 1 s.
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gipipe  # noqa: E402,F401  (before mitsuba)
from gipipe.scene.effects import EffectPlan  # noqa: E402
from gipipe.scene import load_stage  # noqa: E402


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def bench_cornell(resolution: int, spp: int, repeats: int) -> dict:
    from gipipe.backends.mitsuba.reference import ReferenceBackend
    from gipipe.backends.mitsuba.translate import set_variant

    mi = set_variant("llvm_ad_rgb")
    tests = _load(ROOT / "tests" / "test_reference_backend.py", "test_reference_backend")
    scene = load_stage(ROOT / "stages" / "cornell_box.usda", resolution=(resolution, resolution))
    backend = ReferenceBackend()
    settings = backend.settings_for("default", scene, spp=spp, cache_dir="off")
    plan = EffectPlan(frozenset({"direct", "indirect", "emission"}), "authored")
    native_dict = tests.native_cornell_box(resolution, max_depth=settings.bounces + 2)
    native_dict["integrator"] = {"type": "path", "max_depth": settings.bounces + 2}

    def run_gipipe(seed):
        result = backend.render(scene, settings.replace(seed=seed), plan)
        assert result.aovs["beauty"].data.shape == (resolution, resolution, 3)

    def run_native(seed):
        native = mi.load_dict(native_dict)
        np.asarray(mi.render(native, spp=spp, seed=seed))

    run_gipipe(0)
    run_native(0)                     # warm-up: JIT kernels compiled and cached
    g_runs, n_runs = [], []
    for k in range(repeats):
        g_runs.append(_timed(lambda: run_gipipe(k + 1)))
        n_runs.append(_timed(lambda: run_native(k + 1)))
    g_wall, n_wall = min(w for w, _ in g_runs), min(w for w, _ in n_runs)
    g_cpu, n_cpu = min(c for _, c in g_runs), min(c for _, c in n_runs)
    samples = resolution * resolution * spp
    return {"gipipe_wall_s": g_wall, "native_wall_s": n_wall, "ratio_wall": g_wall / n_wall,
            "gipipe_cpu_s": g_cpu, "native_cpu_s": n_cpu, "ratio_cpu": g_cpu / n_cpu,
            "native_samples_per_s": samples / n_wall}


def bench_translation(triangles: int) -> dict:
    from pxr import Sdf, UsdGeom, Vt

    from gipipe.backends.mitsuba.translate import build_mitsuba_scene, set_variant

    set_variant("llvm_ad_rgb")
    build = _load(ROOT / "stages" / "build.py", "gipipe_stage_build")
    side = int(np.ceil(np.sqrt(triangles / 2)))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "million.usdc"
        stage = build.new_stage(path)
        grey = build.material(stage, "Grey", (0.5, 0.5, 0.5))
        n = side + 1
        s = np.linspace(-10, 10, n)
        a, b = np.meshgrid(s, s, indexing="ij")
        rng = np.random.default_rng(0)
        pts = np.stack([a.ravel(), 0.3 * rng.random(a.size), b.ravel()], axis=1)
        i, j = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
        v0 = (i * n + j).ravel()
        idx = np.stack([v0, v0 + 1, v0 + n + 1, v0 + n], axis=1).ravel()
        mesh = UsdGeom.Mesh.Define(stage, "/World/Grid")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(side * side, 4, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx.astype(np.int32)))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        build.bind(mesh.GetPrim(), grey)
        cam = build.camera(stage, "/World/Camera", (0, 8, 12), (0, 0, 0), clip=(0.1, 100.0))
        build.render_settings(stage, cam, (64, 64), effects=["ao"], ao_radius=0.5)
        stage.GetRootLayer().Save()
        started = time.perf_counter()
        scene = load_stage(path)
        load_s = time.perf_counter() - started
        build_mitsuba_scene(scene, with_emitters=False)          # warm-up (imports, plugins)
        runs, parts = [], []
        for _ in range(2):
            out = {}
            runs.append(_timed(lambda: out.setdefault(
                "t", build_mitsuba_scene(scene, with_emitters=False))))
            parts.append(out["t"].timings_ms)
        native_s = min(_timed(lambda: _native_mesh_scene(pts, idx, side))[0] for _ in range(2))
        _ = Sdf  # keep the import explicit: usd-core is what wrote the stage
    return {"triangles": scene.triangle_count, "load_stage_s": load_s,
            "translate_wall_s": min(w for w, _ in runs), "translate_cpu_s": min(c for _, c in runs),
            "buffers_s": min(p["buffers"] for p in parts) / 1e3,
            "mitsuba_scene_s": min(p["scene"] for p in parts) / 1e3,
            "native_indexed_scene_s": native_s}


def _native_mesh_scene(points, quads, side):
    """The same grid handed to Mitsuba directly as one indexed mesh: Mitsuba's own floor."""
    import mitsuba as mi

    tri = quads.reshape(-1, 4)[:, [0, 1, 2, 0, 2, 3]].reshape(-1, 3).astype(np.uint32)
    mesh = mi.Mesh("native", len(points), len(tri), has_vertex_normals=False,
                   has_vertex_texcoords=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(points.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(tri.ravel())
    params.update()
    return mi.load_dict({"type": "scene", "mesh": mesh})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--triangles", type=int, default=1_000_000)
    args = parser.parse_args(argv)
    cornell = bench_cornell(args.resolution, args.spp, args.repeats)
    print(f"cornell_box {args.resolution}x{args.resolution} at {args.spp} spp (best of "
          f"{args.repeats}):")
    print(f"  gipipe reference  wall {cornell['gipipe_wall_s']:.3f} s  cpu "
          f"{cornell['gipipe_cpu_s']:.3f} s")
    print(f"  native Mitsuba    wall {cornell['native_wall_s']:.3f} s  cpu "
          f"{cornell['native_cpu_s']:.3f} s  ({cornell['native_samples_per_s']:.3g} samples/s)")
    print(f"  ratio gipipe / native: wall {cornell['ratio_wall']:.3f}, cpu "
          f"{cornell['ratio_cpu']:.3f} (target <= 1.05)")
    tr = bench_translation(args.triangles)
    print(f"translation of a {tr['triangles']}-triangle stage: {tr['translate_wall_s']:.3f} s wall"
          f", {tr['translate_cpu_s']:.3f} s cpu (load_stage itself {tr['load_stage_s']:.2f} s)")
    print(f"  gipipe's buffers {tr['buffers_s']:.3f} s (target < 1 s) + Mitsuba scene/BVH build "
          f"{tr['mitsuba_scene_s']:.3f} s; the same grid as one native indexed mi.Mesh: "
          f"{tr['native_indexed_scene_s']:.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
