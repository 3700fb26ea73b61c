"""No ray through a crease leaks: a closed box seen from inside, at a resolution whose pixel
centres lie on its creases, rendered by the reference at every Dr.Jit vector width this CPU runs.

The box is [-1, 1]^3, its six walls emissive (radiance 1) and facing in, with flat normals; the
camera sits at its centre looking down -z through a square window of half-size 2 (tan of the
half angle). A pixel on an image diagonal looks along x = +-y, so where its ray reaches a side
wall it meets exactly the crease of two side walls, and where it reaches the back wall exactly
one of that wall's diagonals (one of the two is the edge its quad is split along). Two
readings, each a known answer:

    emission  A camera ray inside a closed box must hit a wall, and every wall faces it, so every
              pixel is exactly 1 (centre sampling: each sample is Le). A ray through an edge
              that misses both triangles, or passes behind one, reads 0.
    ao        At a crease the adjacent wall blocks exactly half the cosine-weighted hemisphere
              (the foot of an infinite wall), and the crease pixels judged lie farther than the
              AO radius from every other wall: AO is exactly 0.5 there, each sample a fair coin.
              A secondary ray that starts on the wrong side of the adjacent wall passes it (1.0)
              or hits its back (0.0). Judged per pixel within the Sidak-corrected z of the coin's
              standard error 0.5 / sqrt(spp) over the crease pixels of the three variants.

Variants: six separate quads whose edges coincide (as most exported rooms are authored), one
mesh of 8 shared points (welded), and the welded box and camera under a rotated, translated
parent (creases along no axis, far from the origin, met to within rounding). Each vector width
renders in its own process with a fresh DRJIT_CACHE_DIR (tests/drjit_width.py); a width this
machine cannot run is skipped with the reason.

On the code before (Embree's default mode, offsets along the hit surface's normal only) this
failed at 16, 8 and 4 lanes: in every variant one camera ray saw no wall (emission 0), and all
12 crease pixels of the unrotated boxes read AO 1.0. With Embree's robust mode alone they read
0.0; with the move back along the arriving ray alone (`rays.offset_ray_origin`) the camera ray
still escaped. About 4 s per width here (three 16x16 x 256 spp renders).
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import gipipe
from drjit_width import available_widths

ROOT = Path(__file__).resolve().parents[1]
RESOLUTION = 16          # any square grid puts pixel centres on the diagonals
WINDOW_HALF = 2.0        # tan(half angle): side walls from |ndc| = 0.5 out
AO_RADIUS = 0.25         # world units
SPP = 256
FAMILY_ALPHA = 1e-3
VARIANTS = ("quads", "welded", "rotated")

pytest.importorskip("mitsuba")

# Corners of [-1, 1]^3 and the six faces, counter-clockwise seen from inside (normals inward).
CORNERS = [(x, y, z) for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)]
FACES = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]


def _build_module():
    spec = importlib.util.spec_from_file_location("gipipe_stage_build", ROOT / "stages" / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _inward_normal(face) -> np.ndarray:
    p = np.asarray([CORNERS[i] for i in face], np.float64)
    n = np.cross(p[1] - p[0], p[2] - p[0])
    return n / np.linalg.norm(n)


def build_box(path: Path, variant: str) -> Path:
    """The closed box of the module doc as ``variant`` (see VARIANTS)."""
    from pxr import UsdGeom

    build = _build_module()
    stage = build.new_stage(path)
    glow = build.material(stage, "Glow", (0.5, 0.5, 0.5), emission=(1.0, 1.0, 1.0))
    parent = "/World/Box"
    if variant == "rotated":
        build.place(UsdGeom.Xform.Define(stage, parent), translate=(310.0, -120.0, 75.0),
                    rotate_xyz=(23.0, 41.0, -17.0))
    else:
        UsdGeom.Xform.Define(stage, parent)
    normals = [_inward_normal(f) for f in FACES]
    if variant == "quads":
        for k, (face, n) in enumerate(zip(FACES, normals)):
            build.mesh(stage, f"{parent}/Wall{k}", [CORNERS[i] for i in face], [4], [0, 1, 2, 3],
                       glow, uniform_normals=[n])
    else:
        build.mesh(stage, f"{parent}/Walls", CORNERS, [4] * 6, np.ravel(FACES), glow,
                   uniform_normals=normals)
    fov = math.degrees(2 * math.atan(WINDOW_HALF))
    cam = build.camera(stage, f"{parent}/Camera", (0, 0, 0), (0, 0, -1), fov_deg=fov,
                       clip=(0.01, 10.0))
    build.render_settings(stage, cam, (RESOLUTION, RESOLUTION), effects=["ao", "emission"],
                          ao_radius=AO_RADIUS)
    stage.GetRootLayer().Save()
    return path


def crease_pixels(n: int = RESOLUTION) -> list[tuple[int, int]]:
    """(row, col) of the diagonal pixels whose centre ray meets a side-wall crease farther than
    the AO radius (plus a margin) from the back wall; every other wall is 1.5 or more away."""
    pixels = []
    for i in range(n):
        a = abs(2.0 * (i + 0.5) / n - 1.0) * WINDOW_HALF   # |x| = |y| of the ray at z = -1
        if a > 1.0 and 1.0 - 1.0 / a > AO_RADIUS + 0.01:   # crease at z = -1 / a
            pixels += [(i, i), (i, n - 1 - i)]
    return pixels


# Runs in a fresh process at one vector width: renders each stage and writes its AOVs.
_WORKER = """
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
import drjit_width
width = int(sys.argv[2])
drjit_width.set_width(width)
from gipipe.render import render_scene
from gipipe.scene import load_stage
for stage, out in json.loads(sys.argv[3]):
    result = render_scene(load_stage(stage), "reference", spp=%d, pixel_sampling="centre",
                          cache_dir="off")
    np.savez(out, **{name: aov.data for name, aov in result.aovs.items()})
""" % SPP


@pytest.fixture(scope="module")
def stages(tmp_path_factory):
    folder = tmp_path_factory.mktemp("creases")
    return {v: build_box(folder / f"box_{v}.usda", v) for v in VARIANTS}


@pytest.mark.parametrize("width", [16, 8, 4])
def test_no_crease_ray_leaks(width, stages, tmp_path):
    widths = available_widths()
    if width not in widths:
        pytest.skip(f"Dr.Jit cannot run {width} LLVM lanes here (available: {widths or 'none'})")
    jobs = [(str(stages[v]), str(tmp_path / f"{v}.npz")) for v in VARIANTS]
    # The worker imports the gipipe this test process imported.
    package_root = str(Path(gipipe.__file__).resolve().parents[1])
    env = dict(os.environ, DRJIT_CACHE_DIR=str(tmp_path / "drjit"),
               GIPIPE_CACHE=str(tmp_path / "cache"), PYTHONPATH=package_root)
    done = subprocess.run([sys.executable, "-c", _WORKER, str(ROOT / "tests"), str(width),
                           json.dumps(jobs)], capture_output=True, text=True, env=env,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    creases = crease_pixels()
    limit = sidak_z(len(creases) * len(VARIANTS))
    stderr = 0.5 / math.sqrt(SPP)
    failures = []
    for variant, (_, out) in zip(VARIANTS, jobs):
        aovs = np.load(out)
        emission = aovs["emission"].mean(axis=-1)
        dark = np.argwhere(emission != 1.0)
        if len(dark):
            failures.append(f"{variant}: {len(dark)} camera ray(s) saw no wall (emission "
                            f"{emission[tuple(dark[0])]:g} at pixel {tuple(dark[0])}; all: "
                            f"{dark.tolist()})")
        ao = aovs["ao"]
        off = [(p, float(ao[p])) for p in creases if abs(ao[p] - 0.5) > limit * stderr]
        if off:
            failures.append(f"{variant}: crease AO off 0.5 by more than {limit:.2f} standard "
                            f"errors ({stderr:.3f}) at {len(off)} of {len(creases)} pixels: "
                            + ", ".join(f"{p} {v:.3f}" for p, v in off))
    assert not failures, f"at {width} lanes:\n" + "\n".join(failures)


def sidak_z(count: int, alpha: float = FAMILY_ALPHA) -> float:
    """Two-sided z threshold with family-wise false-alarm rate ``alpha`` over ``count`` tests."""
    from scipy.stats import norm

    per_test = 1.0 - (1.0 - alpha) ** (1.0 / count)
    return float(norm.isf(per_test / 2.0))


def test_the_crease_pixels_are_on_creases(stages):
    """The pixels judged above are what the module doc says: the loaded camera's ray through
    each of their centres reaches |x| = 1 and |y| = 1 at the same depth (a crease of two side
    walls), farther than the AO radius from the back wall."""
    from gipipe.scene import load_stage

    origins, directions = load_stage(stages["welded"]).camera.primary_rays()
    pixels = crease_pixels()
    assert len(pixels) == 12
    for pixel in pixels:
        o, d = origins[pixel], directions[pixel]
        t_x, t_y = (1.0 - abs(o[0])) / abs(d[0]), (1.0 - abs(o[1])) / abs(d[1])
        assert abs(t_x - t_y) < 1e-12 * t_x, pixel
        assert o[2] + t_x * d[2] > -1.0 + AO_RADIUS, pixel
