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


# --------------------------------------------------------------------------------------------
# Any crease angle: rays from a camera hit on the crease of a wedge start on its free side
# --------------------------------------------------------------------------------------------

WEDGE_DEGREES = (10, 20, 45, 90, 135, 160)
WEDGE_RAYS = 4096


def _rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    a, b, c, d = q / np.linalg.norm(q)
    return np.array([[a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                     [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
                     [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]])


def _wedge_wrong_rays(degrees: float, size: float, seed: int, back: bool) -> tuple[int, int]:
    """(wrong, judged) AO-style rays from camera hits on a wedge's crease, in Mitsuba space.

    Two size x size quads meet along a crease at ``degrees`` (interior angle), randomly rotated,
    the camera at the origin 0.3 .. 5 units inside along the bisector; each camera ray aims at a
    random crease point, and from its hit one ray of length 1 leaves uniformly over the
    hemisphere (`rays.spawn_ray`, with or without ``back``). Exact answer: a direction inside
    the wedge is free for that length (the quads reach far past it), any other is blocked at
    once. Directions within 1e-3 of either plane are not judged."""
    import drjit as dr
    import mitsuba as mi

    from gipipe.backends.mitsuba.rays import hit_error, spawn_ray

    rng = np.random.default_rng(seed)
    theta = math.radians(degrees)
    rotation = _rotation(rng)
    bisector = np.array([math.cos(theta / 2), math.sin(theta / 2), 0.0])
    viewer = rng.uniform(0.3, 5.0) * bisector + [0.0, 0.0, rng.uniform(-2.0, 2.0)]
    crease = -(rotation @ viewer)            # the crease's local origin; the camera at 0
    half = size / 2
    floor = [(0, 0, -half), (size, 0, -half), (size, 0, half), (0, 0, half)]
    wall_dir = size * np.array([math.cos(theta), math.sin(theta), 0.0])
    wall = [(0, 0, -half), (0, 0, half), wall_dir + [0, 0, half], wall_dir - [0, 0, half]]
    vertices = (np.asarray(floor + wall, np.float64) @ rotation.T + crease).astype(np.float32)
    mesh = mi.Mesh("wedge", 8, 4)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(vertices.ravel())
    params["faces"] = mi.UInt32([0, 1, 2, 0, 2, 3, 4, 5, 6, 4, 6, 7])
    params.update()
    scene = mi.load_dict({"type": "scene", "wedge": mesh,
                          "embree_use_robust_intersections": True})
    inward = [rotation @ [0.0, 1.0, 0.0], rotation @ [math.sin(theta), -math.cos(theta), 0.0]]

    along = rng.uniform(-3.0, 3.0, WEDGE_RAYS)
    target = np.outer(along, rotation @ [0.0, 0.0, 1.0]) + crease
    d0 = (target / np.linalg.norm(target, axis=1, keepdims=True)).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(0.0, 0.0, 0.0), mi.Vector3f(*(mi.Float(d0[:, k]) for k in range(3))))
    si = scene.ray_intersect(ray)
    hit = si.is_valid()
    ng = dr.select(dr.dot(si.n, -ray.d) < 0, -si.n, si.n)
    u = mi.Point2f(*(mi.Float(rng.random(WEDGE_RAYS).astype(np.float32)) for _ in range(2)))
    d = mi.Frame3f(ng).to_world(mi.warp.square_to_uniform_hemisphere(u))
    secondary = spawn_ray(si.p, ng, d, 1.0, hit_error(si, hit), -ray.d * si.t if back else None)
    blocked = np.asarray(scene.ray_test(secondary, hit))
    dirs = np.stack([np.asarray(d[k], np.float64) for k in range(3)], axis=1)
    cosines = np.stack([dirs @ n for n in inward], axis=1)
    free = (cosines > 0).all(axis=1)
    judged = np.asarray(hit) & (np.abs(cosines) > 1e-3).all(axis=1)
    assert np.asarray(hit).all(), "a camera ray missed the wedge"
    return int((judged & (blocked == free)).sum()), int(judged.sum())


@pytest.mark.parametrize("size", [40.0, 400.0])
def test_rays_from_any_crease_start_on_its_free_side(size):
    """No AO ray from a crease hit lands on the wrong side of either wall, from 10 to 160
    degrees, on quads 40 and 400 AO radii across (`rays.offset_ray_origin` with ``back``).
    Without ``back`` (the offsets along the hit surface's normal only) every ray from a 10, 20
    or 45 degree crease is wrong, and 11 .. 25 % at 90: checked here too, so the wedge reads."""
    import gipipe.backends.mitsuba.translate as translate

    translate.set_variant()
    wrong = {}
    for degrees in WEDGE_DEGREES:
        counts = [_wedge_wrong_rays(degrees, size, seed, back=True) for seed in (1, 2)]
        wrong[degrees] = (sum(w for w, _ in counts), sum(n for _, n in counts))
    assert all(w == 0 for w, _ in wrong.values()), wrong
    plain = [_wedge_wrong_rays(degrees, size, 1, back=False) for degrees in (20, 90)]
    assert plain[0][0] > 0.9 * plain[0][1] and plain[1][0] > 0.05 * plain[1][1], plain
