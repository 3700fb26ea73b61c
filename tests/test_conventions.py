"""The AOV contract's three shared conventions (gipipe/backends/base.py), in every backend.

1. Background: where the camera ray hits nothing, ao = 1, direct = indirect = 0 and
   emission = beauty = the dome's radiance.
2. Light shapes: sphere / rect / disk lights are seen by the camera (their radiance in
   ``emission``), black as receivers, one-sided for rect / disk, and occlude shadows and AO.
3. Back faces of single-sided meshes reflect and emit nothing (direct = indirect = emission =
   0) but occlude; their AO is taken about the normal turned towards the viewer.

Each stage is built in code (48 x 48 pixels, the camera of conftest.py: z = 10 looking down -Z,
a 0.36 tangent half field of view), rendered once per backend with few samples; tolerances are
stated per check and sized to each backend's noise (the reference and bake are Monte Carlo).
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

import gipipe  # noqa: F401  (before mitsuba)
from gipipe.backends.registry import get_backend
from gipipe.scene.effects import EffectPlan
from gipipe.errors import BackendUnavailable
from gipipe.scene import load_stage

from conftest import registered_backends, stage_text

SIZE = 48
TAN_HALF = 0.36            # conftest's camera: 36 mm aperture, 50 mm focal length
CAMERA_Z = 10.0
BACKENDS = registered_backends()
RADIANCE_BACKENDS = registered_backends(lambda b: "direct" in b.effects)
AO_BACKENDS = registered_backends(lambda b: "ao" in b.effects)


def fast_settings(backend: str, scene=None):
    """The cheap settings each backend declares for these tests (`Backend.contract_profile`)."""
    impl = get_backend(backend)
    return impl.contract_profile.settings(impl, scene)


def ao_drop(backend: str) -> float:
    """How much occlusion a nearby occluder must at least show (`ContractProfile.ao_drop`)."""
    return get_backend(backend).contract_profile.ao_drop


PLAN = EffectPlan(frozenset({"ao", "direct", "indirect", "emission"}), "authored")


def quad(name: str, half: float, *, z: float = 0.0, rotate: str = "(0, 0, 0)",
         translate: str | None = None, double_sided: bool = False) -> str:
    """A square of side 2 half in its local z = 0 plane, normal +Z (counter-clockwise)."""
    h = half
    return f"""
def Mesh "{name}"
{{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-{h}, -{h}, 0), ({h}, -{h}, 0), ({h}, {h}, 0), (-{h}, {h}, 0)]
    uniform bool doubleSided = {int(double_sided)}
    color3f[] primvars:displayColor = [(0.5, 0.5, 0.5)]
    float3 xformOp:rotateXYZ = {rotate}
    double3 xformOp:translate = {translate or f"(0, 0, {z})"}
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
}}
"""


SETTINGS = """
def RenderSettings "Settings"
{
    custom uniform float gipipe:ao:radius = 2
    uniform int2 resolution = (48, 48)
}
"""

STAGES = {
    # A small panel under a dome (and a sun): most of the frame is sky.
    "background": quad("Panel", 1.0) + """
def DomeLight "Sky"
{
    color3f inputs:color = (1, 0.8, 0.6)
    float inputs:intensity = 0.5
}
def DistantLight "Sun"
{
    float inputs:intensity = 2
    float inputs:angle = 0
}
""" + SETTINGS,
    # A wall behind a sphere light (radius 0.6, 1 in front of it), a rect light seen from
    # behind (emitting towards the wall) and one facing the camera; a sun travelling
    # (1, 0, -1)/sqrt 2 casts the sphere's shadow onto the wall at (-0.5, 0, 0).
    "light_shapes": quad("Wall", 6.0, double_sided=True) + """
def SphereLight "Bulb"
{
    float inputs:intensity = 0.5
    float inputs:radius = 0.6
    double3 xformOp:translate = (-1.5, 0, 1)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def RectLight "Away"
{
    float inputs:intensity = 0.2
    float inputs:width = 1.2
    float inputs:height = 0.8
    double3 xformOp:translate = (1.5, 1.2, 2)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def RectLight "Towards"
{
    float inputs:intensity = 3
    float inputs:width = 1.2
    float inputs:height = 0.8
    float3 xformOp:rotateXYZ = (0, 180, 0)
    double3 xformOp:translate = (1.5, -1.2, 2)
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
}
def DistantLight "Sun"
{
    float inputs:intensity = 5
    float inputs:angle = 0
    float3 xformOp:rotateXYZ = (0, -45, 0)
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}
""" + SETTINGS,
    # A single-sided panel turned away from the camera (its front, +Z locally, faces -Z), lit
    # on its hidden front by a sun travelling +Z and on both sides by a dome; a double-sided
    # plate floats 0.6 in front of its visible side, so the AO about the viewer-facing normal
    # drops beside the plate (about the panel's own normal, -Z, nothing occludes).
    "back_face": quad("Panel", 2.0, rotate="(0, 180, 0)") + quad(
        "Plate", 0.5, translate="(1, 0, 0.6)", double_sided=True) + """
def DistantLight "Sun"
{
    float inputs:intensity = 3
    float inputs:angle = 0
    float3 xformOp:rotateXYZ = (0, 180, 0)
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}
def DomeLight "Sky"
{
    float inputs:intensity = 0.3
}
""" + SETTINGS,
}


@functools.lru_cache(maxsize=None)
def scene(name: str, tmp_root: str):
    from pathlib import Path

    path = Path(tmp_root) / f"{name}.usda"
    path.write_text(stage_text(STAGES[name]))
    return load_stage(path)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("conventions"))


@functools.lru_cache(maxsize=None)
def render(name: str, backend: str, tmp_root: str) -> dict[str, np.ndarray]:
    impl = get_backend(backend)
    try:
        impl.check_available()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))
    sc = scene(name, tmp_root)
    result = impl.render(sc, fast_settings(backend, sc), PLAN.restricted(impl.effects))
    return {k: v.data for k, v in result.aovs.items()}


def pixel(x: float, y: float, z: float) -> tuple[int, int]:
    """(row, column) of the pixel that sees world point (x, y, z)."""
    scale = (CAMERA_Z - z) * TAN_HALF
    col = int((x / scale + 1) * SIZE / 2)
    row = int((1 - y / scale) * SIZE / 2)
    return row, col


def light(scene_, path_end: str):
    return next(l for l in scene_.lights if l.path.endswith(path_end))


# --------------------------------------------------------------------------------------------
# 1. Background
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_background_is_the_dome(backend, root):
    aovs = render("background", backend, root)
    dome = np.array([1.0, 0.8, 0.6]) * 0.5
    # Pixels whose whole footprint misses the panel (|x|, |y| <= 1 at z = 0), one pixel clear.
    centres = ((np.arange(SIZE) + 0.5) / SIZE * 2 - 1) * CAMERA_Z * TAN_HALF
    margin = 2 * CAMERA_Z * TAN_HALF / SIZE
    sky = np.maximum(np.abs(centres)[None, :], np.abs(centres)[:, None]) > 1.0 + margin
    assert sky.sum() > SIZE * SIZE // 2
    if "ao" in aovs:
        np.testing.assert_allclose(aovs["ao"][sky], 1.0, atol=1e-6)
    for name in ("direct", "indirect"):
        if name in aovs:
            np.testing.assert_allclose(aovs[name][sky], 0.0, atol=1e-6, err_msg=name)
    for name in ("emission", "beauty"):
        if name in aovs:
            np.testing.assert_allclose(aovs[name][sky], np.broadcast_to(dome, (sky.sum(), 3)),
                                       rtol=1e-5, err_msg=name)
    if "beauty" in aovs:   # and the panel itself is lit, not sky
        assert aovs["beauty"][SIZE // 2, SIZE // 2].mean() > 0.1


# --------------------------------------------------------------------------------------------
# 2. Light shapes
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", RADIANCE_BACKENDS)
def test_light_shapes_are_seen_black_and_one_sided(backend, root):
    sc = scene("light_shapes", root)
    aovs = render("light_shapes", backend, root)
    bulb = pixel(-1.5, 0.0, 1.0)
    towards = pixel(1.5, -1.2, 2.0)
    away = pixel(1.5, 1.2, 2.0)
    wall = pixel(2.8, 0.3, 0.0)          # lit wall beside the back-facing rect
    for at, radiance in ((bulb, light(sc, "Bulb").radiance),
                         (towards, light(sc, "Towards").radiance)):
        np.testing.assert_allclose(aovs["emission"][at], radiance, rtol=1e-3)
        assert np.all(aovs["direct"][at] < 1e-3 * radiance)      # black as a receiver
    # The rect seen from behind: no emission, no reflected light, and it hides the lit wall.
    assert np.all(aovs["emission"][away] < 1e-6)
    assert np.all(aovs["direct"][away] < 1e-6)
    assert aovs["direct"][wall].mean() > 0.2


@pytest.mark.parametrize("backend", RADIANCE_BACKENDS)
def test_light_shapes_cast_shadows(backend, root):
    aovs = render("light_shapes", backend, root)
    def block(x, y):   # 3 x 3 pixels: the reference's direct light is sampled (noisy)
        r, c = pixel(x, y, 0.0)
        return float(aovs["direct"][r - 1:r + 2, c - 1:c + 2].mean())

    shadow, lit = block(-0.5, 0.0), block(-0.5, 2.0)
    # The sun alone gives 0.5 / pi * 5 cos 45 = 0.56 on the wall; the rects add < 0.1.
    assert lit > 0.4
    assert shadow < 0.3 * lit


@pytest.mark.parametrize("backend", AO_BACKENDS)
def test_light_shapes_occlude_ao(backend, root):
    aovs = render("light_shapes", backend, root)
    # The wall just below the bulb's silhouette (the bulb is 1 in front of it, AO radius 2),
    # against wall far from every shape.
    near = aovs["ao"][pixel(-1.5, -0.75, 0.0)]
    far = aovs["ao"][pixel(-2.4, 2.4, 0.0)]
    assert far > 0.9
    assert near < far - ao_drop(backend), (near, far)   # ~0.2 occluded (ray-traced)


# --------------------------------------------------------------------------------------------
# 3. Back faces of single-sided meshes
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", RADIANCE_BACKENDS)
def test_single_sided_back_face_reflects_nothing(backend, root):
    aovs = render("back_face", backend, root)
    panel = pixel(-1.0, 0.5, 0.0)
    for name in ("direct", "indirect", "emission", "beauty"):
        if name in aovs:
            assert np.all(aovs[name][panel] < 1e-6), (name, aovs[name][panel])
    # The double-sided plate in front of it is lit (by the dome): the scene is not just dark.
    assert aovs["beauty"][pixel(1.0, 0.0, 0.6)].mean() > 0.05


@pytest.mark.parametrize("backend", AO_BACKENDS)
def test_single_sided_back_face_ao_is_about_the_viewer_side(backend, root):
    aovs = render("back_face", backend, root)
    # Just left of the plate's silhouette the plate hides ~25 % of the cosine-weighted hemisphere
    # about the viewer-facing normal (+Z); about the panel's own normal (-Z) nothing occludes.
    # Screen-space AO about the reversed normal would put every sample behind the panel's own
    # depth (AO ~ 0 everywhere), so ``open_ > 0.9`` holds only about the viewer-facing one.
    beside = aovs["ao"][pixel(0.35, 0.0, 0.0)]
    open_ = aovs["ao"][pixel(-1.6, 1.2, 0.0)]
    assert open_ > 0.9
    assert beside < open_ - ao_drop(backend), (beside, open_)


@pytest.mark.parametrize("backend", BACKENDS)
def test_each_backend_declares_a_profile_its_settings_accept(backend):
    """The profile these tests render with is the backend's own declaration: a preset it has,
    overrides its settings accept (an unknown one is an error), a drop below one."""
    impl = get_backend(backend)
    profile = impl.contract_profile
    assert profile.preset in impl.presets
    assert isinstance(fast_settings(backend), impl.Settings)
    assert 0 < profile.ao_drop < 1
