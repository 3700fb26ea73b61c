"""The flicker metric (`gipipe.scoring.temporal`) on real rendered frames.

Known answers:
- reprojection: with a static camera it is the identity on every surface pixel; along the
  hallway_walk camera path it maps frame t's world positions onto frame t+1's;
- a static shot (nothing animated: the frames are the same scene) gives flicker 0, exactly, for
  every deterministic backend: its frames and the reference's (same seed) are identical;
- white noise of standard deviation sigma added to every frame of a real render reads sigma
  (a statistical test over independent noise draws, and a control that it rejects 1.1 sigma);
- Monte Carlo renders reseeded every frame flicker at the noise floor of their variance layers
  (the floor formula in the module doc, on real Monte Carlo noise).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (before anything that may import drjit)
from conftest import registered_backends
from gipipe.errors import BackendUnavailable
from gipipe.scene import load_stage

pytest.importorskip("moderngl")

from gipipe.render import render_scene  # noqa: E402
from gipipe.scoring.temporal import Flicker, frame_geometry, reproject, shot_flicker  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
WALK = ROOT / "stages" / "hallway_walk.usda"
CORNELL = ROOT / "stages" / "cornell_box.usda"
REFERENCE_SPP = 16


@pytest.fixture(scope="module")
def gl():
    from gipipe.backends.gl.context import get_context

    try:
        get_context()
    except BackendUnavailable as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def walk(gl):
    """Frames 0-3 of hallway_walk: scenes, geometry, reprojections, GTAO and reference AO."""
    scenes = [load_stage(WALK, time=t) for t in range(4)]
    geometry = [frame_geometry(s) for s in scenes]
    reprojections = [reproject(a, b) for a, b in zip(geometry, geometry[1:])]
    gtao = [render_scene(s, "gtao").aovs["ao"].data for s in scenes]
    reference = [render_scene(s, "reference", spp=REFERENCE_SPP, cache_dir="off").aovs["ao"]
                 for s in scenes]
    return scenes, geometry, reprojections, gtao, reference


def _world_positions(scene) -> np.ndarray:
    from gipipe.backends.gl.gbuffer import render_gbuffer

    gbuffer = render_gbuffer(scene)
    try:
        view = gbuffer.read("position")[..., :3].astype(np.float64)
    finally:
        gbuffer.release()
    frame = scene.camera.frame
    return view @ frame[:3, :3].T + frame[:3, 3]


def test_static_camera_reprojects_every_surface_pixel_onto_itself(walk):
    scenes, geometry, *_ = walk
    identity = reproject(geometry[0], geometry[0])
    assert np.array_equal(identity.valid, geometry[0].surfaces)
    image = np.random.default_rng(0).random(geometry[0].depth.shape)
    # float64 round trip of a pixel centre: weights 1 and 0 up to ~1e-14
    assert np.abs(identity.warp(image) - image)[identity.valid].max() < 1e-12


def test_camera_path_reprojection_maps_world_positions(walk):
    scenes, geometry, reprojections, *_ = walk
    for t, reprojection in enumerate(reprojections):
        before, after = _world_positions(scenes[t]), _world_positions(scenes[t + 1])
        valid = reprojection.valid
        # Most surface pixels survive a 0.1-unit step (measured 86-87 %; the pillar and the
        # frame's border disocclude the rest).
        assert valid.sum() > 0.75 * geometry[t + 1].surfaces.sum()
        error = np.linalg.norm(reprojection.warp(before) - after, axis=-1)[valid]
        depth = geometry[t + 1].depth[valid]
        # Bilinear reading of positions on planes: measured median 3e-4 of the depth; the
        # grazing ceiling at the far end (a pixel spans ~0.8 units there) has the largest.
        assert np.median(error / depth) < 2e-3
        # A wrong camera (frame t+1's own) misplaces them by the step: the test can fail.
        wrong = reproject(geometry[t + 1], geometry[t + 1])
        both = wrong.valid & valid
        assert np.median(np.linalg.norm(wrong.warp(before) - after, axis=-1)[both]) > 0.05


@pytest.mark.parametrize("backend", registered_backends(lambda b: not b.monte_carlo))
def test_static_shot_gives_zero_flicker_for_deterministic_backends(gl, backend):
    """Three frames of the (unanimated) Cornell box: every AOV's flicker is exactly 0."""
    scenes = [load_stage(CORNELL, time=t, resolution=(24, 24)) for t in range(3)]
    geometry = [frame_geometry(s) for s in scenes]
    reprojections = [reproject(a, b) for a, b in zip(geometry, geometry[1:])]
    tests = [render_scene(s, backend) for s in scenes]
    references = [render_scene(s, "reference", spp=4, cache_dir="off") for s in scenes]
    aovs = sorted(set(tests[0].aovs) & set(references[0].aovs))
    assert aovs, f"{backend} shares no AOV with the reference on the Cornell box"
    for aov in aovs:
        total, pairs = shot_flicker([r.aovs[aov].data for r in tests],
                                    [r.aovs[aov].data for r in references], reprojections,
                                    [g.surfaces for g in geometry[1:]],
                                    [r.aovs[aov].variance for r in references])
        assert total.pixels > 0.9 * 2 * geometry[0].surfaces.sum()
        assert total.value == 0.0, f"{backend}/{aov}: flicker {total.value}"
        # The reference is noisy (a floor, for AOVs with variance) but repeats its noise.
        assert total.floor is not None and total.floor >= 0


def _has_temporal_noise(backend) -> bool:
    return "temporal_noise" in {f.name for f in dataclasses.fields(backend.Settings)}


@pytest.mark.parametrize("backend", registered_backends(_has_temporal_noise))
def test_temporal_noise_flickers_on_a_still_shot(gl, backend):
    """A backend's per-frame noise rotation (``temporal_noise``): off, a still shot's frames are
    bit-identical (flicker 0, above); on, they differ and the flicker measures it."""
    from gipipe.backends.registry import get_backend

    scenes = [load_stage(CORNELL, time=t, resolution=(32, 32)) for t in range(3)]
    geometry = [frame_geometry(s) for s in scenes]
    reprojections = [reproject(a, b) for a, b in zip(geometry, geometry[1:])]
    reference = render_scene(scenes[0], "reference", spp=4, cache_dir="off").aovs["ao"].data
    flicker = {}
    for rotate in (False, True):
        settings = get_backend(backend).settings_for("default", scenes[0], temporal_noise=rotate)
        frames = [get_backend(backend).render(s, settings, s.effects.restricted({"ao"}))
                  .aovs["ao"].data for s in scenes]
        flicker[rotate] = shot_flicker(frames, [reference] * 3, reprojections,
                                       [g.surfaces for g in geometry[1:]])[0].value
    assert flicker[False] == 0.0
    # A new rotation per frame moves a blurred / denoised AO pixel by about 0.01 (measured
    # flicker: gtao 0.027, ssao 0.0088 at 32x32).
    assert 0.003 < flicker[True] < 0.2, flicker


@pytest.mark.parametrize("backend", registered_backends(
    lambda b: "temporal_frames" in {f.name for f in dataclasses.fields(b.Settings)}))
def test_temporal_accumulation_averages_the_rotation_away(gl, backend):
    """Averaging K reprojected frames of rotated noise (a box filter): on a still shot two
    consecutive results share K - 1 frames, so their change is (n_t - n_{t-K}) / K: the
    flicker falls by K against the rotation alone (K = 8: measured 0.0269 -> 0.0028, 9.7x;
    it must fall by over 4)."""
    from gipipe.backends.registry import get_backend

    found = get_backend(backend)
    scenes = [load_stage(CORNELL, time=t, resolution=(32, 32)) for t in range(8, 11)]
    geometry = [frame_geometry(s) for s in scenes]
    reprojections = [reproject(a, b) for a, b in zip(geometry, geometry[1:])]
    reference = render_scene(scenes[0], "reference", spp=4, cache_dir="off").aovs["ao"].data
    flicker = {}
    for frames in (1, 8):
        settings = found.settings_for("default", scenes[0], temporal_noise=True,
                                      temporal_frames=frames)
        images = [found.render(s, settings, s.effects.restricted({"ao"})).aovs["ao"].data
                  for s in scenes]
        flicker[frames] = shot_flicker(images, [reference] * 3, reprojections,
                                       [g.surfaces for g in geometry[1:]])[0].value
    assert 0 < flicker[8] < flicker[1] / 4, flicker


def test_temporal_accumulation_reprojects_along_a_camera_path(walk):
    """Along hallway_walk most history frames reproject onto each surface pixel (the rest are
    disoccluded by the pillar or enter at the border), and the accumulated AO stays close to
    the single frame's (no smear: the same surfaces are averaged)."""
    from gipipe.backends.registry import get_backend

    scenes, geometry, *_ = walk
    gtao = get_backend("gtao")
    single = gtao.settings_for("high-temporal", scenes[3])
    result = gtao.render(scenes[3], single.replace(temporal_frames=4), scenes[3].effects)
    kept = float(next(line for line in result.log if "temporal accumulation" in line)
                 .split(", ")[1].split(" of ")[0])
    assert 2.0 < kept <= 3.0    # of 3 history frames (measured 2.6)
    alone = gtao.render(scenes[3], single, scenes[3].effects).aovs["ao"].data
    surfaces = geometry[3].surfaces
    assert np.abs(result.aovs["ao"].data - alone)[surfaces].mean() < 0.03   # measured 0.0063
    assert "temporal" in result.timings_ms


def test_added_white_noise_reads_its_sigma(walk):
    """Per-frame white noise of sigma on real GTAO frames along the camera path: the flicker
    grows by sigma in quadrature. Judged over independent draws within 4 standard errors."""
    scenes, geometry, reprojections, gtao, reference = walk
    masks = [g.surfaces for g in geometry[1:]]
    references = [r.data for r in reference]
    base = shot_flicker(gtao, references, reprojections, masks)[0].value
    sigma, draws = 0.05, 24
    rng = np.random.default_rng(1)
    estimates = []
    for _ in range(draws):
        noisy = [a + rng.normal(0.0, sigma, a.shape) for a in gtao]
        value = shot_flicker(noisy, references, reprojections, masks)[0].value
        estimates.append(np.sqrt(max(value ** 2 - base ** 2, 0.0)))
    mean = float(np.mean(estimates))
    stderr = float(np.std(estimates, ddof=1) / np.sqrt(draws))
    assert abs(mean - sigma) < 4 * stderr + 1e-12, (mean, stderr)
    assert abs(mean - 1.1 * sigma) > 4 * stderr   # the test can tell 10 % apart


def test_reseeded_monte_carlo_frames_flicker_at_their_noise_floor(walk):
    """Two reference renders reseeded every frame (independent noise everywhere), one scored
    against the other: the flicker is their per-frame noise, which the floor formula predicts
    from their variance layers (the two floors add in quadrature)."""
    scenes, geometry, reprojections, *_ = walk
    masks = [g.surfaces for g in geometry[1:]]
    renders = {first: [render_scene(s, "reference", spp=REFERENCE_SPP, cache_dir="off",
                                    seed=first + t).aovs["ao"] for t, s in enumerate(scenes)]
               for first in (100, 200)}
    test, reference = renders[100], renders[200]
    total, _ = shot_flicker([r.data for r in test], [r.data for r in reference],
                            reprojections, masks, [r.variance for r in test])
    own, _ = shot_flicker([r.data for r in reference], [r.data for r in reference],
                          reprojections, masks, [r.variance for r in reference])
    assert own.value == 0.0
    predicted = np.hypot(total.floor, own.floor)
    # 16-spp variance estimates summed over ~4400 pixel pairs: measured ratio 1.00-1.02 (seeds
    # 100/200 and 300/400). With one fixed reference seed for every frame (what gipipe score
    # does) the reference's noise is correlated along the path and the ratio falls to 0.88-0.90:
    # the floor is then an upper bound (docs/scoring.md).
    assert 0.9 < total.value / predicted < 1.1, (total.value, predicted)


def test_pairs_add_up_to_the_shot():
    a = Flicker(1.0, 2.0, 0.5, 3)
    b = Flicker(3.0, 2.0, None, 4)
    assert (a + b).value == pytest.approx(1.0) and (a + b).floor is None
    assert Flicker().value is None
