"""The report screenshots in docs/images/ (the README shows them), taken in Chromium.

    python scripts/report_screenshots.py OUT_DIR [--stage NAME] [--aov AOV] [--backend NAME]

OUT_DIR: a `gipipe score` output folder (its report is rebuilt). Writes
docs/images/report_summary.png, report_stage.png (one stage's section), report_viewer.png and, from
`gipipe.read_metrics`, docs/images/read_metrics_plot.png (the plot docs/ci.md shows).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gipipe  # noqa: E402
from gipipe.browser import launch  # noqa: E402
from gipipe.scoring.report import build_report  # noqa: E402

IMAGES = ROOT / "docs" / "images"


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("--stage", default="cornell_box")
    parser.add_argument("--aov", default="beauty")
    parser.add_argument("--backend", default="bake/default")
    args = parser.parse_args()
    page_path = build_report(args.out)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = launch(playwright)
        page = browser.new_page(viewport={"width": 1100, "height": 700})
        page.goto(page_path.resolve().as_uri())
        page.wait_for_function("window.gipipeReport && window.gipipeReport.ready")
        page.screenshot(path=str(IMAGES / "report_summary.png"))
        section = page.locator(f"section.stage[data-stage='{args.stage}']")
        section.scroll_into_view_if_needed()
        page.wait_for_selector(f"table.ranking[data-stage='{args.stage}']")
        page.evaluate("name => { const h = document.querySelector(`section.stage[data-stage='${name}'] h3`);"
                      " window.scrollTo(0, h.getBoundingClientRect().top + window.scrollY - 50); }",
                      args.stage)
        page.screenshot(path=str(IMAGES / "report_stage.png"))
        page.evaluate("o => gipipeReport.viewer.show(o)",
                      {"stage": args.stage, "aov": args.aov, "a": "reference/default:image",
                       "b": f"{args.backend}:image", "mode": "split"})
        page.wait_for_function("document.getElementById('v-status').textContent"
                               ".startsWith(gipipeReport.viewer.state.stage)")
        page.evaluate("gipipeReport.viewer.setExposure(gipipeReport.viewer.state.ev + 1)")
        box = page.locator("#v-canvas-a").bounding_box()
        page.mouse.move(box["x"] + box["width"] * 0.42, box["y"] + box["height"] * 0.55)
        page.screenshot(path=str(IMAGES / "report_viewer.png"))
        browser.close()

    # The plot docs/ci.md shows: its own code block, run with out/ci pointing at OUT_DIR.
    import os
    import re
    import tempfile

    import matplotlib

    matplotlib.use("Agg")
    code = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "ci.md").read_text(), re.S)[0]
    with tempfile.TemporaryDirectory() as scratch:
        (Path(scratch) / "out").mkdir()
        (Path(scratch) / "out" / "ci").symlink_to(args.out.resolve())
        here = os.getcwd()
        os.chdir(scratch)
        try:
            exec(compile(code, "docs/ci.md", "exec"), {})
        finally:
            os.chdir(here)
        Path(scratch, "mse_vs_time.png").replace(IMAGES / "read_metrics_plot.png")
    for name in ("report_summary.png", "report_stage.png", "report_viewer.png",
                 "read_metrics_plot.png"):
        print(IMAGES / name, (IMAGES / name).stat().st_size, "bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
