"""The score-folder gate (`gipipe.scoring.gate.gate_folder`): it passes when only the Monte Carlo
seeds change and fails on each planted change to an approximation or to the reference.

Real renders at 32x32 with a 256-spp reference (what `make gate` runs). The AO-only wall-foot
stage carries the approximation changes (its bake takes seconds); the Cornell box, scored with
one cheap backend, carries the reference's bounce count.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

import gipipe  # noqa: F401
from gipipe.backends.registry import available_backends
from gipipe.scoring.gate import gate_folder, write_folder_baseline

ROOT = Path(__file__).resolve().parents[1]
WALL_FOOT = ROOT / "stages" / "wall_foot.usda"
CORNELL = ROOT / "stages" / "cornell_box.usda"
RESOLUTION = (32, 32)
SPP = 256
AO_BACKENDS = ("bake", "gtao", "ssao")

needs = pytest.mark.skipif(not {"reference", *AO_BACKENDS} <= set(available_backends()),
                           reason="needs the reference, bake and the GL AO backends")


def _score(out: Path, stage: Path, backends, seed=None, overrides=None) -> Path:
    from gipipe.scoring.score import ScoreOptions, run_score

    summary = run_score([stage], ScoreOptions(out=out, backends=tuple(backends),
                                              resolution=RESOLUTION, spp=SPP, seed=seed,
                                              overrides=overrides, flip=False))
    assert not summary.failures, summary.failures
    return out


@pytest.fixture(scope="module")
def wall_baseline(tmp_path_factory):
    root = tmp_path_factory.mktemp("gate_wall")
    run = _score(root / "run", WALL_FOOT, AO_BACKENDS)
    return write_folder_baseline(run, root / "baseline"), root


def _failing(report) -> list[str]:
    return [f"{f.label} {f.status} z={f.z}" for f in report.findings if f.fails]


@needs
def test_the_baseline_holds_images_and_a_manifest(wall_baseline):
    baseline, _ = wall_baseline
    manifest = json.loads((baseline / "baseline.json").read_text())
    assert sorted(manifest["jobs"]["wall_foot"]) == [[b, "default"] for b in AO_BACKENDS]
    assert (baseline / "wall_foot" / "reference.exr").is_file()
    assert sum(f.stat().st_size for f in baseline.rglob("*") if f.is_file()) < 100_000


@needs
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_other_seeds_pass(wall_baseline, seed):
    baseline, root = wall_baseline
    report = gate_folder(_score(root / f"seed{seed}", WALL_FOOT, AO_BACKENDS, seed=seed),
                         baseline)
    assert report.passed, _failing(report)
    assert any(f.key[1] == "reference" for f in report.findings)


PLANTED = {
    "ssao bias 0.05 -> 0.07": ("ssao", {"bias": 0.07}),
    "ssao radius 5 % smaller": ("ssao", {"radius": 0.95 * 0.5}),   # the stage's radius is 0.5
    "gtao one slice fewer": ("gtao", {"slices": 2}),                # default 3
    "bake with half the AO samples": ("bake", {"ao_samples": 512}),  # default 1024
}


@needs
@pytest.mark.parametrize("change", list(PLANTED))
def test_a_planted_change_fails(wall_baseline, change):
    baseline, root = wall_baseline
    backend, overrides = PLANTED[change]
    run = _score(root / change.replace(" ", "_"), WALL_FOOT, AO_BACKENDS,
                 overrides={backend: overrides})
    report = gate_folder(run, baseline)
    failing = [f for f in report.findings if f.fails]
    assert failing, f"{change}: the gate passed"
    assert {f.key[1] for f in failing} == {backend}, _failing(report)


@needs
def test_a_reference_with_one_bounce_fewer_fails(tmp_path):
    from gipipe.backends.registry import get_backend

    bounces = get_backend("reference").Settings().bounces
    baseline = write_folder_baseline(_score(tmp_path / "run", CORNELL, ("gtao",)),
                                     tmp_path / "baseline")
    same = gate_folder(_score(tmp_path / "seed", CORNELL, ("gtao",), seed=1), baseline)
    assert same.passed, _failing(same)
    fewer = gate_folder(_score(tmp_path / "fewer", CORNELL, ("gtao",),
                               overrides={"reference": {"bounces": bounces - 1}}), baseline)
    failing = [f for f in fewer.findings if f.fails]
    assert failing and {f.key[1] for f in failing} == {"reference"}, _failing(fewer)
    assert {f.key[3] for f in failing} <= {"indirect", "beauty"}


@needs
def test_a_run_at_another_resolution_is_one_line_exit_2(wall_baseline, cli):
    from gipipe.scoring.score import ScoreOptions, run_score

    baseline, root = wall_baseline
    run_score([WALL_FOOT], ScoreOptions(out=root / "small", backends=("gtao",), resolution=(16, 16),
                                        spp=16, flip=False))
    code, _, err = cli("gate", root / "small", "--baseline", baseline)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "reference.exr: ao is 32x32, the run's 16x16" in err


def test_a_missing_or_broken_baseline_is_bad_input(tmp_path, cli):
    (tmp_path / "run").mkdir()
    code, _, err = cli("gate", tmp_path / "run", "--baseline", tmp_path / "nothing")
    assert code == 2 and "not a gate baseline" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("manifest, exr", [
    ("{not json", None),
    ('{"jobs": 3}', None),
    ('{"jobs": {"wall_foot": [["ssao", "default"]]}}', b"not an EXR file"),
])
def test_a_broken_baseline_is_one_line_exit_2(tmp_path, cli, manifest, exr):
    baseline = tmp_path / "baseline"
    (baseline / "wall_foot").mkdir(parents=True)
    (baseline / "baseline.json").write_text(manifest)
    if exr is not None:
        (baseline / "wall_foot" / "reference.exr").write_bytes(exr)
    (tmp_path / "run").mkdir()
    code, _, err = cli("gate", tmp_path / "run", "--baseline", baseline)
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
