"""Exit codes CI can trust, and progress a CI log shows.

Every request ``score`` / ``sweep`` / ``render`` cannot honour (an unknown backend or preset, a
backend named in --backends that produces none of the stage's effects, a stage that does not
load) is refused before anything renders: exit 2, one line naming it, no output folder. With
--skip-unavailable those requests are left out and listed in the summary. ``report`` refuses a
folder without metric rows. Without a terminal a long command prints a progress line every
``GIPIPE_PROGRESS_INTERVAL`` seconds, and the AO definition every reference render states is
printed once per run.

The backends come from the registry: the AO stage ``wall_foot`` is scored with backends that
produce AO, refused with those that do not.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import pytest

from gipipe.backends.registry import available_backends
from gipipe.scene.effects import AO_DEFINITION
from gipipe.io.csv import read_metrics, write_metrics

from conftest import registered_backends

ROOT = Path(__file__).resolve().parents[1]
WALL_FOOT = ROOT / "stages" / "wall_foot.usda"     # asks for AO alone
LONE_PLANE = ROOT / "stages" / "lone_plane.usda"   # asks for AO alone
WALK = ROOT / "stages" / "hallway_walk.usda"       # a shot
# A refusal must come before any render: loading the stage and the registry takes well under a
# second here, a reference render of the stage several; the limit leaves room for a loaded CI
# machine without letting a render through unseen (the output folder check is the sharp one).
REFUSAL_S = 20.0

needs_reference = pytest.mark.skipif("reference" not in available_backends(),
                                     reason="the Mitsuba reference backend is unavailable")


def _ao_backends() -> list[str]:
    names = registered_backends(lambda b: "ao" in b.effects and b.name != "reference")
    assert names, f"no AO backend registered: {sorted(available_backends())}"
    return names


def _not_ao_backends() -> list[str]:
    return registered_backends(lambda b: "ao" not in b.effects)


@pytest.fixture
def refused(cli, caplog):
    """``refused(out, *args)``: run the command; check exit 2, one line, nothing written to
    ``out`` and no render's log line (a backend logs what it ran); return the line."""
    caplog.set_level(logging.INFO, logger="gipipe")

    def run(out: Path, *args) -> str:
        caplog.clear()
        started = time.perf_counter()
        code, stdout, err = cli(*args, "--out", out)
        seconds = time.perf_counter() - started
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1, (code, stdout, err)
        assert "Traceback" not in err and lines[0].startswith("gipipe: error: ")
        assert not out.exists(), sorted(p.name for p in out.rglob("*"))   # nothing rendered
        assert not caplog.records, caplog.text
        assert seconds < REFUSAL_S, seconds
        return lines[0]
    return run


# --------------------------------------------------------------------------------------------
# score / sweep / render: refused before rendering
# --------------------------------------------------------------------------------------------

def test_an_unknown_preset_of_a_named_backend_is_refused(refused, tmp_path):
    backend = _ao_backends()[0]
    line = refused(tmp_path / "out", "score", WALL_FOOT, "--backends", backend,
                    "--preset", "nope")
    assert backend in line and "'nope'" in line and "default" in line   # it lists the presets


def test_a_preset_no_default_backend_has_is_refused(refused, tmp_path):
    line = refused(tmp_path / "out", "score", WALL_FOOT, "--preset", "nope")
    assert "--preset 'nope'" in line


def test_an_unknown_backend_is_refused_before_the_reference_renders(refused, tmp_path):
    for command in ("score", "sweep"):
        line = refused(tmp_path / command, command, WALL_FOOT, "--backends",
                        f"{_ao_backends()[0]},nope")
        assert "'nope'" in line and "available:" in line


def test_the_reference_as_a_named_backend_is_refused(refused, tmp_path):
    line = refused(tmp_path / "out", "score", WALL_FOOT, "--backends",
                   f"reference,{_ao_backends()[0]}")
    assert "--backends reference" in line


def test_a_named_backend_without_the_stages_effects_is_refused(refused, tmp_path):
    others = _not_ao_backends()
    if not others:
        pytest.skip("every registered backend produces AO")
    for command in ("score", "sweep"):
        line = refused(tmp_path / command, command, WALL_FOOT, "--backends",
                        f"{_ao_backends()[0]},{others[0]}")
        assert str(WALL_FOOT) in line and f"backend {others[0]} produces none" in line


def test_render_refuses_a_backend_without_the_stages_effects_before_rendering(refused, tmp_path):
    others = _not_ao_backends()
    if not others:
        pytest.skip("every registered backend produces AO")
    line = refused(tmp_path / "out", "render", WALL_FOOT, "--backend", others[0],
                    "--resolution", "8x8")
    assert str(WALL_FOOT) in line and "produces none" in line


def test_a_missing_or_broken_stage_is_refused_and_leaves_no_metrics_csv(refused, tmp_path):
    missing = tmp_path / "missing.usda"
    line = refused(tmp_path / "out", "score", missing)
    assert str(missing) in line
    garbage = tmp_path / "garbage.usda"
    garbage.write_bytes(b"#usda 1.0\n(\n this is not usd \x00\xff")
    # a good stage first: the bad one still stops the batch before the good one renders
    line = refused(tmp_path / "out", "score", WALL_FOOT, garbage, "--backends",
                    _ao_backends()[0])
    assert str(garbage) in line
    refused(tmp_path / "out", "sweep", WALL_FOOT, missing)
    refused(tmp_path / "out", "render", missing, "--backend", _ao_backends()[0])


def test_a_bad_progress_interval_is_refused(refused, tmp_path, monkeypatch):
    monkeypatch.setenv("GIPIPE_PROGRESS_INTERVAL", "soon")
    line = refused(tmp_path / "out", "score", WALL_FOOT, "--backends", _ao_backends()[0])
    assert "GIPIPE_PROGRESS_INTERVAL" in line


def test_report_refuses_a_folder_without_metric_rows(cli, tmp_path):
    code, _, err = cli("report", tmp_path)
    assert code == 2 and err.count("\n") == 1 and "metrics.csv" in err, err
    write_metrics(tmp_path / "metrics.csv", [])
    code, _, err = cli("report", tmp_path)
    assert code == 2 and err.count("\n") == 1 and "no metric rows" in err, err
    assert not (tmp_path / "report.html").exists()


# --------------------------------------------------------------------------------------------
# --skip-unavailable: left out and listed
# --------------------------------------------------------------------------------------------

@needs_reference
def test_skip_unavailable_scores_the_rest_and_lists_what_it_left_out(cli, refused, tmp_path):
    backend = _ao_backends()[0]
    others = _not_ao_backends()[:1]
    missing = tmp_path / "missing.usda"
    out = tmp_path / "out"
    code, _, err = cli("score", WALL_FOOT, missing, "--backends",
                       ",".join([backend, "nope", *others]), "--resolution", "8x8", "--spp",
                       "2", "--no-flip", "--skip-unavailable", "--out", out)
    assert code == 0, err
    skips = [line for line in err.splitlines() if line.startswith("skipped (--skip-unavailable)")]
    assert len(skips) == 2 + len(others), err
    assert any("'nope'" in s for s in skips) and any(str(missing) in s for s in skips)
    assert all(any(f"backend {o} produces none" in s for s in skips) for o in others)
    rows = read_metrics(out / "metrics.csv")
    assert {r["stage"] for r in rows} == {"wall_foot"}
    assert {r["backend"] for r in rows} == {backend, "reference-noise"}
    # nothing left to score is still refused
    refused(tmp_path / "none", "score", missing, "--skip-unavailable")


# --------------------------------------------------------------------------------------------
# Progress without a terminal; constant text once per run
# --------------------------------------------------------------------------------------------

@needs_reference
def test_a_score_without_a_terminal_logs_progress_and_the_ao_definition_once(cli, tmp_path,
                                                                           monkeypatch, caplog):
    """The default backends on two AO stages (four reference renders, each stating the AO
    definition): progress lines with jobs done / total, elapsed and remaining; the definition
    once; each default backend that produces no AO left out with one line per stage."""
    monkeypatch.setenv("GIPIPE_PROGRESS_INTERVAL", "0.05")
    caplog.set_level(logging.INFO, logger="gipipe")   # under pytest the log lines land here
    code, _, err = cli("score", WALL_FOOT, LONE_PLANE, "--resolution", "8x8", "--spp", "2",
                       "--no-flip", "--out", tmp_path / "out")
    assert code == 0, err
    progress = [line for line in err.splitlines() if line.startswith("gipipe: progress: ")]
    assert len(progress) >= 3, err
    assert any("/2 stages" in line and "/" in line.split(";")[1] and " jobs" in line
               for line in progress), progress
    assert all("elapsed " in line for line in progress)
    assert any(" left" in line for line in progress), progress
    assert progress[-1].endswith("done"), progress[-1]
    logged = caplog.text + err
    assert logged.count(AO_DEFINITION) == 1, logged
    assert logged.count("the AO definition above") >= 1
    for other in _not_ao_backends():
        assert logged.count(f"backend {other} produces none") == 2, logged   # once per stage


def test_a_shot_render_without_a_terminal_logs_progress_per_frame(cli, tmp_path, monkeypatch):
    backend = registered_backends(lambda b: b.screen_space)[0]
    monkeypatch.setenv("GIPIPE_PROGRESS_INTERVAL", "0.01")
    code, _, err = cli("render", WALK, "--backend", backend, "--frames", "0:2",
                       "--resolution", "8x8", "--out", tmp_path / "out")
    assert code == 0, err
    progress = [line for line in err.splitlines() if line.startswith("gipipe: progress: ")]
    assert progress and progress[-1].startswith(f"gipipe: progress: render {WALK.name} "
                                                f"{backend}/default 3/3 frames"), err


@needs_reference
def test_tune_without_a_terminal_logs_the_settings_scored(cli, tmp_path, monkeypatch):
    tunable = registered_backends(lambda b: any(d.tune is not None for d in
                                                b.Settings.declarations().values()))
    if not tunable:
        pytest.skip("no backend declares tuned settings")
    backend = tunable[0]
    monkeypatch.setenv("GIPIPE_PROGRESS_INTERVAL", "0.05")
    code, _, err = cli("tune", WALL_FOOT, "--backend", backend, "--max-evals", "2",
                       "--resolution", "8x8", "--spp", "2", "--out", tmp_path / "out")
    assert code == 0, err
    progress = [line for line in err.splitlines() if line.startswith("gipipe: progress: ")]
    assert any(f"tune {backend} 2/2 settings" in line for line in progress), err


def test_the_estimate_extrapolates_the_fraction_done():
    """One of two stages done and half of the second's jobs: three quarters done, so the time
    left is a third of the time elapsed; nothing done yet: no estimate."""
    from gipipe.progress import LineProgress, LineTask, clock

    stages, jobs = LineTask("score", 2, 1, "stages"), LineTask("b: gtao", 6, 3, "jobs")
    assert LineProgress.fraction([stages, jobs]) == pytest.approx(0.75)
    assert LineProgress.fraction([LineTask("score", 2, 0), LineTask("a: ref", None)]) == 0
    assert LineProgress.fraction([LineTask("score", 2, 2), LineTask("b", 6, 3)]) == 1
    assert LineProgress.fraction([]) is None
    assert (clock(7), clock(130), clock(3723)) == ("0:07", "2:10", "1:02:03")
