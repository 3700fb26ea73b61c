"""Shots (`gipipe.shot`): which frames, their labels, per-frame loading and output, aggregates."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401  (before anything that may import drjit)
from gipipe.errors import GipipeError
from gipipe.scene import load_stage
from gipipe.shot import frame_label, parse_frames, shot_aggregates, shot_units, stage_shot

ROOT = Path(__file__).resolve().parents[1]
WALK = ROOT / "stages" / "hallway_walk.usda"
OCCLUDER = ROOT / "stages" / "moving_occluder.usda"


@pytest.mark.parametrize("text, frames", [
    ("0:3", (0.0, 1.0, 2.0, 3.0)), ("2:8:3", (2.0, 5.0, 8.0)), ("7", (7.0,)),
    ("0:1:0.5", (0.0, 0.5, 1.0)), ("-2:0", (-2.0, -1.0, 0.0)), ("0:10:4", (0.0, 4.0, 8.0)),
    ("stage", ())])   # the stage's own range: stage_shot reads it
def test_frames_text(text, frames):
    assert parse_frames(text) == frames


@pytest.mark.parametrize("text", ["", "a:b", "0:3:0", "3:0", "0:1:2:3", "0:inf", "nan"])
def test_bad_frames_text_is_one_error(text):
    with pytest.raises(GipipeError, match="--frames"):
        parse_frames(text)


def test_frame_labels_sort_and_name_paths():
    assert [frame_label(t) for t in (0, 3, 12.5, -2, 10000)] == [
        "f0000", "f0003", "f0012.5", "f-0002", "f10000"]


def test_a_stage_is_one_frame_unless_frames_asks_for_its_time_range(usda, caplog):
    caplog.set_level("INFO", logger="gipipe")
    assert stage_shot(WALK) is None                                  # one frame, as usdrecord
    assert "hallway_walk.usda animates transforms" in caplog.text
    assert "--frames stage (16 frames)" in caplog.text
    assert len(stage_shot(WALK, "stage")) == 16 and stage_shot(WALK, "stage").source == \
        "time range"
    assert stage_shot(OCCLUDER, "stage").labels[-1] == "f0015"
    assert stage_shot(ROOT / "stages" / "cornell_box.usda", "stage") is None   # no time range
    still = usda('def Mesh "M"\n{\n    point3f[] points = [(0,0,0), (1,0,0), (0,1,0)]\n'
                 '    int[] faceVertexCounts = [3]\n    int[] faceVertexIndices = [0, 1, 2]\n}',
                 meta='defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "Y"\n'
                      '    startTimeCode = 0\n    endTimeCode = 100')
    caplog.clear()
    assert stage_shot(still) is None          # a range over nothing animated: one frame
    assert caplog.text == ""                  # and nothing to say about it
    assert len(stage_shot(still, "stage")) == 101                # asked for: the range
    assert stage_shot(still, "0:2").times == (0.0, 1.0, 2.0)   # --frames wins


RANGE = 'defaultPrim = "World"\n    metersPerUnit = 1\n    upAxis = "Y"\n' \
        '    startTimeCode = 0\n    endTimeCode = 2'

# A quad skinned to one joint whose SkelAnimation moves it: animation gipipe does not read.
SKINNED = """
def SkelRoot "Rig" (prepend apiSchemas = ["SkelBindingAPI"])
{
    rel skel:skeleton = </World/Rig/Skel>
    def Skeleton "Skel" (prepend apiSchemas = ["SkelBindingAPI"])
    {
        uniform token[] joints = ["root"]
        uniform matrix4d[] bindTransforms = [IDENTITY]
        uniform matrix4d[] restTransforms = [IDENTITY]
        rel skel:animationSource = </World/Rig/Skel/Walk>
        def SkelAnimation "Walk"
        {
            uniform token[] joints = ["root"]
            float3[] translations.timeSamples = {0: [(0, 0, 0)], 2: [(1, 0, 0)]}
            quatf[] rotations = [(1, 0, 0, 0)]
            half3[] scales = [(1, 1, 1)]
        }
    }
    def Mesh "Quad" (prepend apiSchemas = ["SkelBindingAPI"])
    {
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)]
        int[] primvars:skel:jointIndices = [0, 0, 0, 0] (interpolation = "vertex")
        float[] primvars:skel:jointWeights = [1, 1, 1, 1] (interpolation = "vertex")
        matrix4d primvars:skel:geomBindTransform = IDENTITY
    }
}
""".replace("IDENTITY", "((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1))")

# The same quad moved by its own transform: animation gipipe reads.
MOVED = """
def Mesh "Quad"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)]
    double3 xformOp:translate.timeSamples = {0: (0, 0, 0), 2: (1, 0, 0)}
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
"""


def _frame_folders(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.is_dir())


def test_a_stage_animated_by_skinning_only_renders_one_frame_and_says_why(usda, tmp_path, cli,
                                                                        caplog):
    pytest.importorskip("moderngl")
    caplog.set_level("INFO", logger="gipipe")
    stage = usda(SKINNED, meta=RANGE)
    code, out, err = cli("render", stage, "--backend", "gtao", "--resolution", "16x12",
                         "--out", tmp_path)
    assert code == 0, err
    folder = tmp_path / "stage" / "gtao" / "default"
    assert Path(out.strip()) == folder and (folder / "aovs.exr").exists()
    assert _frame_folders(folder) == []
    (line,) = [r.getMessage() for r in caplog.records if "animates" in r.getMessage()]
    assert "only what gipipe does not read: skinning" in line and "--frames" not in line


def test_a_moving_stage_renders_one_frame_with_a_hint_or_the_frames_asked_for(usda, tmp_path,
                                                                            cli, caplog):
    pytest.importorskip("moderngl")
    caplog.set_level("INFO", logger="gipipe")
    stage = usda(MOVED, meta=RANGE)
    common = ("--backend", "gtao", "--resolution", "16x12", "--set", "frames=1",
              "--set", "warmup=0")
    code, out, err = cli("render", stage, *common, "--out", tmp_path / "one")
    assert code == 0, err
    folder = tmp_path / "one" / "stage" / "gtao" / "default"
    assert (folder / "aovs.exr").exists() and _frame_folders(folder) == []
    (line,) = [r.getMessage() for r in caplog.records if "animates" in r.getMessage()]
    assert "animates transforms over time codes 0..2" in line
    assert "--frames stage (3 frames)" in line
    # score, sweep and tune batch the same units: one per stage, or one per frame asked for
    assert shot_units([stage]) == [stage] and len(shot_units([stage], "stage")) == 3
    for frames, labels in (("0:1", ["f0000", "f0001"]), ("stage", ["f0000", "f0001", "f0002"])):
        caplog.clear()
        code, out, err = cli("render", stage, *common, "--frames", frames,
                             "--out", tmp_path / frames.replace(":", "-"))
        assert code == 0, err
        assert _frame_folders(Path(out.strip())) == labels
        assert "animates" not in caplog.text        # asked for frames: nothing to suggest


def test_each_frame_reads_the_animation_at_its_time_code():
    cameras = [load_stage(WALK, time=t).camera.position for t in (0, 15)]
    assert np.allclose(cameras[0], (0.3, 1.4, 1.2)) and np.allclose(cameras[1], (-0.1, 1.4, -0.4))
    centres = []
    for t in (0, 15):   # the box slides 2.4 units along +x over the shot
        scene = load_stage(OCCLUDER, time=t)
        triangles = scene.triangles()
        box = [i for i, m in enumerate(scene.meshes) if m.path.endswith("/Box")]
        corners = triangles.positions.reshape(-1, 3, 3)[np.isin(triangles.mesh, box)]
        centres.append(corners.reshape(-1, 3).mean(axis=0))
    assert centres[1] - centres[0] == pytest.approx((2.4, 0, 0), abs=1e-6)
    assert load_stage(OCCLUDER, time=0).digest() != load_stage(OCCLUDER, time=15).digest()


def test_render_writes_a_folder_per_frame_with_one_exposure(tmp_path, cli):
    pytest.importorskip("moderngl")
    code, out, err = cli("render", WALK, "--backend", "gtao", "--frames", "0:4:2",
                         "--out", tmp_path)
    assert code == 0, err
    folder = tmp_path / "hallway_walk" / "gtao" / "default"
    assert Path(out.strip()) == folder
    assert sorted(p.name for p in folder.iterdir()) == ["f0000", "f0002", "f0004"]
    for frame in ("f0000", "f0002", "f0004"):
        assert (folder / frame / "aovs.exr").exists() and (folder / frame / "ao.png").exists()
    assert not (folder / "aovs.exr").exists()


def test_a_shot_and_the_timed_frames_setting_are_different_flags(tmp_path, cli):
    """``--frames`` picks the shot's time codes; ``--set frames=N`` is a real-time backend's
    timed frames per render. Both in one command: each means its own thing."""
    pytest.importorskip("moderngl")
    code, out, err = cli("render", WALK, "--backend", "gtao", "--frames", "0:1", "--set",
                         "frames=1", "--set", "warmup=0", "--out", tmp_path)
    assert code == 0, err
    folder = tmp_path / "hallway_walk" / "gtao" / "default"
    assert sorted(p.name for p in folder.iterdir()) == ["f0000", "f0001"]


def test_render_frames_bad_input_is_one_line(tmp_path, cli):
    code, out, err = cli("render", WALK, "--backend", "gtao", "--frames", "5:1",
                         "--out", tmp_path)
    assert code == 2 and err.count("\n") == 1 and "--frames" in err and "Traceback" not in err
    code, out, err = cli("render", WALK, "--backend", "gtao", "--frames", "0:1", "--time", "3",
                         "--out", tmp_path)
    assert code == 2 and "--time and --frames" in err


def test_aggregates_are_the_mean_and_the_worst_frame():
    def row(frame, metric, value, resolved=True):
        return {"stage": "s", "backend": "b", "preset": "p", "aov": "ao", "region": "all",
                "metric": metric, "value": value, "frame": frame, "time_ms": 2.0,
                "resolved": resolved}

    rows = [row("f0000", "mse", 0.1), row("f0001", "mse", 0.3, False),
            row("f0000", "psnr", 30.0), row("f0001", "psnr", 20.0),
            row("f0000", "ssim", 0.9)]    # ssim missing in f0001: no aggregate hides that
    found = {(r["metric"], r["frame"]): r for r in shot_aggregates(rows)}
    assert set(found) == {("mse", "mean"), ("mse", "worst"), ("psnr", "mean"),
                          ("psnr", "worst")}
    assert found["mse", "mean"]["value"] == pytest.approx(0.2)
    assert found["mse", "mean"]["resolved"] is False
    assert found["mse", "worst"]["value"] == 0.3 and found["mse", "worst"]["resolved"] is False
    assert found["psnr", "worst"]["value"] == 20.0          # higher is better: the lowest
    assert found["psnr", "mean"]["time_ms"] == 2.0


def test_metrics_csv_keeps_frames_apart_and_reads_schema_2(tmp_path):
    from gipipe.io.csv import SCHEMA, read_metrics, write_metrics

    base = {"stage": "s", "backend": "b", "preset": "p", "aov": "ao", "region": "all",
            "metric": "mse", "value": 0.5}
    path = write_metrics(tmp_path / "m.csv", [dict(base, frame="f0001"), dict(base, frame="f0000"),
                                              dict(base, frame="mean"), dict(base)])
    rows = read_metrics(path)
    assert [r["frame"] for r in rows] == [None, "f0000", "f0001", "mean"]
    assert {r["schema"] for r in rows} == {SCHEMA} and SCHEMA == 4
    old = tmp_path / "old.csv"    # a schema-2 file: no frame column, settings inline
    lines = path.read_text().replace("settings_id", "settings").splitlines()
    header = lines[0].split(",")
    keep = [i for i, c in enumerate(header) if c != "frame"]
    old.write_text("\n".join(",".join(line.split(",")[i] for i in keep)
                             for line in lines[:2]) + "\n")
    assert read_metrics(old)[0].get("frame") is None


def _score(out, stage, frames, backends=("gtao",), resolution=(24, 18), preset=None):
    import io

    from rich.console import Console

    from gipipe.scoring.score import ScoreOptions, run_score

    return run_score([stage], ScoreOptions(out=out, backends=backends, resolution=resolution,
                                           spp=4, flip=False, frames=frames, preset=preset),
                     console=Console(file=io.StringIO()))


def _baked_now(out, stage: str, frames) -> list[list[str]]:
    """The lightmap channels each frame of a scored shot baked (the rest came from the cache),
    as the bake wrote them into the frame's aovs.exr."""
    import json

    from gipipe.io.exr import read_layers

    return [json.loads(read_layers(out / stage / "bake" / "low" / frame / "aovs.exr")[1]
                       ["gipipe:baked_now"]) for frame in frames]


def test_a_camera_path_bakes_once_and_a_moving_occluder_every_frame(tmp_path):
    """Lightmaps are keyed on geometry, materials, lights and bake settings (not on the camera
    or the resolution): the 3 frames of a camera path bake once, then only draw the view; the
    frames of a moving box (moving_occluder) each change the lightmaps and each bake again."""
    pytest.importorskip("mitsuba")
    from gipipe.backends.mitsuba.bake import clear_memory_cache

    clear_memory_cache()
    frames = ("f0000", "f0001", "f0002")
    walk = _score(tmp_path / "walk", WALK, "0:2", backends=("bake",), preset="low")
    assert walk.exit_code == 0, walk.failures
    walk_baked = _baked_now(tmp_path / "walk", "hallway_walk", frames)
    assert walk_baked[0] == ["ao", "ao_back", "irradiance_direct", "irradiance_indirect"]
    assert walk_baked[1:] == [[], []]
    moving = _score(tmp_path / "moving", OCCLUDER, "0:2", backends=("bake",), preset="low")
    assert moving.exit_code == 0, moving.failures
    assert _baked_now(tmp_path / "moving", "moving_occluder", frames) == [
        ["ao", "ao_back", "irradiance_direct", "irradiance_indirect"]] * 3


def test_score_of_a_still_shot_has_zero_flicker_end_to_end(tmp_path):
    """The Cornell box (nothing animated) as a 2-frame shot: each frame scored on its own, the
    same reference (one cached render), and GTAO's flicker exactly 0."""
    pytest.importorskip("moderngl")
    summary = _score(tmp_path, ROOT / "stages" / "cornell_box.usda", "0:1")
    assert summary.exit_code == 0, summary.failures
    rows = summary.rows
    assert {r["frame"] for r in rows} == {"f0000", "f0001", "mean", "worst", "shot"}
    flicker = {(r["frame"], r["metric"]): r["value"] for r in rows
               if r["backend"] == "gtao" and r["aov"] == "ao" and r["metric"].startswith("flicker")}
    assert flicker["shot", "flicker"] == 0.0 and flicker["f0001", "flicker"] == 0.0
    assert flicker["shot", "flicker_floor"] > 0
    for frame in ("f0000", "f0001"):
        assert (tmp_path / "cornell_box" / "gtao" / "default" / frame / "errors_ao.exr").exists()
        assert (tmp_path / "cornell_box" / f"regions_{frame}.exr").exists()
        assert (tmp_path / "_jobs" / "cornell_box" / "gtao" / "default" / f"{frame}.json").exists()
    mse = [r["value"] for r in rows if (r["backend"], r["aov"], r["region"], r["metric"]) ==
           ("gtao", "ao", "surfaces", "mse_debiased")]
    assert len(mse) == 4 and len(set(mse)) == 1     # 2 frames, mean, worst: all the same


def test_score_of_a_camera_path_resumes_to_the_same_csv(tmp_path):
    pytest.importorskip("moderngl")
    first = _score(tmp_path, WALK, "0:2")
    assert first.exit_code == 0, first.failures
    text = (tmp_path / "metrics.csv").read_text()
    flicker = [r for r in first.rows if r["metric"] == "flicker" and r["aov"] == "ao"]
    assert {r["frame"] for r in flicker} == {"f0001", "f0002", "shot"}
    assert all(r["value"] > 0 and r["region"] == "surfaces" for r in flicker)
    again = _score(tmp_path, WALK, "0:2")
    assert again.jobs_run == 0 and again.jobs_skipped == first.jobs_run
    assert (tmp_path / "metrics.csv").read_text() == text
    # The report: the shot's per-frame series (error per frame, flicker from the 2nd frame on)
    # and its tables over the mean of the frames.
    from gipipe.io.csv import read_metrics
    from gipipe.scoring.report import report_data

    data = report_data(tmp_path, read_metrics(tmp_path / "metrics.csv"))
    (stage,) = data["stages"]
    assert stage["shot"]["frames"] == ["f0000", "f0001", "f0002"]
    (run,) = [r for r in stage["shot"]["series"]["ao"]["runs"] if r["label"] == "gtao/default"]
    assert all(v > 0 for v in run["error"]) and run["flicker"][0] is None
    assert run["flicker"][1:] == [r["value"] for r in sorted(
        flicker, key=lambda r: r["frame"]) if r["backend"] == "gtao" and r["frame"] != "shot"]
    assert stage["image_frame"] == "f0000"


def test_score_bad_frames_is_one_line(tmp_path, cli):
    code, out, err = cli("score", WALK, "--frames", "3:1", "--out", tmp_path)
    assert code == 2 and err.count("\n") == 1 and "--frames" in err


def test_merge_keeps_the_other_stages_rows_and_the_report_shows_both(tmp_path, cli):
    """`make demo`'s two batches in one folder: still stages at one resolution, then a shot at
    a smaller one with --merge. metrics.csv and rankings.csv keep the first batch's rows (a stage
    scored again replaces its own), and the report holds both stages, the shot with its frames."""
    pytest.importorskip("moderngl")
    from gipipe.io.csv import read_metrics
    from gipipe.scoring.report import read_rankings, report_data

    code, _, err = cli("score", ROOT / "stages" / "cornell_box.usda", "--backends", "gtao,ssao",
                       "--resolution", "24x18", "--spp", "4", "--no-flip", "--out", tmp_path)
    assert code == 0, err
    still = [r for r in read_metrics(tmp_path / "metrics.csv")]
    still_rankings = read_rankings(tmp_path / "rankings.csv")["rows"]
    assert still_rankings and {r["stage"] for r in still_rankings} == {"cornell_box"}
    code, _, err = cli("score", WALK, "--frames", "0:1", "--backends", "gtao,ssao",
                       "--resolution", "16x12", "--spp", "4", "--no-flip", "--merge",
                       "--out", tmp_path)
    assert code == 0, err
    rows = read_metrics(tmp_path / "metrics.csv")
    by_stage = {s: [r for r in rows if r["stage"] == s] for s in ("cornell_box", "hallway_walk")}
    assert len(by_stage["cornell_box"]) == len(still)
    assert {(r["width"], r["height"]) for r in by_stage["cornell_box"]} == {(24, 18)}
    assert {(r["width"], r["height"]) for r in by_stage["hallway_walk"]} == {(16, 12)}
    assert {r["frame"] for r in by_stage["hallway_walk"]} >= {"f0000", "f0001", "shot"}
    rankings = read_rankings(tmp_path / "rankings.csv")["rows"]
    kept = [r for r in rankings if r["stage"] == "cornell_box"]
    assert [(r["a"], r["b"], r["mse_a"]) for r in kept] == [
        (r["a"], r["b"], r["mse_a"]) for r in still_rankings]
    assert any(r["stage"] == "hallway_walk" for r in rankings)
    data = report_data(tmp_path, rows)
    stages = {s["name"]: s for s in data["stages"]}
    assert set(stages) == {"cornell_box", "hallway_walk"}
    assert stages["hallway_walk"]["shot"]["frames"] == ["f0000", "f0001"]
    assert not stages["cornell_box"].get("shot")
    # Without --merge a score writes only its own stages.
    code, _, err = cli("score", WALK, "--frames", "0:1", "--backends", "gtao,ssao",
                       "--resolution", "16x12", "--spp", "4", "--no-flip", "--out", tmp_path)
    assert code == 0 and {r["stage"] for r in read_metrics(tmp_path / "metrics.csv")} == {
        "hallway_walk"}


def test_merge_into_a_broken_metrics_csv_is_one_line(tmp_path, cli):
    (tmp_path / "metrics.csv").write_text("schema,stage\nnot,a metrics file\n")
    code, _, err = cli("score", WALK, "--frames", "0:1", "--backends", "gtao",
                       "--resolution", "16x12", "--spp", "4", "--no-flip", "--merge",
                       "--out", tmp_path)
    assert code == 2 and err.count("\n") == 1 and "metrics.csv" in err
    assert "Traceback" not in err
