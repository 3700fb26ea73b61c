"""What ``gipipe gate`` leaves for a CI service beyond its exit code (docs/ci.md).

- `write_junit`: JUnit XML, the format GitHub test-report actions and GitLab's
  ``artifacts:reports:junit`` read. One ``<testcase>`` per gated (stage, backend/preset, aov):
  ``classname`` the stage, ``name`` ``backend/preset aov``. It fails when any of its findings
  fails (a regression, an improvement, a missing job, a non-finite image, a biased reference);
  the failure message names those findings with run value, baseline, tolerance (and z when the
  gate computed one); the body lists every failing one.
- `write_summary`: a Markdown summary (GitHub's ``$GITHUB_STEP_SUMMARY``, a merge-request
  comment): the verdict, the counts, and a table of the regressions and improvements, each row
  linking to its stage in the report.

Both read a `gipipe.scoring.gate.GateReport` and never change the verdict.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

from gipipe.io.atomic import write_text

# A finding's key is (stage, backend, preset, aov, region, metric), as
# `gipipe.scoring.gate.Finding`.
FIELDS = ("stage", "backend", "preset", "aov", "region", "metric")


def _fields(key: tuple[str, ...]) -> dict[str, str]:
    return dict(zip(FIELDS, key))


def _case_key(key: tuple[str, ...]) -> tuple[str, str, str, str]:
    return tuple(key[:4])


def _number(value) -> str:
    if value is None:
        return "-"
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def describe(finding) -> str:
    """One line for a compared row: ``all/mse regression: run 0.0123, baseline 0.01, tolerance
    0.0002 (z 3.1)``."""
    region, metric = _fields(finding.key)["region"], _fields(finding.key)["metric"]
    text = (f"{region}/{metric} {finding.status}: run {_number(finding.value)}, baseline "
            f"{_number(finding.baseline)}")
    if finding.tolerance is not None:
        text += f", tolerance {_number(finding.tolerance)}"
    z = getattr(finding, "z", None)
    if isinstance(z, (int, float)) and math.isfinite(z):
        text += f" (z {z:.3g})"
    return text


def _cases(report) -> dict[tuple, list]:
    cases: dict[tuple, list] = {}
    for finding in report.findings:
        cases.setdefault(_case_key(finding.key), []).append(finding)
    return dict(sorted(cases.items()))


def write_junit(path: str | Path, report, name: str = "gipipe gate") -> Path:
    """The gate's findings as one JUnit ``<testsuite>`` (atomic write). Returns the path."""
    cases = _cases(report)
    suite = ET.Element("testsuite", name=name, tests=str(len(cases)))
    failures = 0
    for (stage, backend, preset, aov), findings in cases.items():
        case = ET.SubElement(suite, "testcase", classname=stage, name=f"{backend}/{preset} {aov}")
        bad = [f for f in findings if f.fails]
        if bad:
            failures += 1
            message = f"{len(bad)} of {len(findings)} rows fail: " + "; ".join(
                describe(f) for f in bad[:3]) + ("; ..." if len(bad) > 3 else "")
            failure = ET.SubElement(case, "failure", message=message, type="regression")
            failure.text = "\n".join(describe(f) for f in bad) + "\n"
    suite.set("failures", str(failures))
    suite.set("errors", "0")
    suite.set("skipped", "0")
    ET.indent(suite)
    text = ET.tostring(suite, encoding="unicode", xml_declaration=True)
    path = Path(path)
    write_text(path, text + "\n")
    return path


def _md(text: str) -> str:
    """A table cell: pipes escaped, one line."""
    return " ".join(str(text).replace("|", "\\|").split())


def write_summary(path: str | Path, report, run_path, baseline_path,
                  report_url: str | None = None) -> Path:
    """A Markdown summary of the gate (atomic write). ``report_url``: the report page (its
    ``#stage-<name>`` anchors are linked from each row); None leaves the links out."""
    counts = report.counts()
    verdict = "PASS" if report.passed else "FAIL"
    order = ("pass", "improvement", "regression", "missing", "not-finite", "biased-reference")
    lines = [f"## gipipe gate: {verdict}", "",
             f"`{_md(run_path)}` against `{_md(baseline_path)}`: "
             + (", ".join(f"{counts[s]} {s}" for s in order if counts.get(s)) or "no rows") + ".",
             ""]
    if report_url:
        lines += [f"Report: [{_md(report_url)}]({report_url})", ""]
    shown = sorted((f for f in report.findings if f.fails),
                   key=lambda f: (f.status == "improvement", f.key))
    if shown:
        lines += ["| status | stage | backend/preset | aov | region | metric | baseline | run "
                  "| change | tolerance |",
                  "|---|---|---|---|---|---|---:|---:|---:|---:|"]
        for f in shown:
            stage, backend, preset, aov, region, metric = (_fields(f.key)[c] for c in FIELDS)
            stage_cell = _md(stage)
            if report_url:
                stage_cell = f"[{stage_cell}]({report_url}#stage-{stage})"
            change = ""
            if f.value is not None and f.baseline and math.isfinite(f.value):
                change = f"{100 * (f.value - f.baseline) / abs(f.baseline):+.1f} %"
            mark = f"**{f.status}**"
            lines.append(f"| {mark} | {stage_cell} | {_md(backend)}/{_md(preset)} | {_md(aov)} "
                         f"| {_md(region)} | {_md(metric)} | {_number(f.baseline)} "
                         f"| {_number(f.value)} | {change} | {_number(f.tolerance)} |")
        lines.append("")
    else:
        lines += ["No regressions and no improvements beyond the tolerances.", ""]
    path = Path(path)
    write_text(path, "\n".join(lines))
    return path
