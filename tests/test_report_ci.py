"""`gipipe gate --junit/--summary`, the commands of docs/ci.md run as written (minus the CI
service: checkout, cache and upload steps; with a first run that has no baseline, a seed change
that must pass and a changed approximation that must fail), and `gipipe.read_metrics`."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

import gipipe
from gipipe.backends.registry import available_backends
from gipipe.scoring.ci_outputs import write_junit, write_summary
from gipipe.errors import GipipeError
from gipipe.scoring.gate import Finding, GateReport
from gipipe.io.csv import read_metrics, write_metrics

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ci.md"


def _row(metric="mse", value=0.01, backend="ssao", aov="ao", region="all", stage="cornell_box"):
    return {"stage": stage, "backend": backend, "preset": "default", "aov": aov,
            "region": region, "metric": metric, "value": value, "time_ms": 3.5, "bake_ms": 0.0,
            "width": 32, "height": 32, "settings": "{}", "reference_spp": 64,
            "reference_rel_stderr": 0.01, "gipipe_version": "0.1.0", "resolved": True}


# Rows of a metrics CSV, for `gipipe.read_metrics`.
BASELINE = [_row("mse", 0.01), _row("psnr", 20.0), _row("mse", 0.02, region="edges"),
            _row("mse", 0.5, backend="gtao"), _row("mse", 0.3, aov="direct")]


def _finding(status="pass", backend="ssao", aov="ao", metric="mse_delta", baseline=0.01,
             value=0.01, tolerance=1e-4, z=0.5, stage="cornell_box", region="surfaces"):
    return Finding((stage, backend, "default", aov, region, metric), status, baseline, value,
                   tolerance, z)


# What `gate_folder` reports: one regression, one improvement (both fail), a missing job, and
# passing tests of the reference.
REPORT = GateReport([
    _finding("regression", value=0.013, z=9.5),
    _finding("pass", aov="beauty", baseline=0.002, value=0.002, z=0.0),
    _finding("improvement", backend="gtao", baseline=0.5, value=0.2, tolerance=0.005, z=-40.0),
    _finding("missing", aov="direct", baseline=None, value=None, tolerance=None, z=None),
    _finding("pass", backend="reference", aov="ao", region="all", metric="pooled_z",
             baseline=0.0, value=1.2, tolerance=3.6, z=1.2),
])


def test_junit_has_one_case_per_stage_backend_aov_and_names_failing_tests(tmp_path):
    suite = ET.parse(write_junit(tmp_path / "junit.xml", REPORT)).getroot()
    cases = {(c.get("classname"), c.get("name")): c for c in suite.iter("testcase")}
    assert set(cases) == {("cornell_box", "ssao/default ao"), ("cornell_box", "gtao/default ao"),
                          ("cornell_box", "ssao/default direct"),
                          ("cornell_box", "ssao/default beauty"),
                          ("cornell_box", "reference/default ao")}
    assert (suite.get("tests"), suite.get("failures"), suite.get("skipped")) == ("5", "3", "0")
    failure = cases[("cornell_box", "ssao/default ao")].find("failure")
    assert failure.get("message") == ("1 of 1 rows fail: surfaces/mse_delta regression: run "
                                       "0.013, baseline 0.01, tolerance 0.0001 (z 9.5)")
    assert "missing" in cases[("cornell_box", "ssao/default direct")].find("failure").get("message")
    assert "improvement" in cases[("cornell_box", "gtao/default ao")].find("failure").get(
        "message")
    for passing in ("ssao/default beauty", "reference/default ao"):
        assert cases[("cornell_box", passing)].find("failure") is None


def test_summary_tables_what_failed_with_report_links(tmp_path):
    text = write_summary(tmp_path / "s.md", REPORT, "out/ci", "baselines/ci",
                         "https://ci.example/report.html").read_text()
    assert text.startswith("## gipipe gate: FAIL\n")
    rows = [line for line in text.splitlines() if line.startswith("| ")
            and not line.startswith("| status")]
    assert len(rows) == 3
    assert rows[0].startswith("| **regression** | [cornell_box](https://ci.example/report.html"
                              "#stage-cornell_box) | ssao/default | ao | surfaces | mse_delta "
                              "| 0.01 | 0.013 | +30.0 % |")
    assert rows[1].startswith("| **missing** |") and rows[2].startswith("| **improvement** |")
    passing = GateReport([f for f in REPORT.findings if f.status == "pass"])
    text = write_summary(tmp_path / "p.md", passing, "out/ci", "baselines/ci").read_text()
    assert text.startswith("## gipipe gate: PASS") and "No regressions" in text


def test_junit_with_the_image_test_is_a_one_line_error(tmp_path, cli):
    code, _, err = cli("gate", tmp_path / "a.exr", "--baseline", tmp_path / "b.exr",
                       "--image-test", "blender", "--junit", tmp_path / "j.xml")
    assert code == 2 and err.count("\n") == 1 and "--image-test" in err
    assert not (tmp_path / "j.xml").exists()


# --------------------------------------------------------------------------------------------
# docs/ci.md, run as written
# --------------------------------------------------------------------------------------------

def _doc_blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", DOC.read_text(), re.S)


def _shell(commands: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    """Run commands as CI services do (bash, stop at the first failure), with `gipipe` this
    checkout's gipipe under this interpreter, and `python` this interpreter."""
    prelude = (f'gipipe() {{ "{sys.executable}" -m gipipe "$@"; }}\n'
               f'python() {{ "{sys.executable}" "$@"; }}\n')
    return subprocess.run(["bash", "-eo", "pipefail", "-c", prelude + commands], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600)


def _check(done: subprocess.CompletedProcess, code: int = 0) -> None:
    assert done.returncode == code, f"exit {done.returncode}\n{done.stdout}\n{done.stderr}"


@pytest.mark.skipif(not {"reference", "gtao", "ssao"} <= set(available_backends()),
                    reason="docs/ci.md scores with the reference, gtao and ssao")
def test_the_ci_page_commands_work_as_written(tmp_path):
    import yaml

    github, gitlab = (yaml.safe_load(b) for b in _doc_blocks("yaml"))
    update_baseline = _doc_blocks("sh")[0]
    project = tmp_path / "project"
    (project / "scenes").mkdir(parents=True)
    (project / "baselines").mkdir()
    shutil.copy(ROOT / "stages" / "wall_foot.usda", project / "scenes")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "GIT_AUTHOR_NAME": "ci", "GIT_COMMITTER_NAME":
           "ci", "GIT_AUTHOR_EMAIL": "ci@example", "GIT_COMMITTER_EMAIL": "ci@example",
           "GIPIPE_CACHE": str(project / ".gipipe-cache")}
    _check(subprocess.run(["git", "init", "-q"], cwd=project))
    job = github["jobs"]["score"]
    steps = {s["name"]: s for s in job["steps"] if "run" in s and s["name"] != "Install gipipe"}
    assert list(steps) == ["gipipe version", "Score", "Report", "Gate", "Job summary"]
    workspace = {"github.workspace": str(project)}
    gh_env = {**env, "GITHUB_SERVER_URL": "https://github.example", "GITHUB_REPOSITORY": "org/x",
              "GITHUB_RUN_ID": "7", "GITHUB_STEP_SUMMARY": str(tmp_path / "step_summary.md"),
              "GITHUB_OUTPUT": str(tmp_path / "github_output")}
    for key, value in job["env"].items():
        gh_env[key] = re.sub(r"\$\{\{\s*([\w.]+)\s*\}\}", lambda m: workspace[m.group(1)], value)

    def run_step(name: str, code: int = 0, replace: tuple[str, str] | None = None):
        command = steps[name]["run"]
        assert "${{" not in command, command  # expressions would need the service
        if replace:
            assert replace[0] in command
            command = command.replace(*replace)
        done = _shell(command, project, gh_env)
        _check(done, code)
        return done

    # 0. The first run, before a baseline exists: the gate says how to make one (exit 2).
    for name in ("Score", "Report"):
        run_step(name)
    err = run_step("Gate", code=2).stderr.strip()
    assert len(err.splitlines()) == 1 and "not a gate baseline" in err and "--update" in err

    # 1. The baseline, created (and later changed) on purpose, in its own commit.
    shutil.rmtree(project / "out")
    _check(_shell(update_baseline.replace("<the change>", "first images"), project, env))
    assert (project / "baselines" / "gipipe" / "baseline.json").is_file()
    log = subprocess.run(["git", "log", "--oneline", "--", "baselines/gipipe"], cwd=project,
                         capture_output=True, text=True).stdout
    assert "gipipe baseline" in log

    # 2. The GitHub job on a fresh checkout: every `run` step but the install.
    shutil.rmtree(project / "out")
    for name in steps:
        run_step(name)
    assert (tmp_path / "github_output").read_text() == f"version={gipipe.__version__}\n"
    _check_outputs(project, "https://github.example/org/x/actions/runs/7")
    assert (tmp_path / "step_summary.md").read_text().startswith("## gipipe gate: PASS")
    upload = next(s for s in job["steps"] if s.get("uses", "").startswith("actions/upload"))
    for path in upload["with"]["path"].split():
        assert path.startswith("!") or (project / path).exists(), path
    cache = next(s for s in job["steps"] if s.get("uses", "").startswith("actions/cache"))
    assert (project / cache["with"]["path"]).is_dir()
    assert Path(gh_env["GIPIPE_CACHE"]) == project / cache["with"]["path"]
    # The cache key names the installed gipipe version and the stages.
    assert "steps.gipipe.outputs.version" in cache["with"]["key"]
    assert "hashFiles('scenes/**')" in cache["with"]["key"]

    # 3. Another seed: a new Monte Carlo estimate of the reference, which must pass.
    shutil.rmtree(project / "out")
    run_step("Score", replace=("--seed 0", "--seed 1"))
    run_step("Gate")

    # 4. A changed approximation fails the gate step, and the files still say which one: the
    # baseline's ssao images are replaced by gtao's (as if ssao had changed).
    ssao = project / "baselines" / "gipipe" / "wall_foot" / "ssao" / "default.exr"
    shutil.copy(ssao.parent.parent / "gtao" / "default.exr", ssao)
    run_step("Gate", code=1)
    failure = ET.parse(project / "out/ci/junit.xml").getroot().find(".//failure")
    assert "surfaces/mse_delta" in failure.get("message")
    _check(subprocess.run(["git", "checkout", "-q", "--", "baselines"], cwd=project))

    # 5. The GitLab job on a fresh checkout: its `script` (before_script installs).
    shutil.rmtree(project / "out")
    job = gitlab["gipipe"]
    assert "$GIPIPE_REF" in job["cache"]["key"]["prefix"]
    assert job["cache"]["key"]["files"] == ["scenes/"]
    assert "$GIPIPE_REF" in " ".join(job["before_script"])
    gl_env = {**env, "CI_PROJECT_DIR": str(project), "CI_JOB_URL": "https://gitlab.example/j/9"}
    variables = "".join(f'export {k}="{v}"\n' for k, v in job["variables"].items())
    _check(_shell(variables + "\n".join(job["script"]), project, gl_env))
    _check_outputs(project, "https://gitlab.example/j/9/artifacts/file/out/ci/report.html")
    assert (project / job["artifacts"]["reports"]["junit"]).is_file()
    for path in job["artifacts"]["paths"] + job["cache"]["paths"]:
        assert (project / path).exists(), path


def _check_outputs(project: Path, report_url: str) -> None:
    import json

    out = project / "out" / "ci"
    assert (out / "report.html").is_file()
    suite = ET.parse(out / "junit.xml").getroot()
    jobs = json.loads((project / "baselines" / "gipipe" / "baseline.json").read_text())["jobs"]
    assert jobs == {"wall_foot": [["gtao", "default"], ["ssao", "default"]]}
    # One case per (stage, backend, preset, AOV): gtao, ssao and the reference, AO each.
    assert int(suite.get("tests")) == 3 and suite.get("failures") == "0"
    summary = (out / "summary.md").read_text()
    assert summary.startswith("## gipipe gate: PASS") and report_url in summary


# --------------------------------------------------------------------------------------------
# gipipe.read_metrics
# --------------------------------------------------------------------------------------------

def test_read_metrics_types_every_column(tmp_path):
    pytest.importorskip("pandas")
    rows = BASELINE + [{**_row("ssim", 0.9), "resolved": None, "reference_spp": None}]
    write_metrics(tmp_path / "metrics.csv", rows)
    frame = gipipe.read_metrics(tmp_path)
    assert len(frame) == len(rows)
    dtypes = {c: str(t) for c, t in frame.dtypes.items()}
    for column in ("stage", "backend", "preset", "aov", "region", "metric"):
        assert dtypes[column] == "category"
    for column in ("value", "time_ms", "bake_ms", "reference_rel_stderr"):
        assert dtypes[column] == "float64"
    for column in ("width", "height", "reference_spp"):
        assert dtypes[column] == "Int64"
    assert dtypes["resolved"] == "boolean" and dtypes["settings"] == "string"
    ssim = frame[frame["metric"] == "ssim"].iloc[0]
    assert ssim["resolved"] is pd_na() and ssim["reference_spp"] is pd_na()
    assert frame["value"].tolist() == [r["value"] for r in read_metrics(tmp_path / "metrics.csv")]


def pd_na():
    import pandas as pd

    return pd.NA


def test_read_metrics_bad_file_is_the_csv_readers_error(tmp_path):
    pytest.importorskip("pandas")
    (tmp_path / "metrics.csv").write_text("stage,nonsense\n")
    with pytest.raises(GipipeError, match=r"metrics\.csv: unknown column\(s\) nonsense"):
        gipipe.read_metrics(tmp_path)


def test_the_documented_notebook_plot_runs(tmp_path, monkeypatch):
    pytest.importorskip("pandas")
    rows = [_row("mse", 0.01 * k, backend=f"b{k}") for k in range(1, 4)]
    for k, r in enumerate(rows):
        r["time_ms"] = 10.0 ** k
    (tmp_path / "out" / "ci").mkdir(parents=True)
    write_metrics(tmp_path / "out" / "ci" / "metrics.csv", rows)
    monkeypatch.chdir(tmp_path)
    import matplotlib

    matplotlib.use("Agg")
    exec(compile(_doc_blocks("python")[0], str(DOC), "exec"), {})
    assert (tmp_path / "mse_vs_time.png").stat().st_size > 1000
