"""`gipipe score` end to end on tiny renders with the real backends, plus batch safety:
a killed run resumes to the same metrics.csv, two processes share one --out, names are
sanitised."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401
import gipipe.errors
from gipipe.scoring import metrics as M
from gipipe.backends.registry import available_backends
from gipipe.cli import main
from gipipe.io.csv import read_metrics
from gipipe.io.exr import read_layers
from gipipe.io.outputs import output_dir
from gipipe.jobs import job_paths
from gipipe.scoring.regions import depth_for_edges
from gipipe.scoring.score import NOISE_BACKEND, PSNR_CAP_DB, expand_stages, mark_resolved
from gipipe.scene import load_stage

from conftest import registered_backends

ROOT = Path(__file__).resolve().parents[1]
STAGES = ROOT / "stages"
GIPIPE = [sys.executable, "-m", "gipipe"]
RES = "32x32"
SPP = "4"
TIME_COLUMNS = ("time_ms", "bake_ms")

needs_reference = pytest.mark.skipif("reference" not in available_backends(),
                                     reason="the Mitsuba reference backend is not written yet")


def _realtime_backends() -> list[str]:
    # Cheap to score: a screen-space backend renders a G-buffer and a few full-screen passes.
    names = registered_backends(lambda b: b.screen_space)
    assert names, f"no screen-space backend registered: {sorted(available_backends())}"
    return names[:2]


def _values(rows) -> dict:
    """Every column but the timings (which measure the machine) per row key."""
    return {tuple(r[c] for c in ("stage", "backend", "preset", "aov", "region", "metric")):
            {k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in rows}


# --------------------------------------------------------------------------------------------
# Pieces that need no reference
# --------------------------------------------------------------------------------------------

def test_output_and_job_paths_stay_inside_out(tmp_path):
    for hostile in ("../../x", "/etc/passwd", "..", ".", "a/../../b", "\x00evil"):
        for path in (output_dir(tmp_path, hostile, hostile, hostile),
                     *job_paths(tmp_path, hostile, hostile, hostile)):
            resolved = path.resolve()
            assert resolved.is_relative_to(tmp_path.resolve()), (hostile, path)
            assert ".." not in path.relative_to(tmp_path).parts


def test_expand_stages_folders_and_collisions(tmp_path):
    found = expand_stages([STAGES])
    assert STAGES / "cornell_box.usda" in found and all(p.suffix == ".usda" for p in found)
    (tmp_path / "a").mkdir()
    shutil.copy(STAGES / "lone_plane.usda", tmp_path / "a" / "lone_plane.usda")
    with pytest.raises(gipipe.errors.GipipeError, match="same output folder"):
        expand_stages([STAGES / "lone_plane.usda", tmp_path / "a"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(gipipe.errors.GipipeError, match="no USD stage"):
        expand_stages([tmp_path / "empty"])


def test_depth_edge_band_follows_the_silhouettes():
    scene = load_stage(STAGES / "cornell_box.usda", resolution=(48, 32))
    depth = depth_for_edges(scene)
    if depth is None:
        pytest.skip("no GL context")
    assert depth.shape == (32, 48)
    finite = np.isfinite(depth)
    assert finite.any() and np.all(depth[finite] > 0)
    edges, band = M.depth_edges(depth), M.edge_band(depth, 2)
    assert edges.any() and np.all(band[edges]) and 0 < band.mean() < 0.9
    # Every geometry/background border is an edge.
    border = finite[:, 1:] != finite[:, :-1]
    assert np.all(edges[:, 1:][border] & edges[:, :-1][border])


def test_mark_resolved_from_the_standard_error_and_the_noise_band():
    def row(backend, metric, value, **extra):
        return {"stage": "s", "backend": backend, "preset": "default", "aov": "ao",
                "region": "all", "metric": metric, "value": value, **extra}

    rows = [row(NOISE_BACKEND, "mse", 1e-4), row(NOISE_BACKEND, "smape", 0.01, noise_band=0.0),
            row("good", "mse", 5e-4), row("good", "mse_debiased", 4e-4),
            row("good", "mse_stderr", 2e-5), row("good", "psnr", 30.0),
            row("good", "smape", 0.2, noise_band=0.001),
            row("good", "ssim", 0.9, noise_band=0.02),
            row("bad", "mse", 5e-3), row("bad", "mse_debiased", 1e-4),
            row("bad", "mse_stderr", 2e-5), row("bad", "rmse", 0.07),
            row("negative", "mse", 1e-4), row("negative", "mse_debiased", -1e-6),
            row("negative", "mse_stderr", 1e-9), row("orphan", "flip_ldr", 1.0)]
    mark_resolved(rows)
    verdict = {(r["backend"], r["metric"]): r.get("resolved") for r in rows}
    assert verdict[("good", "mse")] is True       # stderr 5 % of the debiased value
    assert verdict[("good", "psnr")] is True and verdict[("good", "mse_debiased")] is True
    assert verdict[("good", "smape")] is True     # band 0.5 % of the error
    assert verdict[("good", "ssim")] is False     # band 20 % of 1 - ssim
    assert verdict[("bad", "mse")] is False and verdict[("bad", "rmse")] is False  # stderr 20 %
    assert verdict[("negative", "mse")] is False  # below the reference's noise: no value to quote
    assert verdict[("orphan", "flip_ldr")] is None  # neither a standard error nor a band
    assert verdict[(NOISE_BACKEND, "mse")] is None and verdict[(NOISE_BACKEND, "smape")] is None


def test_a_render_round_trips_through_the_output_contract(tmp_path):
    from gipipe.render import read_result, render_scene, write_result

    name = _realtime_backends()[0]
    scene = load_stage(STAGES / "wall_foot.usda", resolution=(24, 16))
    live = render_scene(scene, name)
    back = read_result(write_result(live, tmp_path, scene.name))
    assert back.aovs.keys() == live.aovs.keys()
    for aov in live.aovs:
        np.testing.assert_array_equal(back.aovs[aov].data, live.aovs[aov].data)
    # exactly: a resumed score reads the times back into metrics.csv
    assert (back.frame_ms, back.bake_ms) == (live.frame_ms, live.bake_ms)
    assert back.settings_json == live.settings_json and back.non_finite() == live.non_finite()


# --------------------------------------------------------------------------------------------
# End to end (needs the reference and a GL backend)
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """One uninterrupted score of two stages: (out dir, rows, backends)."""
    assert "reference" in available_backends()
    backends = _realtime_backends()
    out = tmp_path_factory.mktemp("score")
    code = main(["score", str(STAGES / "wall_foot.usda"), str(STAGES / "cornell_box.usda"),
                 "--backends", ",".join(backends), "--resolution", RES, "--spp", SPP,
                 "--out", str(out)])
    assert code == 0
    return out, read_metrics(out / "metrics.csv"), backends


@needs_reference
def test_score_writes_tidy_rows_for_every_aov_region_and_metric(scored):
    out, rows, backends = scored
    assert rows
    for r in rows:
        assert np.isfinite(r["value"]), r
        assert r["width"] == 32 and r["height"] == 32 and r["reference_spp"] == int(SPP)
        assert r["gipipe_version"] == gipipe.__version__
        if r["metric"] == "psnr":
            assert r["value"] <= PSNR_CAP_DB
    stages = {r["stage"] for r in rows}
    assert stages == {"wall_foot", "cornell_box"}
    for stage in stages:
        scored_backends = {r["backend"] for r in rows if r["stage"] == stage}
        assert NOISE_BACKEND in scored_backends
        assert scored_backends & set(backends)
    metrics = {r["metric"] for r in rows if r["aov"] == "ao" and r["backend"] != NOISE_BACKEND}
    assert {"mse", "rmse", "relmse", "smape", "psnr", "ssim", "flip_ldr", "flip_ldr_q1",
            "flip_ldr_median", "flip_ldr_q3"} <= metrics
    assert {r["region"] for r in rows} == {"all", "surfaces", "edges"}
    assert {"mse_debiased", "mse_stderr"} <= metrics
    assert all(r["schema"] == 4 for r in rows)
    assert all(r["settings"].startswith("{") for r in rows)   # joined back from settings.json
    radiance = {r["metric"] for r in rows if r["aov"] == "beauty"}
    assert not radiance or "flip_hdr" in radiance
    assert all(r["resolved"] in (True, False) for r in rows if r["backend"] != NOISE_BACKEND)
    assert all(r["reference_rel_stderr"] is not None and r["reference_rel_stderr"] > 0
               for r in rows if r["aov"] == "ao")
    assert all(r["reference_non_finite"] == 0 for r in rows)


@needs_reference
def test_rankings_csv_decides_every_pair_once(scored):
    import csv

    from gipipe.io.rankings import COLUMNS as RANKINGS_COLUMNS
    from gipipe.scoring.score import ranking_lines

    out, rows, backends = scored
    with open(out / "rankings.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames) == RANKINGS_COLUMNS
        ranked = list(reader)
    assert ranked, "no pair ranked"
    pairs = [(r["stage"], r["aov"], r["region"], frozenset({r["a"], r["b"]})) for r in ranked]
    assert len(pairs) == len(set(pairs))
    thresholds = {r["z_threshold"] for r in ranked}
    assert len(thresholds) == 1 and float(thresholds.pop()) > 2.5   # Sidak over the file
    mse = {(r["stage"], r["backend"], r["aov"]): r["value"] for r in rows
           if r["region"] == "surfaces" and r["metric"] == "mse_debiased"}
    for r in ranked:
        assert r["schema"] == "2" and r["region"] == "surfaces" and r["frame"] == ""
        assert r["verdict"] in ("a_better", "tie") and r["heavy_tailed"] in ("true", "false")
        assert float(r["delta"]) <= 0 and float(r["se"]) >= 0
        assert float(r["mse_a"]) == mse[(r["stage"], r["a"], r["aov"])]
        assert (r["verdict"] == "a_better") == (abs(float(r["z"])) > float(r["z_threshold"]))
    typed = [{**r, "delta": float(r["delta"]), "se": float(r["se"]), "z": float(r["z"]),
              "mse_a": float(r["mse_a"]), "mse_b": float(r["mse_b"])} for r in ranked]
    lines = ranking_lines(typed)
    assert any(line.startswith("wall_foot ao/surfaces: ") for line in lines), lines
    assert all(any(f" {sign} " in line for sign in "<~=") and "z " in line for line in lines)


@needs_reference
def test_score_writes_error_maps_beside_each_backend(scored):
    out, rows, backends = scored
    for r in rows:
        if r["metric"] != "mse" or r["region"] != "all":
            continue
        folder = output_dir(out, r["stage"], r["backend"], r["preset"])
        layers, meta = read_layers(folder / f"errors_{r['aov']}.exr")
        assert {"error_abs", "error_rel", "flip"} <= set(layers)
        assert meta["gipipe:flip_mode"] == M.flip_mode(r["aov"])
        # The error map is the error the row reports.
        assert float(np.mean(layers["error_abs"].astype(np.float64) ** 2)) == \
            pytest.approx(r["value"], rel=1e-4, abs=1e-12)
        for png in (f"error_{r['aov']}.png", f"flip_{r['aov']}.png", f"{r['aov']}.png"):
            assert (folder / png).stat().st_size > 0


@needs_reference
def test_no_flip_leaves_only_flip_out_and_a_rerun_with_flip_adds_it(scored, tmp_path):
    """--no-flip: no FLIP rows, layers or heat maps, every other value as with FLIP; the same
    --out scored again with FLIP recomputes the jobs (their key includes the choice)."""
    _, rows, backends = scored
    out = tmp_path / "noflip"
    args = ["score", str(STAGES / "wall_foot.usda"), "--backends", backends[0],
            "--resolution", RES, "--spp", SPP, "--out", str(out)]
    assert main(args + ["--no-flip"]) == 0
    plain = read_metrics(out / "metrics.csv")
    assert plain and not [r for r in plain if r["metric"].startswith("flip")]
    folder = output_dir(out, "wall_foot", backends[0], "default")
    layers, meta = read_layers(folder / "errors_ao.exr")
    assert "flip" not in layers and "gipipe:flip_mode" not in meta
    assert not (folder / "flip_ao.png").exists() and (folder / "error_ao.png").exists()
    with_flip = _values(r for r in rows if r["stage"] == "wall_foot")
    for key, value in _values(plain).items():
        assert with_flip[key]["value"] == value["value"], key
    assert main(args) == 0
    again = read_metrics(out / "metrics.csv")
    assert {r["metric"] for r in again} >= {"flip_ldr", "flip_ldr_q3"}
    assert (folder / "flip_ao.png").exists()


@needs_reference
def test_score_output_passes_its_own_gate(scored, tmp_path):
    out, _, _ = scored
    baseline = str(tmp_path / "baseline")
    assert main(["gate", str(out), "--baseline", baseline, "--update"]) == 0
    assert main(["gate", str(out), "--baseline", baseline]) == 0


@needs_reference
def test_rerun_reuses_every_job_and_writes_the_same_csv(scored, capsys):
    out, rows, backends = scored
    before = (out / "metrics.csv").read_text()
    capsys.readouterr()
    code = main(["score", str(STAGES / "wall_foot.usda"), str(STAGES / "cornell_box.usda"),
                 "--backends", ",".join(backends), "--resolution", RES, "--spp", SPP,
                 "--out", str(out)])
    assert code == 0
    assert "0 jobs run" in capsys.readouterr().err
    assert (out / "metrics.csv").read_text() == before  # timings come from the records too


def _score_cmd(out: Path, backends, stages=("wall_foot",)):
    """The fixture's command for some of its stages (default: the AO-only one, cheap to score)."""
    return GIPIPE + ["score", *(str(STAGES / f"{name}.usda") for name in stages),
                     "--backends", ",".join(backends), "--resolution", RES, "--spp", SPP,
                     "--out", str(out)]


def _wall_foot(rows):
    return [r for r in rows if r["stage"] == "wall_foot"]


@needs_reference
def test_killed_run_resumes_to_the_same_csv(scored, tmp_path):
    reference_out, rows, backends = scored
    out = tmp_path / "killed"
    env = dict(os.environ, GIPIPE_LOG="WARNING")
    # Both stages: after wall_foot's first scoring job, cornell_box's jobs are still to come, so
    # the kill lands mid-run (wall_foot alone can finish between two polls, its jobs are ~50 ms).
    command = _score_cmd(out, backends, ("wall_foot", "cornell_box"))
    proc = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    records = out / "_jobs" / "wall_foot"
    deadline = time.monotonic() + 120
    # Kill -9 as soon as the first scoring job (not just the reference) is recorded.
    while time.monotonic() < deadline and proc.poll() is None:
        if any(p.name != "default.json" or p.parent.name != "reference"
               for p in records.rglob("*.json")):
            break
        time.sleep(0.05)
    killed = proc.poll() is None
    if killed:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert killed, "the run finished before it could be killed"
    assert not (out / "metrics.csv").exists()
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert " reused" in result.stderr and not result.stderr.count(" 0 reused")
    assert _values(read_metrics(out / "metrics.csv")) == _values(rows)


@needs_reference
def test_two_processes_on_one_out_do_not_corrupt_it(scored, tmp_path):
    reference_out, rows, backends = scored
    out = tmp_path / "shared"
    env = dict(os.environ, GIPIPE_LOG="WARNING")
    procs = [subprocess.Popen(_score_cmd(out, backends), env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    assert _values(read_metrics(out / "metrics.csv")) == _values(_wall_foot(rows))
    leftovers = [p for p in out.rglob(".*") if p.is_file() and not p.name.endswith(".lock")]
    assert not leftovers  # no half-written temporary file survived


@needs_reference
def test_a_hostile_stage_name_cannot_escape_out(tmp_path):
    backends = _realtime_backends()[:1]
    hostile = tmp_path / "src" / "...usda"  # stem "..": the folder name must not be ".."
    hostile.parent.mkdir()
    shutil.copy(STAGES / "lone_plane.usda", hostile)
    out = tmp_path / "out"
    assert main(["score", str(hostile), "--backends", backends[0], "--resolution", "16x16",
                 "--spp", "2", "--out", str(out)]) == 0
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert all(p.is_relative_to(out) or p.is_relative_to(hostile.parent) for p in written)
    assert all(r["stage"] == ".." for r in read_metrics(out / "metrics.csv"))


# --------------------------------------------------------------------------------------------
# Sweep and report
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    assert "reference" in available_backends()
    backend = _realtime_backends()[0]
    out = tmp_path_factory.mktemp("sweep")
    code = main(["sweep", str(STAGES / "wall_foot.usda"), "--backends", backend,
                 "--resolution", RES, "--spp", "16", "--out", str(out)])
    assert code == 0
    return out, backend


@needs_reference
def test_sweep_runs_every_preset_and_the_reference_ladder(swept):
    import csv

    from gipipe.backends.registry import get_backend

    out, backend = swept
    with open(out / "pareto.csv") as handle:
        points = list(csv.DictReader(handle))
    assert points and set(points[0]) == {"stage", "backend", "preset", "aov", "metric",
                                         "time_ms", "error", "on_front", "flicker", "bake_ms"}
    assert {p["flicker"] for p in points} == {""}      # single frames have no flicker
    presets = {p["preset"] for p in points if p["backend"] == backend}
    assert presets == set(get_backend(backend).presets)
    assert {p["preset"] for p in points if p["backend"] == "reference"} >= {"spp1", "spp4"}
    # on_front is exactly the Pareto definition, per (stage, aov, metric).
    for p in points:
        group = [q for q in points if (q["stage"], q["aov"], q["metric"]) ==
                 (p["stage"], p["aov"], p["metric"])]
        t, e = float(p["time_ms"]), float(p["error"])
        dominated = any(float(q["time_ms"]) <= t and float(q["error"]) <= e and
                        (float(q["time_ms"]) < t or float(q["error"]) < e) for q in group)
        assert (p["on_front"] == "true") == (not dominated)
    for suffix in (".png", ".svg"):
        assert (out / "plots" / f"wall_foot_ao_relmse{suffix}").stat().st_size > 1000


def _overlapping_texts(fig) -> list[tuple[str, str]]:
    """Pairs of drawn, non-empty texts of ``fig`` whose boxes intersect. A tick beyond the view
    limits keeps a visible label that matplotlib does not draw, so those are left out."""
    from matplotlib.text import Text

    renderer = fig.canvas.get_renderer()
    undrawn = set()
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            low, high = sorted(axis.get_view_interval())
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                if not low <= tick.get_loc() <= high:
                    undrawn |= {id(tick.label1), id(tick.label2)}
    texts = [t for t in fig.findobj(Text)
             if t.get_visible() and t.get_text().strip() and id(t) not in undrawn]
    boxes = [(t.get_text(), t.get_window_extent(renderer)) for t in texts]
    return [(a, b) for i, (a, box_a) in enumerate(boxes) for b, box_b in boxes[i + 1:]
            if box_a.overlaps(box_b)]


@needs_reference
def test_sweep_plot_names_every_point_without_overlap_and_states_the_reference_spp(swept):
    """Every preset is named (in the legend, not beside its point), no two texts of the plot
    overlap, also when every preset lands on one spot (presets that resolve to equal settings
    do), and the error axis says which reference: two at the sweep's 16 spp."""
    import matplotlib.pyplot as plt

    from gipipe.io.pareto import read_pareto
    from gipipe.scoring.sweep import PLOT_METRICS, pareto_figure

    out, backend = swept
    points = [p for p in read_pareto(out / "pareto.csv") if p["metric"] in PLOT_METRICS]
    groups = {}
    for p in points:
        groups.setdefault((p["stage"], p["aov"], p["metric"]), []).append(p)
    assert groups
    for (stage, aov, metric), group in groups.items():
        ours = [p for p in group if p["backend"] == backend]
        one_spot = [dict(p, time_ms=ours[0]["time_ms"], error=ours[0]["error"])
                    if p["backend"] == backend else p for p in group]
        for drawn in (group, one_spot):
            fig = pareto_figure(stage, aov, metric, drawn, 16)
            fig.canvas.draw()
            labels = fig.axes[0].get_legend_handles_labels()[1]
            assert {f"{backend} {p['preset']}" for p in ours} <= set(labels)
            assert "reference, measured at 1, 4, 16 spp" in labels
            assert fig.axes[0].get_ylabel() == f"{metric} vs the mean of 2 references at 16 spp"
            assert not _overlapping_texts(fig)
            plt.close(fig)
    assert "converged" not in (out / "plots" / "wall_foot_ao_relmse.svg").read_text()


@needs_reference
def test_pareto_plot_shows_a_bake_beside_its_per_frame_cost(tmp_path):
    """A run with a one-off bake (bake_ms > 0 in metrics.csv) carries it into pareto.csv's
    points, and its plot draws a hollow marker at the bake's time, at the run's error, named in
    the legend with the bake's seconds; runs without a bake draw none."""
    import matplotlib.pyplot as plt

    from gipipe.scoring.sweep import PLOT_METRICS, duration_text, pareto_figure, pareto_points

    # wall_foot asks for AO: the backends with a low preset that produce it.
    backends = registered_backends(lambda b: "low" in b.presets and "ao" in b.effects)
    code = main(["score", str(STAGES / "wall_foot.usda"), "--backends", ",".join(backends),
                 "--preset", "low", "--resolution", "16x16", "--spp", "4", "--no-flip",
                 "--out", str(tmp_path)])
    assert code == 0
    rows = read_metrics(tmp_path / "metrics.csv")
    baked = {r["backend"]: r["bake_ms"] for r in rows if (r.get("bake_ms") or 0) > 0}
    assert baked, f"no backend of {backends} bakes"
    points = [p for p in pareto_points(rows) if p["metric"] in PLOT_METRICS and p["aov"] == "ao"]
    metric = points[0]["metric"]
    group = [p for p in points if p["metric"] == metric]
    assert {p["backend"]: p["bake_ms"] for p in group if p["bake_ms"]} == baked
    fig = pareto_figure("wall_foot", "ao", metric, group, 4)
    fig.canvas.draw()
    drawn = [line for line in fig.axes[0].get_lines() if line.get_gid() == "bake"]
    assert sorted(float(line.get_xdata()[0]) for line in drawn) == sorted(baked.values())
    labels = fig.axes[0].get_legend_handles_labels()[1]
    for backend, bake_ms in baked.items():
        assert f"{backend} low: one-off bake {duration_text(bake_ms)}" in labels
    assert not _overlapping_texts(fig)
    plt.close(fig)


@needs_reference
def test_sweep_of_a_shot_plots_flicker_as_the_third_quantity(tmp_path):
    """A shot's sweep: one Pareto point per run (the mean over frames) carrying the run's
    whole-shot flicker from metrics.csv, drawn as marker area in the plot; the reference's
    points have none."""
    import csv

    backend = _realtime_backends()[0]
    code = main(["sweep", str(STAGES / "hallway_walk.usda"), "--frames", "0:2", "--backends",
                 backend, "--resolution", "16x12", "--spp", "4", "--no-flip",
                 "--out", str(tmp_path)])
    assert code == 0
    with open(tmp_path / "pareto.csv") as handle:
        points = list(csv.DictReader(handle))
    flicker = {(r["backend"], r["preset"], r["aov"]): r["value"]
               for r in read_metrics(tmp_path / "metrics.csv")
               if r["frame"] == "shot" and r["metric"] == "flicker"}
    assert flicker and all(v > 0 for v in flicker.values())
    ours = [p for p in points if p["backend"] == backend]
    assert ours and len({(p["preset"], p["aov"], p["metric"]) for p in ours}) == len(ours)
    for p in ours:
        assert float(p["flicker"]) == flicker[backend, p["preset"], p["aov"]]
    assert {p["flicker"] for p in points if p["backend"] == "reference"} == {""}
    svg = (tmp_path / "plots" / "hallway_walk_ao_relmse.svg").read_text()
    assert 'id="flicker' in svg and "area ~ flicker" in svg


@needs_reference
def test_report_is_offline_and_every_image_exists(swept):
    import re

    out, _ = swept
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    data = (out / "report" / "data.js").read_text()
    # The page's scripts and styles, and every image and side file the summary names.
    sources = re.findall(r'(?:src|href)="([^"#][^"]*)"', page) + \
        re.findall(r'"((?:report/img|plots|wall_foot)/[^"]+\.(?:js|png|svg))"', data)
    assert len(sources) > 5
    for src in sources:
        if src.startswith("data:"):
            continue
        assert not re.match(r"[a-z]+:", src), src  # no URL scheme: nothing fetched
        assert (out / src).is_file(), src
    assert '"plots/wall_foot_ao_relmse.svg"' in data


@needs_reference
def test_a_bad_stage_is_one_line_exit_2_and_the_others_score_only_when_skipped(tmp_path,
                                                                              capsys):
    bad = tmp_path / "garbage.usda"
    bad.write_bytes(b"#usda 1.0\n(\n this is not usd \x00\xff")
    out = tmp_path / "out"
    args = ["score", str(bad), str(STAGES / "lone_plane.usda"), "--backends",
            _realtime_backends()[0], "--resolution", "16x16", "--spp", "2", "--out", str(out)]
    assert main(args) == 2   # refused before anything renders
    err = capsys.readouterr().err
    assert [line for line in err.splitlines() if "garbage.usda" in line]
    assert not out.exists()
    assert main(args + ["--skip-unavailable"]) == 0
    err = capsys.readouterr().err
    assert [line for line in err.splitlines() if "garbage.usda" in line and "skipped" in line]
    assert {r["stage"] for r in read_metrics(out / "metrics.csv")} == {"lone_plane"}


# --------------------------------------------------------------------------------------------
# Materials: diffuse-only backends against a materials=diffuse reference
# --------------------------------------------------------------------------------------------

SUN = """
def DistantLight "Sun"
{
    float inputs:angle = 0
    float inputs:intensity = 2
    float3 xformOp:rotateXYZ = (-40, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}
"""


def _panel_stage(usda, metallic: float, roughness: float, light: str = SUN):
    return usda(f"""
def Mesh "Panel" (prepend apiSchemas = ["MaterialBindingAPI"])
{{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-3, -3, 0), (3, -3, 0), (3, 3, 0), (-3, 3, 0)]
    uniform token subdivisionScheme = "none"
    rel material:binding = </World/Looks/Metal>
}}
def Scope "Looks"
{{
    def Material "Metal"
    {{
        token outputs:surface.connect = </World/Looks/Metal/Surface.outputs:surface>
        def Shader "Surface"
        {{
            uniform token info:id = "UsdPreviewSurface"
            color3f inputs:diffuseColor = (0.8, 0.8, 0.8)
            float inputs:metallic = {metallic}
            float inputs:roughness = {roughness}
            token outputs:surface
        }}
    }}
}}
{light}""")


def _direct_relmse(rows, backend):
    return next(r["value"] for r in rows if r["backend"] == backend and r["aov"] == "direct"
                and r["region"] == "all" and r["metric"] == "relmse")


@needs_reference
def test_diffuse_only_backends_are_scored_against_a_diffuse_reference(usda, tmp_path, cli,
                                                                      caplog):
    diffuse_only = registered_backends(lambda b: b.screen_space and b.shading == "diffuse"
                                       and "direct" in b.effects)[:1]
    assert diffuse_only, "no diffuse-only backend with a direct AOV"
    (backend,) = diffuse_only
    stage = _panel_stage(usda, metallic=1.0, roughness=0.3)
    common = ["--backends", backend, "--resolution", "16x16", "--spp", "16", "--no-flip"]
    caplog.set_level("INFO", logger="gipipe")
    code, _, _ = cli("score", stage, *common, "--out", tmp_path / "match")
    assert code == 0
    # each reference is labelled as itself in the log
    assert "stage/reference/default-diffuse: " in caplog.text
    assert "stage/reference/default: " in caplog.text
    matched = read_metrics(tmp_path / "match" / "metrics.csv")
    assert {r["reference_materials"] for r in matched if r["backend"] == backend} == {"diffuse"}
    assert {r["reference_materials"] for r in matched if r["backend"] == "reference-noise"} \
        == {"principled"}
    assert (tmp_path / "match" / "stage" / "reference" / "default-diffuse" / "aovs.exr").exists()
    code, _, _ = cli("score", stage, *common, "--reference-materials", "auto",
                     "--out", tmp_path / "auto")
    assert code == 0
    unmatched = read_metrics(tmp_path / "auto" / "metrics.csv")
    assert {r["reference_materials"] for r in unmatched if r["backend"] == backend} \
        == {"principled"}
    # The metal panel is what the Lambertian backend lacks: against the diffuse reference its
    # direct error is a small fraction of the error against the principled one.
    assert _direct_relmse(matched, backend) < 0.1 * _direct_relmse(unmatched, backend)
    from gipipe.scoring.report import build_report

    build_report(tmp_path / "match")   # the page shows each stage's notes from its data file
    assert "materials=diffuse reference" in (tmp_path / "match" / "report" / "data.js").read_text()


@needs_reference
def test_a_stage_without_glossy_materials_renders_one_reference(usda, tmp_path, cli):
    stage = _panel_stage(usda, metallic=0.0, roughness=0.9)
    # a backend that produces the lit stage's direct light (one that does not is refused)
    lit = registered_backends(lambda b: b.screen_space and "direct" in b.effects)[0]
    code, _, err = cli("score", stage, "--backends", lit, "--resolution", "8x8", "--spp", "4",
                       "--no-flip", "--out", tmp_path)
    assert code == 0, err
    assert {r["reference_materials"] for r in read_metrics(tmp_path / "metrics.csv")} \
        == {"diffuse"}
    assert not (tmp_path / "stage" / "reference" / "default-diffuse").exists()


@needs_reference
def test_an_ao_only_score_of_a_glossy_stage_renders_the_reference_and_its_twin_once(
        usda, tmp_path, monkeypatch):
    """AO reads no material: a metal panel without light (an AO-only plan) needs no
    materials=diffuse reference; the reference and its noise twin are rendered once each."""
    import gipipe.scoring.score

    real, renders = gipipe.scoring.score.render_scene, []

    def counting(scene, backend, preset="default", **kwargs):
        if backend == "reference":
            renders.append(preset)
        return real(scene, backend, preset, **kwargs)

    monkeypatch.setattr(gipipe.scoring.score, "render_scene", counting)
    stage = _panel_stage(usda, metallic=1.0, roughness=0.3, light="")
    assert load_stage(stage).effects.requested == {"ao"}
    code = main(["score", str(stage), "--backends", _realtime_backends()[0], "--resolution",
                 "8x8", "--spp", "2", "--no-flip", "--out", str(tmp_path)])
    assert code == 0
    assert renders == ["default", "default"]        # the reference and its twin (was 4)
    assert {r["reference_materials"] for r in read_metrics(tmp_path / "metrics.csv")} \
        == {"diffuse"}
    assert not (tmp_path / "stage" / "reference" / "default-diffuse").exists()


def test_unknown_reference_materials_is_one_line(usda, tmp_path, cli):
    code, _, err = cli("score", _panel_stage(usda, 1.0, 0.3), "--reference-materials", "shiny",
                       "--out", tmp_path)
    assert code == 2 and "--reference-materials" in err and "Traceback" not in err


@needs_reference
def test_two_rooms_scores_the_leak_of_every_backend_with_indirect_light(tmp_path):
    """stages/two_rooms.usda: no path reaches the right room, so the reference's own leak (the
    reference-noise row) is exactly 0 and the dark region is that room; every backend with an
    indirect AOV gets a leak row, one without none. A render with light planted in the dark
    room scores exactly that light."""
    from gipipe.backends.base import RenderResult
    from gipipe.render import read_result
    from gipipe.io.regions import read_regions
    from gipipe.scoring.score import leak_rows

    # The screen-space ones: cheap (the bake's lightmaps of these rooms take half a minute).
    indirect = registered_backends(lambda b: b.screen_space and "indirect" in b.effects)
    without = registered_backends(lambda b: b.screen_space and "indirect" not in b.effects)
    assert indirect and without
    out = tmp_path / "out"
    code = main(["score", str(STAGES / "two_rooms.usda"), "--backends",
                 ",".join(indirect + without[:1]), "--resolution", "16x12", "--spp", "8",
                 "--no-flip", "--out", str(out)])
    assert code in (0, 1)        # 1: some MSE not resolved at 8 spp
    rows = read_metrics(out / "metrics.csv")
    leak = {(r["backend"], r["metric"]): r for r in rows if r["region"] == M.DARK_REGION}
    assert {b for b, _ in leak} == set(indirect) | {NOISE_BACKEND}
    assert all(r["aov"] == "indirect" and np.isfinite(r["value"]) and r["value"] >= 0
               for r in leak.values())
    assert leak[(NOISE_BACKEND, "leak")]["value"] == 0.0
    assert leak[(NOISE_BACKEND, "leak_rel")]["value"] == 0.0

    reference = read_result(out / "two_rooms" / "reference" / "default")
    twin = read_result(out / "two_rooms" / NOISE_BACKEND / "default")
    mean = RenderResult.mean_of(reference, twin)
    surfaces = read_regions(out, "two_rooms")["surfaces"]
    dark, _ = M.dark_region(mean.aovs["direct"].data + mean.aovs["indirect"].data, surfaces)
    # The dark region is the right room (the image's right half: +x is to the right).
    assert not dark[:, :8].any() and dark[:, 9:].sum() >= 0.9 * surfaces[:, 9:].sum()
    planted = mean.aovs["indirect"].data.copy()
    planted[dark] += np.float32(0.125)
    found = {r["metric"]: r for r in leak_rows(planted, mean, surfaces)}
    assert found["leak"]["value"] == pytest.approx(0.125, rel=1e-6)
    assert found["leak"]["noise_band"] == 0.0       # both halves see the same dark room


def test_run_score_with_a_scheduler_and_no_executor_refuses_before_any_work(tmp_path):
    """`run_score` imports no executor: a caller naming a scheduler passes the one it wants
    (the CLI: `gipipe.distributed.run_on_cluster`), or nothing runs and nothing is written."""
    from gipipe.scoring.score import ScoreOptions, run_score

    out = tmp_path / "out"
    with pytest.raises(ValueError, match="executor"):
        run_score([STAGES / "wall_foot.usda"], ScoreOptions(out=out, scheduler="tcp://127.0.0.1:1"))
    assert not out.exists()
