"""``gipipe info``: the JSON fields other tools rely on, and the human (rich) view."""
from __future__ import annotations

import json

import pytest

from conftest import ROOT
from gipipe.scene import load_stage

STAGES = sorted((ROOT / "stages").glob("*.usda"))
REQUIRED = {"stage", "meshes", "triangles", "instances", "lights", "camera", "resolution",
            "resolution_source", "meters_per_unit", "up_axis", "effects", "warnings"}


@pytest.mark.parametrize("stage", STAGES, ids=lambda p: p.stem)
def test_info_json_on_builtin_stages(cli, stage):
    code, out, err = cli("info", stage, "--json")
    assert code == 0 and err.strip() == "", err
    data = json.loads(out)
    assert REQUIRED <= set(data)
    scene = load_stage(stage)
    assert data["triangles"] == scene.triangle_count == scene.triangles().count
    assert data["instances"] == scene.instance_count
    assert data["meshes"] == len(scene.meshes)
    assert data["resolution"] == list(scene.camera.resolution)
    assert data["camera"]["path"] == scene.camera.path
    assert data["camera"]["projection"] in ("perspective", "orthographic")
    assert set(data["effects"]) >= {"requested", "source", "reasons"}
    assert data["effects"]["source"] in ("authored", "inferred")
    assert data["up_axis"] in ("Y", "Z") and data["meters_per_unit"] > 0
    for light in data["lights"]:
        assert {"path", "type"} <= set(light)
        assert {"power", "radiance", "irradiance", "intensity"} & set(light)
    assert data["warnings"] == []          # built-in stages are clean


def test_forest_counts_instances(cli):
    data = json.loads(cli("info", ROOT / "stages" / "forest.usda", "--json")[1])
    assert data["instances"] == 120 + 600 - 2        # trunks + leaves, beyond the first of each
    assert data["triangles"] > 120 * 16


def test_human_view_lists_camera_lights_effects_and_reasons(cli):
    code, out, err = cli("info", ROOT / "stages" / "window_interior.usda")
    assert code == 0
    for text in ("triangles", "/World/Camera", "distant", "dome", "effects", "authored"):
        assert text in out


def test_human_view_of_an_inferred_plan_and_flags(cli, usda):
    path = usda("""
    def Mesh "M"
    {
        int[] faceVertexCounts = [3]
        int[] faceVertexIndices = [0, 1, 2]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    }
    """, meta='defaultPrim = "World"')
    code, out, _ = cli("info", path, "--resolution", "64x48")
    assert code == 0
    assert "inferred" in out and "nothing lights the scene" in out
    assert "metersPerUnit not authored" in out and "upAxis not authored" in out
    data = json.loads(cli("info", path, "--json", "--resolution", "64x48")[1])
    assert data["resolution"] == [64, 48] and data["meters_per_unit"] == 0.01


def test_resolution_help_says_the_flag_wins(cli):
    code, out, _ = cli("info", "--help")
    assert code == 0 and "wins over RenderSettings" in " ".join(out.split())


def test_info_is_the_same_on_every_run(tmp_path):
    """The reasons of an authored plan came in the order of a frozenset, which changes with
    Python's string hash seed: four seeds, one output."""
    import os
    import subprocess
    import sys

    outputs = set()
    for seed in ("1", "2", "3", "4"):
        done = subprocess.run([sys.executable, "-m", "gipipe", "info", "--json",
                               str(ROOT / "stages" / "cornell_box.usda")], capture_output=True,
                              text=True, env=dict(os.environ, PYTHONHASHSEED=seed), timeout=300)
        assert done.returncode == 0, done.stderr
        outputs.add(done.stdout)
    assert len(outputs) == 1
    reasons = json.loads(outputs.pop())["effects"]["reasons"]
    assert list(reasons) == ["ao", "direct", "indirect", "emission"]


def test_info_says_where_the_resolution_comes_from(cli, usda):
    authored = ROOT / "stages" / "cornell_box.usda"
    assert "256x256 (RenderSettings)" in cli("info", authored)[1]
    assert "32x16 (--resolution)" in cli("info", authored, "--resolution", "32x16")[1]
    plain = usda(TRIANGLE)
    code, out, _ = cli("info", plain)
    assert code == 0 and "512x512 (gipipe's default: the stage authors none)" in out
    assert json.loads(cli("info", "--json", plain)[1])["resolution_source"] == "default"
    no_camera = usda(TRIANGLE, name="nocam.usda", camera=False)
    code, out, _ = cli("info", no_camera)
    assert code == 0 and "none (no camera to render with)" in out and "None" not in out
    data = json.loads(cli("info", "--json", no_camera)[1])
    assert data["resolution"] is None and data["resolution_source"] is None


TRIANGLE = """
def Mesh "M"
{
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
}
"""
