"""Where a backend's beauty MSE lies, against a box-filtered and a pixel-centre reference.

    .venv/bin/python scripts/edge_mse_share.py [--stage stages/cornell_box.usda]
        [--resolution 32x32] [--spp 1024] [--seed 0]

Renders the reference's AOVs twice (``pixel_sampling`` "box" and "centre", the same spp and
seed), every registered GL backend that draws ``beauty``, and prints per backend and sampling
the share of the debiased squared error sum_p (|x - r|^2 - tr V_p) that falls on the emitter's
pixels, on the emitter's edge (emitter pixels within one pixel of a non-emitter pixel, and the
non-emitter pixels within one pixel of the emitter), on the `edges` band `gipipe score` scores,
and on `surfaces`; with the debiased MSE over all pixels. Regions come from the geometry
AOVs as in `gipipe.scoring.score`. The reference cache is off (both renders are timed).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import gipipe  # noqa: E402,F401
from gipipe.scoring import metrics as M  # noqa: E402
from gipipe.render import render_scene  # noqa: E402
from gipipe.scene import load_stage  # noqa: E402
from gipipe.scoring.regions import EDGE_BAND_PX, geometry_regions  # noqa: E402


def emitter_masks(scene) -> tuple[np.ndarray, np.ndarray]:
    """((h, w) emitter pixels, (h, w) the emitter's edge) from the geometry AOVs the score's
    regions come from (`gipipe.backends.registry.geometry_backend`)."""
    from scipy.ndimage import binary_dilation, binary_erosion

    from gipipe.backends.registry import geometry_backend

    geometry = geometry_backend(("depth", "emission")).render_geometry(scene)
    emitter = np.isfinite(geometry.aovs["depth"].data) & \
        np.any(geometry.aovs["emission"].data > 0, axis=-1)
    square = np.ones((3, 3), bool)
    edge = binary_dilation(emitter, square) & ~binary_erosion(emitter, square, border_value=1)
    return emitter, edge


def gl_beauty_backends() -> list[str]:
    from gipipe.backends.registry import available_backends, get_backend

    names = []
    for name in sorted(available_backends()):
        backend = get_backend(name)
        if backend.monte_carlo or not {"direct", "emission"} & set(backend.effects):
            continue
        try:
            backend.check_available()
        except Exception as exc:  # noqa: BLE001 - report and leave it out
            print(f"{name}: unavailable ({exc})")
            continue
        names.append(name)
    return names


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", default=str(ROOT / "stages" / "cornell_box.usda"))
    parser.add_argument("--resolution", default="32x32")
    parser.add_argument("--spp", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    w, h = (int(v) for v in args.resolution.lower().split("x"))
    scene = load_stage(args.stage, resolution=(w, h))
    depth, surfaces = geometry_regions(scene)
    band = M.edge_band(depth, EDGE_BAND_PX, scene.camera.projection == "perspective")
    emitter, emitter_edge = emitter_masks(scene)
    regions = {"emitter": emitter, "emitter edge": emitter_edge, "edges band": band,
               "surfaces": surfaces}
    print(f"{Path(args.stage).name} {w}x{h}, reference {args.spp} spp, seed {args.seed}; "
          + ", ".join(f"{k} {100 * v.mean():.1f} % of pixels" for k, v in regions.items()))
    references = {}
    for sampling in ("box", "centre"):
        result = render_scene(scene, "reference", spp=args.spp, seed=args.seed,
                              pixel_sampling=sampling, cache_dir="off")
        aov = result.aovs["beauty"]
        references[sampling] = (aov.data.astype(np.float64), aov.variance.astype(np.float64))
    header = f"{'backend':8} {'reference':9} {'mse_debiased':>13} " + " ".join(
        f"{k:>13}" for k in regions)
    print(header)
    for name in gl_beauty_backends():
        test = render_scene(scene, name).aovs.get("beauty")
        if test is None:
            continue
        x = test.data.astype(np.float64)
        for sampling, (r, var) in references.items():
            per_pixel = np.sum((x - r) ** 2 - var, axis=-1)     # debiased, summed over channels
            total = per_pixel.sum()
            shares = " ".join(f"{100 * per_pixel[m].sum() / total:12.1f}%" for m in regions.values())
            print(f"{name:8} {sampling:9} {total / per_pixel.size / 3:13.4g} {shares}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
