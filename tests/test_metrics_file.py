"""metrics.csv schema 4: one row per measurement, the settings in a table beside the file
(`gipipe.io.csv.settings_path`), joined back by both readers; older files still read; a broken
table is one line naming it."""
from __future__ import annotations

import json
import re

import pytest

import gipipe
from gipipe.cli import main
from gipipe.errors import GipipeError
from gipipe.io.csv import (COLUMNS, SCHEMA, MetricsFileError, read_metrics, settings_id,
                           settings_path, write_metrics)

GTAO = '{"radius": 0.5, "slices": 2}'
SSAO = '{"kernel": "hemisphere", "radius": 0.25}'


def _rows() -> list[dict]:
    rows = []
    for backend, settings in (("gtao", GTAO), ("ssao", SSAO), ("reference-noise", None)):
        for metric, value in (("mse", 0.01), ("psnr", 20.0), ("ssim", 0.9)):
            rows.append({"stage": "s", "backend": backend, "preset": "default", "aov": "ao",
                         "region": "all", "metric": metric, "value": value, "time_ms": 1.5,
                         "width": 8, "height": 8, "settings": settings, "reference_spp": 4})
    return rows


def test_each_settings_is_written_once_and_joined_back(tmp_path):
    rows = _rows()
    path = write_metrics(tmp_path / "metrics.csv", rows)
    assert settings_path(path) == tmp_path / "settings.json"
    text = path.read_text()
    assert "radius" not in text and text.splitlines()[0].split(",") == list(COLUMNS)
    table = json.loads(settings_path(path).read_text())
    assert table == {"schema": SCHEMA, "settings": {
        settings_id(GTAO): json.loads(GTAO), settings_id(SSAO): json.loads(SSAO)}}
    back = read_metrics(path)
    assert sorted((r["backend"], r["metric"], r["settings"]) for r in back) == \
        sorted((r["backend"], r["metric"], r["settings"]) for r in rows)
    assert {r["settings_id"] for r in back if r["backend"] == "gtao"} == {settings_id(GTAO)}
    # rewriting what was read (gate --update, score --merge) gives the same two files
    again = write_metrics(tmp_path / "again.csv", back)
    assert again.read_text() == text
    assert settings_path(again).read_text() == settings_path(path).read_text()
    assert settings_path(again).name == "again.settings.json"


def test_pandas_reader_joins_the_settings(tmp_path):
    pytest.importorskip("pandas")
    write_metrics(tmp_path / "metrics.csv", _rows())
    frame = gipipe.read_metrics(tmp_path)
    gtao = frame[frame["backend"] == "gtao"]
    assert set(gtao["settings"]) == {GTAO} and str(frame["settings"].dtype) == "string"


# A schema-3 file as the previous writer wrote it: the settings JSON inline on every row.
SCHEMA_3 = (
    "stage,backend,preset,aov,region,metric,value,time_ms,bake_ms,width,height,settings,"
    "reference_spp,reference_rel_stderr,gipipe_version,resolved,noise_band,schema,"
    "reference_materials,reference_non_finite,frame\n"
    's,gtao,default,ao,all,mse,0.01,1.5,,8,8,"{""radius"": 0.5}",4,0.02,0.1.0,true,,3,'
    "diffuse,0,\n")


def test_a_schema_3_file_still_reads(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text(SCHEMA_3)
    (row,) = read_metrics(path)
    assert row["settings"] == '{"radius": 0.5}' and row["schema"] == 3 and row["value"] == 0.01
    write_metrics(tmp_path / "new" / "metrics.csv", [row])   # and is rewritten as schema 4
    (new,) = read_metrics(tmp_path / "new" / "metrics.csv")
    assert new["settings"] == row["settings"]


@pytest.mark.parametrize("table", [None, "{not json", '{"schema": 4}', '{"schema": 4, "settings": {}}'])
def test_a_missing_or_broken_settings_table_is_one_line(tmp_path, capsys, table):
    run = write_metrics(tmp_path / "metrics.csv", _rows())
    if table is None:
        settings_path(run).unlink()
    else:
        settings_path(run).write_text(table)
    with pytest.raises(MetricsFileError, match="settings"):
        read_metrics(run)
    capsys.readouterr()
    assert main(["report", str(tmp_path)]) == 2     # a reader of the folder's metrics.csv
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "settings" in err


def test_the_pandas_reader_gives_the_same_error(tmp_path):
    pytest.importorskip("pandas")
    settings_path(write_metrics(tmp_path / "metrics.csv", _rows())).unlink()
    with pytest.raises(GipipeError, match=r"settings\.json: not found"):
        gipipe.read_metrics(tmp_path)


# --------------------------------------------------------------------------------------------
# docs/scoring.md documents every column the four output files have
# --------------------------------------------------------------------------------------------

def _documented(heading: str) -> list[str]:
    """The names in the first column of the first table under the docs/scoring.md heading
    that starts with ``heading`` (every `name` in a cell such as "`width`, `height`")."""
    from conftest import ROOT

    text = (ROOT / "docs" / "scoring.md").read_text()
    section = text[text.index("\n" + heading):]
    table = re.search(r"\n(\|[^\n]*\|\n\|[-| ]+\|\n(?:\|[^\n]*\|\n)+)", section).group(1)
    names = []
    for line in table.splitlines()[2:]:
        names += re.findall(r"`([^`]+)`", line.split("|")[1])
    return names


def test_docs_document_every_column_that_is_written(tmp_path):
    from gipipe.backends.registry import available_backends
    from gipipe.render import render_scene, write_result
    from gipipe.scene.loader import load_stage
    from gipipe.io.outputs import REFERENCE
    from gipipe.io.pareto import write_pareto
    from gipipe.io.rankings import write_rankings

    from conftest import ROOT

    def header(path):
        return path.read_text().splitlines()[0].split(",")

    assert sorted(_documented("## `metrics.csv`")) == \
        sorted(header(write_metrics(tmp_path / "metrics.csv", _rows())))
    assert sorted(_documented("## `rankings.csv`")) == \
        sorted(header(write_rankings(tmp_path / "rankings.csv", [])))
    assert sorted(_documented("## `gipipe sweep")) == \
        sorted(header(write_pareto(tmp_path / "pareto.csv", [])))
    backend = next(n for n in sorted(available_backends()) if n != REFERENCE)
    scene = load_stage(ROOT / "stages" / "lone_plane.usda", resolution=(8, 8))
    folder = write_result(render_scene(scene, backend), tmp_path, "lone_plane")
    # Keys only some backends write (raster's shadow maps, a resident precomputation) are
    # documented too; every other key is written by every render.
    optional = {"shadow_maps", "memory_bytes"}
    written = set(json.loads((folder / "timings.json").read_text()))
    assert set(_documented("### `timings.json`")) - optional == written - optional
    assert optional <= set(_documented("### `timings.json`"))
