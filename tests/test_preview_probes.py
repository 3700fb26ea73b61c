"""``gipipe preview --probes``: a probe grid drawn as spheres shaded by their irradiance and red
crosses for invalid probes, from arrays with known answers, then in a real preview picture."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import gipipe  # noqa: F401
from gipipe.backends.probeview import ProbeView
from gipipe.errors import GipipeError
from gipipe.cli.preview import (PROBE_DISPLAY_WHITE, PROBE_RADIUS_SPACINGS, _srgb_bytes,
                            classify_triangles, probe_glyphs, unit_sphere)
from gipipe.scene import load_stage

from conftest import ROOT, registered_backends

TWO_ROOMS = ROOT / "stages" / "two_rooms.usda"
Y00, Y1 = 0.282095, 0.488603        # gipipe.scene.lights' band-0 and band-1 constants


def _sh(constant, x_slope=0.0):
    """(9, 3) irradiance coefficients of E(n) = constant + x_slope * n_x (per channel)."""
    sh = np.zeros((9, 3))
    sh[0] = np.asarray(constant, np.float64) / Y00
    sh[3] = np.asarray(x_slope, np.float64) / Y1
    return sh


def test_unit_sphere_is_closed_and_faces_outwards():
    points, triangles = unit_sphere()
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), 1.0, atol=1e-12)
    a, b, c = (points[triangles[:, k]] for k in range(3))
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c)
    assert np.all(outward > 0)
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]],
                                    triangles[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    assert np.all(uses == 2)                      # every edge shared by two triangles: closed


def test_spheres_show_each_probes_irradiance_and_invalid_probes_are_crosses():
    pi = math.pi
    positions = np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [1.5, 0, 0]])
    valid = np.array([True, True, True, False])
    sh = np.stack([_sh(pi), _sh(pi / 4), _sh(pi / 2, pi / 2), _sh(100.0)])
    view = ProbeView(positions, valid, sh)
    normals, triangles = unit_sphere()
    # E(n) from the coefficients: exact up to the basis constants' six digits.
    irradiance = view.irradiance(normals)
    np.testing.assert_allclose(irradiance[0], pi, rtol=1e-6)
    np.testing.assert_allclose(irradiance[2], (pi / 2) * (1 + normals[:, :1]) * np.ones(3),
                               rtol=1e-6, atol=1e-6)
    glyphs = probe_glyphs(view)
    v = len(normals)
    assert glyphs.sphere_points.shape == (3 * v, 3) and glyphs.sphere_triangles.shape == \
        (3 * len(triangles), 3)
    assert glyphs.radius == pytest.approx(PROBE_RADIUS_SPACINGS * 0.5)
    np.testing.assert_allclose(np.linalg.norm(glyphs.sphere_points[:v] - positions[0], axis=1),
                               glyphs.radius)
    # One exposure for the grid: the brightest valid probe (E / pi = 1; the invalid one's 100 /
    # pi does not count) shows PROBE_DISPLAY_WHITE, the dimmer one a quarter of it.
    assert glyphs.exposure == pytest.approx(PROBE_DISPLAY_WHITE, rel=1e-6)
    rgb = glyphs.sphere_rgb.reshape(3, v, 3).astype(int)
    assert np.all(rgb[0] == _srgb_bytes(np.array(PROBE_DISPLAY_WHITE)))
    assert np.all(rgb[1] == _srgb_bytes(np.array(PROBE_DISPLAY_WHITE / 4)))
    # The directional probe: bright towards +x, black towards -x.
    east, west = np.argmax(normals[:, 0]), np.argmin(normals[:, 0])
    assert rgb[2, east, 0] > 200 and rgb[2, west, 0] < 10
    # The invalid probe: a red cross of three axis segments centred on it, no sphere.
    assert glyphs.crosses.shape == (1, 3, 2, 3)
    np.testing.assert_allclose(glyphs.crosses[0].mean(axis=(0, 1)), positions[3])
    lengths = np.linalg.norm(glyphs.crosses[0, :, 1] - glyphs.crosses[0, :, 0], axis=1)
    np.testing.assert_allclose(lengths, 3 * glyphs.radius)


def test_a_black_grid_and_a_lone_probe_still_draw():
    lone = ProbeView(np.zeros((1, 3)), np.array([True]), np.zeros((1, 9, 3)))
    glyphs = probe_glyphs(lone, diagonal=10.0)
    assert glyphs.exposure == 1.0 and glyphs.radius == pytest.approx(0.1)
    assert np.all(glyphs.sphere_rgb == 0)
    none_valid = ProbeView(np.eye(3), np.zeros(3, bool), np.zeros((3, 9, 3)))
    glyphs = probe_glyphs(none_valid)
    assert len(glyphs.sphere_points) == 0 and len(glyphs.crosses) == 3


@pytest.mark.parametrize("broken, message", [
    (dict(positions=np.zeros((4, 2))), "positions must be"),
    (dict(valid=np.ones(3, bool)), "valid must be"),
    (dict(valid=np.ones(4)), "valid must be"),
    (dict(irradiance_sh=np.zeros((4, 4, 3))), "irradiance_sh must be"),
    (dict(irradiance_sh=np.full((4, 9, 3), np.nan)), "NaN/Inf"),
    (dict(positions=np.full((4, 3), np.inf)), "NaN/Inf"),
])
def test_a_broken_probe_view_is_one_line(broken, message):
    good = dict(positions=np.zeros((4, 3)), valid=np.ones(4, bool),
                irradiance_sh=np.zeros((4, 9, 3)))
    with pytest.raises(GipipeError, match=message) as info:
        ProbeView(**{**good, **broken})
    assert "\n" not in str(info.value)


def test_a_ceiling_the_near_plane_cuts_away_is_not_back_facing():
    """two_rooms is seen from above through its ceiling, which the near plane clips: the camera
    never sees its back, so the preview does not flag (and draw) it orange over the rooms."""
    scene = load_stage(TWO_ROOMS)
    mesh = scene.triangles().mesh
    ceiling = np.isin(mesh, [i for i, m in enumerate(scene.meshes) if m.path.endswith("/Ceiling")])
    assert ceiling.sum() == 2
    back, _ = classify_triangles(scene)
    assert not back[ceiling].any()
    scene.camera = dataclasses.replace(scene.camera, near=0.01)
    back, _ = classify_triangles(scene)
    assert back[ceiling].all()                   # without the cut, the ceiling's back is seen


def _pixels(path, width, height):
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    return np.asarray(buf.get_pixels(oiio.UINT8)).reshape(height, width, -1)[..., :3].astype(int)


def test_the_preview_draws_green_probes_and_red_crosses(tmp_path):
    from gipipe.cli.preview import preview_stage

    xs, ys, zs = np.linspace(-1.75, 1.75, 8), np.linspace(0.3, 2.2, 5), np.linspace(-1.2, 1.2, 6)
    positions = np.array([(x, y, z) for z in zs for y in ys for x in xs])
    valid = np.abs(positions[:, 0]) > 0.3
    sh = np.tile(_sh((0.0, 2.0, 0.0)), (len(positions), 1, 1))       # green light only
    view = ProbeView(positions, valid, sh)
    size = (320, 240)
    with_probes = _pixels(preview_stage(TWO_ROOMS, tmp_path / "probes.png", window_size=size,
                                        probes=view), *size)
    without = _pixels(preview_stage(TWO_ROOMS, tmp_path / "plain.png", window_size=size),
                      *size)

    def green(image):
        return int(np.sum((image[..., 1] > 150) & (image[..., 0] < 60) & (image[..., 2] < 60)))

    def red(image):
        return int(np.sum((image[..., 0] > 200) & (image[..., 1] < 60) & (image[..., 2] < 60)))

    assert green(with_probes) > 50 and red(with_probes) > 20
    assert green(without) == 0 and red(without) == 0


def test_preview_probes_bakes_with_the_backend_that_declares_probe_view(cli, tmp_path):
    """Through the registry: with a backend that bakes probes the picture is written; without
    one, one line naming the stage and exit 2."""
    out = tmp_path / "grid.png"
    code, _, err = cli("preview", TWO_ROOMS, "--out", out, "--size", "160x120", "--probes")
    if registered_backends(lambda b: callable(getattr(b, "probe_view", None))):
        assert code == 0, err
        assert out.is_file()
    else:
        assert code == 2 and len(err.strip().splitlines()) == 1
        assert "two_rooms.usda" in err and "probe_view" in err and not out.exists()
