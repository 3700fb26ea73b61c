"""Preset files (``--preset FILE.toml``) and ``gipipe tune``.

The tuning test searches cheaply (the grid fields only, 32x32, a 64-spp reference) and judges
the tuned preset with ``gipipe score``'s own rankings.csv (the paired test, Sidak over every
pair) against every built-in preset of the same or lower cost: none may be decided better.
"""
from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, registered_backends

CORNELL = ROOT / "stages" / "cornell_box.usda"
HALLWAY = ROOT / "stages" / "hallway.usda"
WALK = ROOT / "stages" / "hallway_walk.usda"      # a shot: the camera walks for 16 frames


def _tunable(backend) -> bool:
    return any(d.tune is not None for d in backend.Settings.declarations().values())


TUNABLE = registered_backends(_tunable)


def assert_refused(result, *needles):
    code, out, err = result
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, (code, out, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err + out
    for needle in needles:
        assert str(needle) in lines[0], (needle, lines[0])
    return lines[0]


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


# --------------------------------------------------------------------------------------------
# Preset files
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", registered_backends())
def test_every_built_in_preset_round_trips_through_a_preset_file(name, tmp_path):
    from gipipe.backends.registry import get_backend
    from gipipe.presets import load_preset_file, write_preset_file

    backend = get_backend(name)
    for preset, values in backend.presets.items():
        path = write_preset_file(tmp_path / f"my-{preset}.toml", name, values, ["a comment"])
        loaded = load_preset_file(path, name)
        assert loaded.label == f"my-{preset}"
        assert backend.Settings.from_dict(loaded.values) == backend.Settings.from_dict(values)


def test_a_preset_file_renders_what_the_same_built_in_preset_renders(tmp_path, cli):
    """The file holding gtao's ``low`` values gives its image bit for bit, under the stem."""
    from gipipe.backends.registry import get_backend
    from gipipe.io.exr import read_layers
    from gipipe.presets import write_preset_file

    path = write_preset_file(tmp_path / "my-low.toml", "gtao", get_backend("gtao").presets["low"])
    for preset in ("low", path):
        code, out, err = cli("render", CORNELL, "--backend", "gtao", "--preset", preset,
                             "--resolution", "24x24", "--out", tmp_path / "out")
        assert code == 0, err
    built_in, _ = read_layers(tmp_path / "out" / "cornell_box" / "gtao" / "low" / "aovs.exr")
    from_file, meta = read_layers(tmp_path / "out" / "cornell_box" / "gtao" / "my-low" /
                                  "aovs.exr")
    assert meta["gipipe:preset"] == "my-low"
    np.testing.assert_array_equal(from_file["ao"], built_in["ao"])


def test_score_with_a_preset_file_labels_its_rows_with_the_stem(tmp_path, cli):
    from gipipe.presets import write_preset_file

    path = write_preset_file(tmp_path / "wide.toml", "gtao", {"slices": 4, "steps": 2})
    code, out, err = cli("score", CORNELL, "--preset", path, "--resolution", "16x16",
                         "--spp", "4", "--no-flip", "--out", tmp_path / "out")
    assert code == 0, err
    from gipipe.io.csv import read_metrics

    rows = [r for r in read_metrics(tmp_path / "out" / "metrics.csv")
            if r["backend"] not in ("reference", "reference-noise")]
    assert rows and {(r["backend"], r["preset"]) for r in rows} == {("gtao", "wide")}
    assert '"slices": 4' in rows[0]["settings"] and '"steps": 2' in rows[0]["settings"]


BAD_FILES = {
    "bad_toml": ('backend = "gtao"\n[settings\nslices = 2\n', "not valid TOML"),
    "no_backend": ("[settings]\nslices = 2\n", "no backend"),
    "unknown_backend": ('backend = "nope"\n', "unknown backend 'nope'"),
    "another_backend": ('backend = "ssao"\n[settings]\nsamples = 8\n', "not of gtao"),
    "unknown_key": ('backend = "gtao"\nquality = "high"\n', "unknown key(s) quality"),
    "settings_not_a_table": ('backend = "gtao"\nsettings = 3\n', "[settings] table"),
    "unknown_setting": ('backend = "gtao"\n[settings]\nslicez = 2\n', "slicez"),
    "out_of_range": ('backend = "gtao"\n[settings]\nslices = 99\n', "slices=99"),
    "wrong_type": ('backend = "gtao"\n[settings]\nslices = "many"\n', "slices"),
    "not_finite": ('backend = "gtao"\n[settings]\nfalloff_range = nan\n', "finite"),
    "built_in_name": ('backend = "gtao"\n[settings]\nslices = 2\n', "rename the file"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_a_bad_preset_file_is_one_line_naming_it(case, tmp_path, cli):
    text, needle = BAD_FILES[case]
    path = tmp_path / ("high.toml" if case == "built_in_name" else f"{case}.toml")
    path.write_text(text)
    assert_refused(cli("render", CORNELL, "--backend", "gtao", "--preset", path,
                       "--resolution", "8x8", "--out", tmp_path / "out"), path, needle)


def test_preset_file_errors_in_score_and_sweep(tmp_path, cli):
    missing = tmp_path / "missing.toml"
    assert_refused(cli("score", CORNELL, "--preset", missing, "--out", tmp_path / "o"),
                   missing, "not found")
    other = tmp_path / "other.toml"
    other.write_text('backend = "ssao"\n[settings]\nsamples = 8\n')
    assert_refused(cli("score", CORNELL, "--backends", "gtao", "--preset", other,
                       "--out", tmp_path / "o"), other, "leaves out")
    assert_refused(cli("sweep", CORNELL, "--backends", "gtao", "--preset", other,
                       "--out", tmp_path / "o"), other, "leaves out")
    assert_refused(cli("sweep", CORNELL, "--preset", "high", "--out", tmp_path / "o"),
                   "--preset high")


# --------------------------------------------------------------------------------------------
# gipipe tune
# --------------------------------------------------------------------------------------------

def test_neighbours_step_to_the_next_values_and_half_way():
    from gipipe.scoring.tune import Knob

    slices = Knob("slices", (1, 2, 3, 5, 9))
    assert slices.neighbours(3) == [2, 5]
    assert slices.neighbours(9, halve=True) == [7]
    assert slices.neighbours(4) == [3, 5]          # off the grid (a preset's value)
    fade = Knob("falloff_range", (0.0, 0.3, 0.6))
    assert fade.neighbours(0.0) == [0.3]
    assert fade.neighbours(0.3, halve=True) == [0.15, 0.45]
    assert Knob("method", ("sphere", "hemisphere")).neighbours("sphere") == ["hemisphere"]


def test_every_tunable_backend_declares_values_its_settings_accept():
    from gipipe.backends.registry import get_backend
    from gipipe.scoring.tune import search_space

    for name in TUNABLE:
        settings = get_backend(name).Settings
        for knob in search_space(name).values():
            assert len(knob.values) >= 2, (name, knob)
            for value in knob.values:
                settings.from_dict({knob.name: value})


def test_the_search_space_is_what_the_settings_declare():
    """Every field declared with ``tune=`` is a knob with those values, ``cost=True`` ones are
    the grid's and come first; nothing else is tuned."""
    from gipipe.backends.registry import get_backend
    from gipipe.scoring.tune import search_space

    assert TUNABLE
    for name in TUNABLE:
        declared = {n: d for n, d in get_backend(name).Settings.declarations().items()
                    if d.tune is not None}
        knobs = search_space(name)
        assert set(knobs) == set(declared), name
        for knob in knobs.values():
            assert (knob.values, knob.grid) == (declared[knob.name].tune,
                                                declared[knob.name].cost), (name, knob)
        grid = [k.grid for k in knobs.values()]
        assert any(grid) and grid == sorted(grid, reverse=True), (name, list(knobs))


@pytest.mark.parametrize("args, needle", [
    (("--backend", "nope"), "unknown backend 'nope'"),
    (("--backend", "reference"), "Monte Carlo"),
    (("--backend", "raster"), "without AO"),
    (("--backend", "gtao", "--budget-ms", "0"), "--budget-ms 0"),
    (("--backend", "gtao", "--budget-ms", "nan"), "--budget-ms nan"),
    (("--backend", "gtao", "--fields", "slices,bogus"), "bogus"),
    (("--backend", "gtao", "--fields", ","), "--fields"),
    (("--backend", "gtao", "--fields", "radius"), "radius"),
    (("--backend", "gtao", "--max-evals", "0"), "--max-evals 0"),
    (("--backend", "gtao", "--spp", "0"), "--spp 0"),
    (("--backend", "gtao", "--resolution", "big"), "--resolution"),
    (("--backend", "gtao", "--check", CORNELL), "also a tuning stage"),
    (("--backend", "gtao", "--max-flicker", "0"), "--max-flicker 0"),
    (("--backend", "gtao", "--max-flicker", "nan"), "--max-flicker nan"),
    (("--backend", "gtao", "--max-flicker", "0.1"), "no tuning stage is a shot"),
    (("--backend", "gtao", "--frames", "3:1"), "--frames '3:1'"),
    ((CORNELL, "--backend", "gtao"), "given twice"),
])
def test_bad_tune_flags_are_one_line(args, needle, tmp_path, cli):
    assert_refused(cli("tune", CORNELL, *args, "--out", tmp_path / "o"), needle)


def test_tune_names_a_missing_stage_and_a_stage_without_ao(tmp_path, cli, usda):
    missing = tmp_path / "nowhere.usda"
    assert_refused(cli("tune", missing, "--backend", "gtao", "--out", tmp_path / "o"), missing)
    direct_only = usda("""
def Mesh "Floor"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)]
}
def DistantLight "Sun"
{
    float inputs:intensity = 1
}
def RenderSettings "Settings"
{
    custom uniform token[] gipipe:effects = ["direct"]
}
""", name="direct_only.usda")
    assert_refused(cli("tune", direct_only, "--backend", "gtao", "--fields", "slices",
                       "--resolution", "8x8", "--spp", "1", "--out", tmp_path / "o"),
                   direct_only, "asks for no AO")


def test_a_budget_no_setting_meets_is_one_line(tmp_path, cli):
    assert_refused(cli("tune", CORNELL, "--backend", "gtao", "--fields", "slices",
                       "--budget-ms", "1e-9", "--resolution", "16x16", "--spp", "4",
                       "--out", tmp_path / "o"), "no setting is that fast")


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """Each tunable backend tuned cheaply on the Cornell box: every tuned field (so the built-in
    presets seed the search, which --fields would leave out where they change other fields),
    at most 30 settings."""
    from gipipe.scoring.tune import TuneOptions, run_tune

    results = {}
    for name in TUNABLE:
        out = tmp_path_factory.mktemp(f"tune-{name}")
        results[name] = run_tune([CORNELL], TuneOptions(
            out=out, backend=name, max_evals=30, resolution=(32, 32), spp=64))
    return results


@pytest.mark.slow
@pytest.mark.parametrize("name", TUNABLE)
def test_tuned_preset_is_as_good_as_every_built_in_one_of_its_cost(name, tuned):
    """rankings.csv (score's own paired test) decides no built-in preset of the same or lower
    time per frame better than the tuned one (by more than its practical tolerance)."""
    result = tuned[name]
    out = result.preset_file.parent
    label = result.preset_file.stem
    times = {r["preset"]: float(r["time_ms"]) for r in read_csv(out / "metrics.csv")
             if r["backend"] == name and r["aov"] == "ao" and r["region"] == "surfaces"
             and r["metric"] == "mse_debiased"}
    assert label in times and len(times) == len(result.ladder)
    pairs = [r for r in read_csv(out / "rankings.csv")
             if r["aov"] == "ao" and r["region"] == "surfaces" and label in (r["a_preset"],
                                                                             r["b_preset"])]
    assert len(pairs) == len(times) - 1
    beaten = [r["a_preset"] for r in pairs if r["b_preset"] == label and r["verdict"] == "a_better"
              and r["equivalent"] == "false" and times[r["a_preset"]] <= times[label]]
    assert not beaten, f"{name}: built-in presets decided better at no more cost: {beaten}"


@pytest.mark.slow
@pytest.mark.parametrize("name", TUNABLE)
def test_tune_csv_moves_only_on_decided_improvements(name, tuned):
    result = tuned[name]
    rows = read_csv(result.tune_csv)
    assert len(rows) == len(result.trials) and sum(r["chosen"] == "true" for r in rows) == 1
    for row in rows:
        if row["verdict"] in ("better", "worse", "tie", "equivalent"):
            decided = abs(float(row["z"])) > float(row["z_threshold"])
            equivalent = row["equivalent"] == "true"
            assert equivalent == (row["verdict"] == "equivalent"), row
            assert (decided and not equivalent) == (row["verdict"] in ("better", "worse")), row
            if row["verdict"] in ("better", "worse"):
                assert (float(row["delta"]) < 0) == (row["verdict"] == "better"), row
    chosen = next(r for r in rows if r["chosen"] == "true")
    assert chosen["verdict"] in ("start", "better")
    assert math.isclose(float(chosen["error"]), result.tuned.error)


@pytest.mark.slow
def test_score_with_the_tuned_file_reproduces_its_error(tuned, tmp_path, cli):
    """What ``gipipe tune`` wrote is what ``gipipe score --preset FILE`` scores (the renders
    are deterministic, the reference is the cached one)."""
    result = tuned[TUNABLE[0]]
    code, out, err = cli("score", CORNELL, "--preset", result.preset_file,
                         "--resolution", "32x32", "--spp", "64", "--no-flip",
                         "--out", tmp_path / "score")
    assert code == 0, err
    row = next(r for r in read_csv(tmp_path / "score" / "metrics.csv")
               if r["preset"] == result.preset_file.stem and r["aov"] == "ao"
               and r["region"] == "surfaces" and r["metric"] == "mse_debiased")
    assert math.isclose(float(row["value"]), result.tuned.error, rel_tol=1e-9)


@pytest.mark.slow
def test_check_scores_the_tuned_preset_on_held_out_stages_and_a_rerun_resumes(tmp_path):
    from gipipe.scoring.tune import TuneOptions, print_tune, run_tune

    options = TuneOptions(out=tmp_path, backend="gtao", fields=("slices",), max_evals=8,
                          resolution=(24, 24), spp=16, check=(HALLWAY,))
    result = run_tune([CORNELL], options)
    first = result.tune_csv.read_text()
    records = sorted((tmp_path / "trials" / "_jobs").rglob("*.json"))
    stamps = [p.stat().st_mtime_ns for p in records]
    again = run_tune([CORNELL], options)           # resumes: every job is recorded
    assert again.tune_csv.read_text() == first
    assert [p.stat().st_mtime_ns for p in records] == stamps
    sets = {r["stages"]: r for r in result.ladder if r["preset"] == "gtao-tuned"}
    assert set(sets) == {"tune", "check"}
    assert sets["check"]["stage_names"] == "hallway"
    assert all(np.isfinite(sets[s]["error"]) for s in sets)
    from rich.console import Console

    console = Console(record=True, width=200)
    print_tune(result, console)
    text = console.export_text()
    assert "tuning stages (cornell_box)" in text and "held-out stages (hallway)" in text


def test_sweep_places_a_preset_file_beside_the_built_in_ladder(tmp_path, cli):
    from gipipe.backends.registry import get_backend
    from gipipe.presets import write_preset_file

    path = write_preset_file(tmp_path / "mine.toml", "gtao", {"slices": 2, "steps": 3})
    code, out, err = cli("sweep", CORNELL, "--backends", "gtao", "--preset", path,
                         "--resolution", "16x16", "--spp", "4", "--no-flip",
                         "--out", tmp_path / "sweep")
    assert code == 0, err
    presets = {r["preset"] for r in read_csv(tmp_path / "sweep" / "pareto.csv")
               if r["backend"] == "gtao"}
    assert presets == set(get_backend("gtao").presets) | {"mine"}


def test_tune_command_writes_a_preset_file_and_prints_its_tables(tmp_path, cli):
    code, out, err = cli("tune", CORNELL, "--backend", "gtao", "--fields", "slices",
                         "--max-evals", "3", "--resolution", "16x16", "--spp", "4",
                         "--out", tmp_path / "o")
    assert code == 0, err
    preset = tmp_path / "o" / "gtao-tuned.toml"
    assert f"tuned preset: {preset}" in " ".join(out.split())
    assert "'tie': within the reference's noise" in " ".join(out.split())
    from gipipe.presets import load_preset_file

    assert load_preset_file(preset, "gtao").label == "gtao-tuned"
    assert len(read_csv(tmp_path / "o" / "tune.csv")) == 3


@pytest.fixture(scope="module")
def tuned_shot(tmp_path_factory):
    """GTAO's slices tuned on three frames of the walk, at 24x18 with a 16-spp reference."""
    from gipipe.scoring.tune import TuneOptions, run_tune

    options = TuneOptions(out=tmp_path_factory.mktemp("tune-shot"), backend="gtao",
                          fields=("slices",), max_evals=4, resolution=(24, 18), spp=16,
                          frames="0:2")
    return options, run_tune([WALK], options)


@pytest.mark.slow
def test_a_shot_is_tuned_on_its_mean_error_with_its_flicker_reported(tuned_shot):
    """Each setting's error is the shot's ``mean`` row of metrics.csv (its SE the frames'
    combined), its flicker the ``shot`` flicker row; tune.csv and ladder.csv carry both."""
    from gipipe.scoring.tune import TRIALS_DIR

    options, result = tuned_shot
    rows = read_csv(options.out / TRIALS_DIR / "metrics.csv")

    def value(preset, metric, frame):
        return [float(r["value"]) for r in rows
                if (r["backend"], r["preset"], r["aov"], r["region"], r["metric"],
                    r["frame"]) == ("gtao", preset, "ao", "surfaces", metric, frame)]

    frames = ["f0000", "f0001", "f0002"]
    trials = read_csv(result.tune_csv)
    assert len(trials) == len(result.trials) >= 3
    for t, row in zip(result.trials, trials):
        assert value(t.label, "mse_debiased", "mean") == [pytest.approx(t.error, rel=1e-12)]
        per_frame = [value(t.label, "mse_stderr", f)[0] for f in frames]
        assert t.stderr == pytest.approx(math.sqrt(sum(se * se for se in per_frame)) / 3)
        assert value(t.label, "flicker", "shot") == [t.flicker] and t.flicker > 0
        assert float(row["flicker"]) == float(row["flicker_hallway_walk"]) == t.flicker
    flickers = {t.flicker for t in result.trials}
    assert len(flickers) > 1, "the settings tried flicker alike: the column shows nothing"
    tuned = next(r for r in result.ladder if r["preset"] == "gtao-tuned")
    assert tuned["flicker"] == result.tuned.flicker
    assert "flicker" in result.ladder_csv.read_text().splitlines()[0].split(",")


@pytest.mark.slow
def test_max_flicker_rules_settings_out_and_never_chooses_one_over_it(tuned_shot):
    """Rerun (every job recorded) with a limit that only the steadiest setting meets: it is
    chosen, and every other is ``over flicker``; below every setting, one line."""
    from gipipe.scoring.tune import TuneError, run_tune

    options, first = tuned_shot
    steadiest = min(first.trials, key=lambda t: t.flicker)
    limit = steadiest.flicker * (1 + 1e-9)
    again = run_tune([WALK], dataclasses.replace(options, max_flicker=limit))
    assert again.tuned.label == steadiest.label and again.tuned.flicker <= limit
    for t in again.trials:
        assert t is again.tuned or (t.flicker > limit and t.verdict == "over flicker"), t
    with pytest.raises(TuneError, match="no setting flickers that little"):
        run_tune([WALK], dataclasses.replace(options, max_flicker=steadiest.flicker / 2))


def test_fields_tunes_only_those_fields_in_every_backend(tmp_path):
    """``--fields`` with the first two tuned fields of each tunable backend: every setting tried,
    and the tuned preset, differ from the defaults in those fields only (the search used to
    seed its grid with every built-in preset, and chose one that changed nine other fields)."""
    from gipipe.presets import load_preset_file
    from gipipe.scoring.tune import TuneOptions, run_tune, search_space

    for name in TUNABLE:
        fields = tuple(search_space(name))[:2]
        result = run_tune([CORNELL], TuneOptions(out=tmp_path / name, backend=name,
                                                 fields=fields, max_evals=4,
                                                 resolution=(16, 16), spp=4))
        assert len(result.trials) > 1, name
        for trial in result.trials:
            assert set(trial.values) <= set(fields), (name, trial.label, trial.values)
        assert set(load_preset_file(result.preset_file, name).values) <= set(fields), name
