"""Per-pixel sample counts in the reference (`ReferenceBackend.render_samples`).

A sample's random numbers depend on the seed, its pixel and its index only, so a whole frame
rendered in one call and the same samples in two uneven batches (each pixel's indices continued)
sum the same values; a pixel's sums do not depend on which other pixels are traced with it, nor
on the vector width; and the estimate has the moments of a whole-frame render at the same spp
(judged by a z-test against it, not equality: it draws other random numbers).

As a script (for the width test): ``python tests/test_reference_pixel_counts.py WIDTH OUT.npz``
renders the fixed batch of `_width_batch` at that Dr.Jit width.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "stages" / "cornell_box.usda"     # AO, direct, indirect: both integrators
RESOLUTION = (8, 8)
SPP = 64


def _setup():
    import gipipe  # noqa: F401
    from gipipe.backends.registry import available_backends, get_backend
    from gipipe.scene import load_stage

    if "reference" not in available_backends():
        pytest.skip("the Mitsuba reference backend is not available")
    backend = get_backend("reference")
    scene = load_stage(STAGE, resolution=RESOLUTION)
    settings = backend.settings_for("default", scene, spp=SPP, seed=3, cache_dir="off",
                                    pixel_sampling="centre", bounces=2)
    return backend, scene, settings


def _full(value: int) -> dict:
    w, h = RESOLUTION
    return {k: np.full((h, w), value, np.int64) for k in ("ao", "path")}


@pytest.fixture(scope="module")
def whole():
    backend, scene, settings = _setup()
    return backend, scene, settings, backend.render_samples(scene, settings, _full(SPP))


def test_two_uneven_batches_sum_the_samples_of_one_whole_frame(whole):
    backend, scene, settings, frame = whole
    rng = np.random.default_rng(1)
    w, h = RESOLUTION
    first = {k: rng.integers(0, SPP + 1, (h, w)) for k in ("ao", "path")}
    rest = {k: SPP - v for k, v in first.items()}
    one = backend.render_samples(scene, settings, first)
    # the second batch continues each pixel's sample indices, in small passes
    two = backend.render_samples(scene, settings.replace(max_wavefront=777), rest, first)
    both = one.merged(two)
    assert set(both.sums) == set(frame.sums) == {"ao", "emission", "direct", "indirect",
                                                 "beauty"}
    for name in frame.sums:
        mean, var = frame.estimate(name)
        got_mean, got_var = both.estimate(name)
        # float32 sums per pass, float64 across passes: the same samples to float32 rounding
        scale = float(np.abs(mean).max()) or 1.0
        np.testing.assert_allclose(got_mean, mean, rtol=1e-5, atol=1e-6 * scale, err_msg=name)
        np.testing.assert_allclose(got_var, var, rtol=1e-3, atol=1e-9 * scale ** 2,
                                   err_msg=name)
    # not vacuous: another seed draws other samples
    other = backend.render_samples(scene, settings.replace(seed=4), _full(SPP))
    assert not np.allclose(other.estimate("beauty")[0], frame.estimate("beauty")[0], rtol=1e-3)


def test_a_pixel_does_not_depend_on_the_other_pixels_of_its_batch(whole):
    backend, scene, settings, frame = whole
    w, h = RESOLUTION
    mask = np.zeros((h, w), bool)
    mask[2:5, 3:7] = True
    mask[7, 0] = True
    alone = backend.render_samples(scene, settings, {k: np.where(mask, SPP, 0)
                                                     for k in ("ao", "path")})
    for name in frame.sums:
        np.testing.assert_allclose(alone.sums[name][0][mask], frame.sums[name][0][mask],
                                   rtol=1e-5, atol=1e-6, err_msg=name)
        assert not alone.sums[name][0][~mask].any(), name
    assert int(alone.counts["path"].sum()) == SPP * int(mask.sum())


def test_the_estimate_has_the_moments_of_a_whole_frame_render(whole):
    """Against `render_scene` at the same spp (the fixed-spp stream): per pixel and channel
    z = (m1 - m2) / sqrt(v1 + v2) has standard deviation near 1 (both means unbiased, both
    variances right) and mean near 0; 64 pixels x 64 spp, four AOVs pooled."""
    from gipipe.render import render_scene

    backend, scene, settings, frame = whole
    fixed = render_scene(scene, "reference", "default", settings=settings)
    zs = []
    for name in ("ao", "direct", "indirect", "beauty"):
        mean, var = frame.estimate(name)
        other = fixed.aovs[name]
        total = var + other.variance
        ok = total > 0
        zs.append(((mean - other.data) / np.sqrt(np.where(ok, total, 1.0)))[ok])
    z = np.concatenate(zs)
    # n ~ 700 z values: the standard deviation's own standard error is ~0.03
    assert 0.85 < float(np.std(z)) < 1.15, float(np.std(z))
    assert abs(float(np.mean(z))) < 0.2, float(np.mean(z))


def test_bad_counts_are_refused(whole):
    backend, scene, settings, _ = whole
    with pytest.raises(ValueError, match="non-negative"):
        backend.render_samples(scene, settings, {"ao": -np.ones((8, 8), np.int64)})
    with pytest.raises(ValueError, match="non-negative"):
        backend.render_samples(scene, settings, {"ao": np.ones((4, 4), np.int64)})


def _width_batch() -> dict:
    """A fixed uneven batch (both integrators) rendered in this process."""
    backend, scene, settings = _setup()
    w, h = RESOLUTION
    counts = {k: (np.arange(w * h).reshape(h, w) * 7) % 23 for k in ("ao", "path")}
    found = backend.render_samples(scene, settings, counts)
    return {name: found.sums[name][0] for name in found.sums}


def test_the_samples_do_not_depend_on_the_vector_width(tmp_path):
    sys.path.insert(0, str(Path(__file__).parent))
    from drjit_width import available_widths

    widths = available_widths()
    if len(widths) < 2:
        pytest.skip(f"this machine runs the LLVM backend at {widths or 'no'} width(s) only")
    sums = {}
    for width in (widths[0], widths[-1]):
        out = tmp_path / f"w{width}.npz"
        env = dict(os.environ, DRJIT_CACHE_DIR=str(tmp_path / f"jit{width}"),
                   PYTHONPATH=str(ROOT))
        done = subprocess.run([sys.executable, __file__, str(width), str(out)], env=env,
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-3000:]
        with np.load(out) as data:
            sums[width] = {k: data[k] for k in data.files}
    a, b = sums.values()
    assert set(a) == set(b)
    for name in a:
        # the same samples; only the float32 sums' order and FMA contraction differ, and a
        # rare grazing path may branch the other way: per pixel within 1e-3 of its sum, and
        # 99 % of pixel channels within 1e-5
        scale = np.maximum(np.abs(a[name]), 1e-3)
        rel = np.abs(a[name] - b[name]) / scale
        assert float(np.mean(rel < 1e-5)) >= 0.99 and float(rel.max()) < 1e-3, (name,
                                                                              float(rel.max()))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).parent))
    from drjit_width import set_width

    set_width(int(sys.argv[1]))
    np.savez(sys.argv[2], **_width_batch())
