"""No light leaks through a crease of the bake, bounce or direct: a dark prism lit only from
outside, baked at every Dr.Jit vector width this CPU runs.

The prism: a floor A (y = 0, facing +y), a wall B meeting it along the z axis at an interior
angle of WEDGE_DEGREES, and a lid C joining their far edges, all facing in, one unit across and
one long, its ends open. The only light is a sun shining straight up (+y) onto A's outside: no
straight line from outside reaches an inside face (the ends are parallel to the sunlight), so
the bounce light inside is exactly 0, and since every sample is >= 0, every texel of
irradiance_indirect must read exactly 0. A sample that leaks reads the sun.

How it leaks: a ray hitting B within h / tan(angle) of the crease (h: the robust offset,
`gipipe.backends.mitsuba.rays`) and leaving off B's plane only starts behind A, whose shadow ray
towards the sun then passes. The offset counts float ulps of the coordinates, and the bake works
in the camera-relative frame of `gipipe.backends.mitsuba.translate`, so the prism sits
CAMERA_DISTANCE of its sizes from the camera, where h is ~7e-3 of its size and the strip that
leaks ~4 % of B's width (from the offsets' constants). Rays from A's own texels cannot reach
that strip (they leave A about as high as it reaches: the old code leaked nothing into the
wedge without a lid, 1000 and 10000 sizes from the camera), but rays from the lid and second
bounces do. A right-angled crease leaks only where a hit rounds onto the other wall's side,
far too rarely to measure, so the wedge is acute. Leaving from the segment the ray arrived along
(``back``, as the reference does) keeps every spawned ray inside.

On the code before (bounce and shadow rays from a hit vertex offset off its own surface only)
this failed at 16, 8 and 4 lanes alike: 126, 127 and 126 of 9360 texels read light, 50 of the
lid's 845 at each, up to 2.5 % of the sun's irradiance (mean 1.05e-4).

The texels' own first rays: a texel point is no ray hit, and the atlas clamps the points of the
texels on a crease onto it, where the offset starts their rays behind the other wall. So
irradiance_direct is judged too (0 everywhere inside: the sun lies behind every inside face).
Before texel points were kept off crease edges and corners (`rays.inset_texel_points`), 260 of
the 9360 texels read the sun's direct light at 16, 8 and 4 lanes alike: the wall's crease row
(195 of its 4290) and 65 of the lid's 845 along its 85-degree crease with the floor, up to 0.985
of the sun's irradiance (B's cosine), mean 0.0211. AO is not judged: inside a 10-degree wedge
it has no closed form at the moved points. About 4 s per width (2-core machine, shared).
"""
from __future__ import annotations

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
from test_reference_creases import _build_module

ROOT = Path(__file__).resolve().parents[1]
WEDGE_DEGREES = 10.0
CAMERA_DISTANCE = 3000.0      # prism sizes from the camera, along (1, 1, 1)
SIZE, HALF_LENGTH = 1.0, 0.5
SUN = 1.0                     # irradiance of the sun (normalized DistantLight)
SETTINGS = dict(texels_per_unit=64.0, indirect_samples=64, light_samples=16, bounces=2,
                denoise="off")

pytest.importorskip("mitsuba")


def build_prism(path: Path) -> Path:
    """The prism of the module doc, its crease along z through CAMERA_DISTANCE * (1, 1, 1) /
    sqrt(3), the camera at the origin looking at it."""
    from pxr import UsdLux

    build = _build_module()
    stage = build.new_stage(path)
    grey = build.material(stage, "Grey", (0.8, 0.8, 0.8))
    theta = math.radians(WEDGE_DEGREES)
    centre = np.full(3, CAMERA_DISTANCE / math.sqrt(3.0))
    far = SIZE * np.array([math.cos(theta), math.sin(theta), 0.0])   # B's far edge
    s, z = SIZE, HALF_LENGTH
    faces = {"A": [(0, 0, z), (s, 0, z), (s, 0, -z), (0, 0, -z)],
             "B": [(0, 0, -z), far + (0, 0, -z), far + (0, 0, z), (0, 0, z)],
             "C": [(s, 0, -z), (s, 0, z), far + (0, 0, z), far + (0, 0, -z)]}
    for name, corners in faces.items():
        build.quad(stage, f"/World/Prism/{name}", [tuple(np.add(p, centre)) for p in corners],
                   grey)
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(SUN)
    sun.CreateNormalizeAttr(True)
    build.place(sun, (0, 0, 0), (90, 0, 0))          # emits along local -z: here +y
    cam = build.camera(stage, "/World/Camera", (0, 0, 0), tuple(centre + (0.5, 0.1, 0.0)),
                       clip=(0.01, 1e5))
    build.render_settings(stage, cam, (16, 16), ao_radius=0.1)
    stage.GetRootLayer().Save()
    return path


# Runs in a fresh process at one vector width: bakes the stage, writes the baked texels.
_WORKER = """
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
import drjit_width
drjit_width.set_width(int(sys.argv[2]))
from gipipe.backends.mitsuba.bake import BakeSettings, bake_lightmaps
from gipipe.scene import load_stage
stage, out, settings = sys.argv[3], sys.argv[4], json.loads(sys.argv[5])
channels = ["irradiance_direct", "irradiance_indirect"]
lightmaps = bake_lightmaps(load_stage(stage), BakeSettings(**settings), channels)
filled = lightmaps.atlas.filled
np.savez(out, normal=lightmaps.atlas.texel_face_normal[filled],
         **{name: lightmaps.channels[name].values[filled] for name in channels})
"""


@pytest.fixture(scope="module")
def prism(tmp_path_factory):
    return build_prism(tmp_path_factory.mktemp("bake_creases") / "prism.usda")


@pytest.fixture(scope="module", params=[16, 8, 4])
def baked(request, prism, tmp_path_factory):
    """The prism's texels baked at one Dr.Jit vector width: (width, {channel or "normal":
    (n, 3) array over the filled texels})."""
    width = request.param
    widths = available_widths()
    if width not in widths:
        pytest.skip(f"Dr.Jit cannot run {width} LLVM lanes here (available: {widths or 'none'})")
    tmp_path = tmp_path_factory.mktemp(f"bake_creases_{width}")
    out = tmp_path / "texels.npz"
    package_root = str(Path(gipipe.__file__).resolve().parents[1])
    env = dict(os.environ, DRJIT_CACHE_DIR=str(tmp_path / "drjit"),
               GIPIPE_CACHE=str(tmp_path / "cache"), PYTHONPATH=package_root)
    done = subprocess.run([sys.executable, "-c", _WORKER, str(ROOT / "tests"), str(width),
                           str(prism), str(out), json.dumps(SETTINGS)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    with np.load(out) as texels:
        return width, dict(texels)


def _leaks(baked, channel: str, what: str) -> None:
    """Every inside texel of ``channel`` reads exactly 0; else a message with the counts."""
    width, texels = baked
    value = texels[channel].max(axis=-1)
    assert len(value) > 5000 and np.isfinite(value).all()
    lit = value > 0
    normal = texels["normal"]
    wall = normal[:, 1] < -0.5                     # B faces down towards A (-y)
    lid = normal[:, 0] < -0.5                      # C faces back towards the crease (-x)
    assert not lit.any(), (
        f"at {width} lanes, {int(lit.sum())} of {len(lit)} texels inside the dark prism read "
        f"{what} ({int((lit & wall).sum())} of the wall's {int(wall.sum())}, "
        f"{int((lit & lid).sum())} of the lid's {int(lid.sum())}), up to "
        f"{value.max() / SUN:.3g} of the sun's irradiance (mean {value.mean() / SUN:.3g})")


def test_no_bounce_light_leaks_through_a_crease(baked):
    _leaks(baked, "irradiance_indirect", "bounce light")


def test_no_direct_light_leaks_through_a_crease(baked):
    _leaks(baked, "irradiance_direct", "direct light")


def test_crease_insets_of_the_prism(prism):
    """`atlas.crease_insets` finds the prism's three creases across its prims: cot(a / 2) of
    the 10-degree crease on one edge of A and one of B, of the 85-degree ones on A's, B's and
    both of C's, 0 on the open ends and the quads' diagonals."""
    from gipipe.backends.mitsuba.atlas import crease_insets
    from gipipe.scene import load_stage

    edge, corner = crease_insets(load_stage(str(prism)).triangles().positions)
    lid_degrees = 90.0 - WEDGE_DEGREES / 2.0                   # the lid is isosceles
    expected = sorted([1.0 / math.tan(math.radians(lid_degrees) / 2.0)] * 4
                      + [1.0 / math.tan(math.radians(WEDGE_DEGREES) / 2.0)] * 2)
    assert edge.shape == (6, 3)
    # The stage stores float32 points ~1700 units from the origin: they round by ~6e-5 of the
    # prism's size, which moves these factors by up to 4e-4 of themselves.
    np.testing.assert_allclose(sorted(edge[edge > 0]), expected, rtol=1e-3)
    assert (corner >= 0).all() and np.isfinite(corner).all()


def test_texel_points_beyond_the_inset_stay():
    """`rays.inset_texel_points` leaves a point already off the crease by the inset bit for bit
    and moves the rest onto the triangle, that far off it (analytic: distance to a line)."""
    from gipipe.backends.mitsuba.rays import inset_texel_points

    rng = np.random.default_rng(3)
    n = 4000
    v0, v1, v2 = (np.tile(np.asarray(c, float), (n, 1)) for c in
                  ([0.0, 0.0, 5.0], [3.0, 0.0, 5.0], [0.5, 2.0, 5.0]))
    b = rng.dirichlet([0.3, 0.3, 0.3], n)
    p = b[:, :1] * v0 + b[:, 1:2] * v1 + b[:, 2:] * v2
    reach = np.full(n, 0.01)
    edge_factor = np.zeros((n, 3))
    edge_factor[:, 2] = 8.0                      # the edge v0-v1 (y = 0) is a crease
    out, moved = inset_texel_points(p, v0, v1, v2, reach, edge_factor, np.zeros((n, 3)))
    inside = p[:, 1] >= 0.08
    assert np.array_equal(moved, ~inside) and 0 < moved.sum() < n
    assert np.array_equal(out[inside], p[inside])
    np.testing.assert_allclose(out[moved, 1], 0.08, rtol=1e-9)   # y: the distance to v0-v1
    np.testing.assert_allclose(out[:, 2], 5.0, rtol=0, atol=1e-12)
