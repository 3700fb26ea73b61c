"""`gipipe gate`: the retired CSV gate's message, the rules file, the CSV reader's errors, and
the EXR image gates (the folder gate: tests/test_gate_folder.py)."""
from __future__ import annotations

import re

import numpy as np
import pytest

import gipipe  # noqa: F401
from gipipe.cli import main
from gipipe.scoring.gate import RulesError, load_image_rules
from gipipe.io.csv import COLUMNS, MetricsFileError, read_metrics, write_metrics
from gipipe.io.exr import write_layers


def _row(metric="mse", value=0.01, backend="ssao", region="all", **extra):
    row = {"stage": "cornell_box", "backend": backend, "preset": "default", "aov": "ao",
           "region": region, "metric": metric, "value": value, "time_ms": 3.5, "bake_ms": 0.0,
           "width": 32, "height": 32, "settings": '{"radius": 0.5}', "reference_spp": 64,
           "reference_rel_stderr": 0.01, "gipipe_version": "0.1.0", "resolved": True}
    row.update(extra)
    return row


BASELINE = [_row("mse", 0.01), _row("psnr", 20.0), _row("ssim", 0.9), _row("mse", 0.02,
                                                                           region="edges")]


def _gate(*args):
    return main(["gate", *map(str, args)])


def test_csv_round_trips_values_exactly(tmp_path):
    rows = [_row("mse", 0.1 + 0.2), _row("psnr", 1 / 3)]
    write_metrics(tmp_path / "m.csv", rows)
    back = read_metrics(tmp_path / "m.csv")
    assert {r["metric"]: r["value"] for r in back} == {"mse": 0.1 + 0.2, "psnr": 1 / 3}
    assert back[0]["resolved"] is True and back[0]["width"] == 32


def test_unreadable_or_malformed_csv_is_one_error_naming_the_file(tmp_path):
    garbage = tmp_path / "garbage.csv"
    garbage.write_bytes(b"\x00\xff\xfe binary")
    unknown = tmp_path / "unknown.csv"
    unknown.write_text(",".join(COLUMNS) + ",colour\n")
    good = write_metrics(tmp_path / "good.csv", BASELINE)
    text = good.read_text().splitlines()
    bad_value = tmp_path / "bad_value.csv"
    bad_value.write_text("\n".join(text[:1] + [text[1].replace("0.01,", "lots,", 1)]) + "\n")
    for path, words in ((tmp_path / "absent.csv", "cannot read"), (garbage, "garbage.csv"),
                        (unknown, "unknown column(s) colour"), (bad_value, "bad_value.csv")):
        with pytest.raises(MetricsFileError, match=re.escape(words)):
            read_metrics(path)


def test_the_csv_gate_is_retired_with_a_pointer_to_the_folder_gate(tmp_path, cli):
    """Any CSV run, readable or not, exits 2 with one line naming the file and the command to
    use instead, before reading anything."""
    base, run = tmp_path / "base.csv", tmp_path / "run.csv"
    write_metrics(base, BASELINE)
    write_metrics(run, BASELINE)
    for args in ((run, "--baseline", base), (run, "--baseline", base, "--update"),
                 (tmp_path / "absent.csv", "--baseline", base)):
        code, out, err = cli("gate", *args)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert "retired" in err and "gipipe gate OUT_DIR --baseline BASELINE_DIR" in err
        assert str(args[0]) in err
    assert read_metrics(base) == read_metrics(run)   # --update wrote nothing
    code, _, err = cli("gate", tmp_path / "run.txt", "--baseline", base)
    assert code == 2 and "not a score folder" in err


@pytest.mark.parametrize("text", [
    "[images]\nrel = -1\n",
    "[images]\nrelative = 0.1\n",
    "[images.backends.ssao]\nabs = 'big'\n",
    "[default]\nrel = 0.02\n",
    "[thresholds]\nx = 1\n",
    "this is not toml ][",
])
def test_bad_rules_are_rules_errors(tmp_path, text):
    rules = tmp_path / "rules.toml"
    rules.write_text(text)
    with pytest.raises(RulesError, match="rules.toml"):
        load_image_rules(rules)


def test_rules_set_the_tolerance_per_backend(tmp_path):
    rules = tmp_path / "rules.toml"
    rules.write_text("[images]\nrel = 0.5\n[images.backends.ssao]\nabs = 2\n")
    loaded = load_image_rules(rules)
    assert loaded.tolerance("gtao", 1.0) == 0.5 + 1e-7
    assert loaded.tolerance("ssao", 1.0) == 2 + 0.5
    assert load_image_rules(None).tolerance("gtao", 1.0) == 0.01 + 1e-7


def test_the_ci_rules_file_loads():
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "baselines" / "ci-rules.toml"
    assert load_image_rules(path).rel == 0.01


def test_image_gates_on_exr_files(tmp_path):
    rng = np.random.default_rng(7)
    truth = rng.uniform(0.2, 1.0, (32, 32))
    spp = 256

    def estimate(bias=0.0):
        s = rng.exponential(truth[..., None], size=truth.shape + (spp,)) + bias
        return s.mean(-1), s.var(-1, ddof=1) / spp

    a, va = estimate()
    b, vb = estimate()
    c, vc = estimate(bias=0.5)
    paths = {}
    for name, (m, v) in {"a": (a, va), "b": (b, vb), "c": (c, vc)}.items():
        paths[name] = write_layers(tmp_path / f"{name}.exr", {"ao": m, "ao_var": v})
    assert _gate(paths["b"], "--baseline", paths["a"], "--image-test", "mitsuba") == 0
    assert _gate(paths["c"], "--baseline", paths["a"], "--image-test", "mitsuba") == 1
    assert _gate(paths["a"], "--baseline", paths["a"], "--image-test", "blender") == 0
    assert _gate(paths["c"], "--baseline", paths["a"], "--image-test", "blender") == 1
    assert _gate(paths["a"], "--baseline", paths["a"], "--image-test", "psychic") == 2
