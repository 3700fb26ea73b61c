"""`gipipe score --until-resolved`: the reference starts at 16 spp and doubles until every
ranked pair is decided; its verdicts agree with a high-spp run's; bad flags are one line."""
from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import gipipe  # noqa: F401
from gipipe.backends.registry import available_backends, get_backend
from gipipe.io.csv import read_metrics
from gipipe.scoring.score import (UNTIL_START_SPP, ScoreOptions, pair_decided, run_score)

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "stages" / "wall_foot.usda"      # AO only: every AO backend, a seconds-long bake
RESOLUTION = (16, 16)

pytestmark = pytest.mark.skipif("reference" not in available_backends(),
                                reason="the Mitsuba reference backend is not available")


def _ao_backends() -> tuple[str, ...]:
    names = tuple(n for n in sorted(available_backends())
                  if n != "reference" and "ao" in get_backend(n).effects)
    assert len(names) >= 2, f"fewer than two AO approximations registered: {names}"
    return names


def _verdicts(rows) -> dict:
    """Decided pairs -> "a<b" or "equivalent", keyed by the pair in name order."""
    found = {}
    for r in rows:
        if pair_decided(r):
            key = (r["aov"], r["region"], *sorted((r["a"], r["b"])))
            found[key] = f"{r['a']}<{r['b']}" if r["verdict"] == "a_better" else "equivalent"
    return found


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    base = tmp_path_factory.mktemp("until")
    mp.setenv("GIPIPE_CACHE", str(base / "cache"))
    try:
        common = dict(backends=_ao_backends(), resolution=RESOLUTION, flip=False, seed=0)
        until = run_score([STAGE], ScoreOptions(out=base / "until", until_resolved=True,
                                                **common))
        high = run_score([STAGE], ScoreOptions(out=base / "high", spp=2048, **common))
    finally:
        mp.undo()
    return base, until, high


def test_the_loop_doubles_the_spp_and_stops_once_every_pair_is_decided(runs):
    base, until, _ = runs
    assert until.exit_code == 0, until.failures
    (rounds,) = until.rounds.values()
    assert [r["spp"] for r in rounds] == [UNTIL_START_SPP << k for k in range(len(rounds))]
    assert rounds[-1]["stop"] == "decided" and rounds[-1]["open"] == 0
    assert all(r["open"] > 0 and r["stop"] is None for r in rounds[:-1])  # no round too many
    n = len(_ao_backends())
    assert rounds[-1]["pairs"] == n * (n - 1) // 2
    assert until.rankings and all(pair_decided(r) for r in until.rankings)
    # the cumulative reference time grows with each round, and the spp is recorded
    assert all(b["seconds"] > a["seconds"] for a, b in zip(rounds, rounds[1:]))
    spp = {r["reference_spp"] for r in read_metrics(base / "until" / "metrics.csv")}
    assert spp == {str(rounds[-1]["spp"])} or spp == {rounds[-1]["spp"]}
    # stopping early is the point: far fewer samples than the high-spp run
    assert rounds[-1]["spp"] <= 2048 // 4


def test_verdicts_match_a_high_spp_run_on_the_pairs_both_decide(runs):
    _, until, high = runs
    assert high.exit_code == 0, high.failures
    mine, theirs = _verdicts(until.rankings), _verdicts(high.rankings)
    both = set(mine) & set(theirs)
    assert len(both) >= len(mine) - 1, (mine, theirs)   # the high run decides them too
    assert {k: mine[k] for k in both} == {k: theirs[k] for k in both}


def test_the_time_budget_stops_the_loop_with_pairs_open(tmp_path, monkeypatch):
    monkeypatch.setenv("GIPIPE_CACHE", str(tmp_path / "cache"))
    gl = tuple(n for n in _ao_backends() if n != "bake")   # deterministic, fast
    summary = run_score([STAGE], ScoreOptions(out=tmp_path / "o", backends=gl,
                                              resolution=(8, 8), flip=False, seed=0,
                                              until_resolved=True, time_budget_s=1e-6))
    (rounds,) = summary.rounds.values()
    assert len(rounds) == 1 and rounds[0]["spp"] == UNTIL_START_SPP
    # at 8x8 and 16 spp a pair is still open (64 pixels are few), so the budget is what stops
    assert rounds[0]["open"] > 0 and rounds[0]["stop"] == "time budget 1e-06 s", rounds


def _small_runs(tmp_path, allocation: str):
    gl = tuple(n for n in _ao_backends() if n != "bake")   # deterministic, fast
    # 8x8 from 4 spp: ssao and ssdo nearly tie, so the loop goes on for a few rounds
    return run_score([STAGE], ScoreOptions(out=tmp_path / allocation, backends=gl,
                                           resolution=(8, 8), flip=False, seed=0, spp=4,
                                           until_resolved=True, allocation=allocation))


def test_adaptive_rounds_spend_their_samples_where_the_open_pairs_differ(tmp_path,
                                                                          monkeypatch):
    """After the whole-frame pilot, each round adds as many samples as all before it (the
    ladder of the whole-frame loop), spread over pixels by the open pairs' weights and
    recorded (allocations and pixel batches under DIR/_jobs); the verdicts are the
    whole-frame loop's."""
    monkeypatch.setenv("GIPIPE_CACHE", str(tmp_path / "cache"))
    adaptive = _small_runs(tmp_path, "adaptive")
    whole = _small_runs(tmp_path, "whole-frame")
    assert adaptive.exit_code == whole.exit_code == 0
    (rounds,) = adaptive.rounds.values()
    assert len(rounds) >= 2 and rounds[-1]["stop"] == "decided", rounds
    assert [r["spp"] for r in rounds] == [4 << k for k in range(len(rounds))]
    pixels = 8 * 8
    for k, found in enumerate(rounds[1:]):
        assert found["allocation"] == "adaptive"
        assert found["batch_samples"] == {"ao": (4 << k) * pixels}    # the ladder's budget
        assert found["estimate_samples"] == {"ao": 4 * ((2 << k) - 1) * pixels}  # no pilot
        # the surfaces are two rows of the 8x8 frame: the rest keeps the floor
        assert found["batch_pixels_over_floor"]["ao"] < pixels // 2
        assert found["batch_max_spp"]["ao"] > 4 * (4 << k)
    folder = tmp_path / "adaptive" / "_jobs" / STAGE.stem / "reference"
    assert len(list(folder.glob("default.alloc-*.json"))) == len(rounds) - 1
    assert len(list(folder.glob("pixels-*.json"))) == 2 * (len(rounds) - 1)
    assert _verdicts(adaptive.rankings) == _verdicts(whole.rankings)
    (ladder,) = whole.rounds.values()
    assert all(r["allocation"] == "whole-frame" and "batch_samples" not in r for r in ladder)
    assert not list((tmp_path / "whole-frame" / "_jobs").rglob("pixels-*.json"))


def _until_command(out: Path) -> list[str]:
    return [sys.executable, "-m", "gipipe", "score", str(STAGE), "--resolution", "32x32",
            "--backends", ",".join(_ao_backends()), "--no-flip", "--seed", "0",
            "--until-resolved", "--out", str(out)]


def _rows_but_timings(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return [{k: v for k, v in row.items() if k not in ("time_ms", "bake_ms")}
                for row in csv.DictReader(handle)]


def test_a_killed_run_resumes_from_its_recorded_batches(tmp_path):
    """kill -9 after the first round is recorded, rerun: the rerun starts at the second round,
    traces no recorded batch again, and writes what an uninterrupted run writes."""
    # No reference cache: whatever the rerun does not trace comes from the batch records.
    env = {**os.environ, "GIPIPE_CACHE": "off", "PYTHONPATH": str(ROOT)}
    whole = subprocess.run(_until_command(tmp_path / "whole"), env=env, capture_output=True,
                           text=True, timeout=900)
    assert whole.returncode == 0, whole.stderr[-3000:]
    out = tmp_path / "killed"
    folder = out / "_jobs" / STAGE.stem / "reference"
    rounds = folder / "default.rounds.json"
    run = subprocess.Popen(_until_command(out), env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    while run.poll() is None and not rounds.exists():
        time.sleep(0.005)
    if run.poll() is None:
        os.kill(run.pid, signal.SIGKILL)
    assert run.wait() == -signal.SIGKILL, "the run finished before it could be killed"
    batches = {p: p.stat().st_mtime_ns for pattern in ("batch-*.json", "pixels-*.json",
                                                       "default.alloc-*.json")
               for p in folder.glob(pattern)}
    assert len(batches) >= 2, batches          # the first round's two references at least
    resumed = subprocess.run(_until_command(out), env=env, capture_output=True, text=True,
                             timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"resumed at {2 * UNTIL_START_SPP} spp after 1 recorded round(s)" in resumed.stderr
    # A batch record is written only when its batch is traced (an allocation when computed).
    assert {p: p.stat().st_mtime_ns for p in batches} == batches
    assert (out / "rankings.csv").read_text() == (tmp_path / "whole" / "rankings.csv").read_text()
    assert _rows_but_timings(out / "metrics.csv") == \
        _rows_but_timings(tmp_path / "whole" / "metrics.csv")


@pytest.mark.parametrize("flags, needle", [
    (["--until-resolved", "--time-budget", "-1"], "--time-budget"),
    (["--until-resolved", "--time-budget", "nan"], "--time-budget"),
    (["--until-resolved", "--time-budget", "0"], "--time-budget"),
    (["--time-budget", "10"], "--until-resolved"),
    (["--until-resolved", "--backends", "ONE"], "two approximations"),
    (["--until-resolved", "--backends", "ONE,reference"], "two approximations"),
    (["--until-resolved", "--backends", "ONE,ONE"], "two approximations"),
    (["--until-resolved", "--backends", "ONE,no_such_backend"], "no_such_backend"),
    (["--allocation", "adaptive"], "--until-resolved"),
    (["--until-resolved", "--allocation", "some"], "--allocation"),
])
def test_bad_until_resolved_flags_are_one_line_and_exit_2(cli, tmp_path, flags, needle):
    one = _ao_backends()[0]
    flags = [f.replace("ONE", one) for f in flags]
    code, out, err = cli("score", STAGE, "--resolution", "8x8", "--out", tmp_path / "o", *flags)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], (code, out, err)
    assert "Traceback" not in err and not (tmp_path / "o" / "metrics.csv").exists()


def test_sweep_runs_the_loop_over_every_preset(tmp_path, monkeypatch):
    from gipipe.scoring.sweep import run_sweep

    monkeypatch.setenv("GIPIPE_CACHE", str(tmp_path / "cache"))
    gl = tuple(n for n in _ao_backends() if n != "bake")   # deterministic, fast
    result = run_sweep([STAGE], ScoreOptions(out=tmp_path / "o", backends=gl, resolution=(8, 8),
                                             flip=False, seed=0, spp=16, until_resolved=True))
    assert result.score.exit_code == 0, result.score.failures
    (rounds,) = result.score.rounds.values()
    assert rounds[-1]["stop"] is not None and rounds[0]["spp"] == 16
    ranked = {(r["a"], r["a_preset"]) for r in result.score.rankings} | \
        {(r["b"], r["b_preset"]) for r in result.score.rankings}
    presets = {(n, p) for n in gl for p in get_backend(n).presets}
    assert presets <= ranked                    # every preset of every backend is ranked
    ladder = {r["preset"] for r in read_metrics(tmp_path / "o" / "metrics.csv")
              if r["backend"] == "reference"}
    assert {"spp1", "spp4"} <= ladder and result.pareto_csv.exists()


def test_sweep_refuses_a_time_budget_without_until_resolved(cli, tmp_path):
    code, out, err = cli("sweep", STAGE, "--resolution", "8x8", "--time-budget", "5",
                         "--out", tmp_path / "o")
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "--until-resolved" in lines[0], (code, out, err)
