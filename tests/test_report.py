"""`gipipe report`: the page opened in a real browser (the system Chromium through Playwright),
on a report made from a small real `gipipe score` run.

What the page shows is checked against the files it was made from: the displayed bytes against
the EXR's values put through the page's own display rule (exposure, then sRGB), the value readout
against the EXR, the ranking against metrics.csv. Without Playwright or Chromium the browser tests
skip with a message; the bad-input tests need neither.
"""
from __future__ import annotations

import csv
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401
from gipipe.backends.registry import available_backends
from gipipe.browser import INSTALL_COMMAND, find_chromium
from gipipe.cli import main
from gipipe.io.csv import read_metrics
from gipipe.io.exr import read_layers
from gipipe.io.outputs import output_dir
from gipipe.scoring.score import NOISE_BACKEND, REFERENCE

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "stages" / "cornell_box.usda"   # every AOV, radiance (HDR) and AO
RES, SPP, PRESET = "32x24", "16", "low"
# float16 keeps 11 significant bits: |x16 - x| <= 2^-11 |x|, plus 2^-25 in the subnormal range.
F16_REL, F16_ABS = 2.0 ** -11, 2.0 ** -25

try:
    from playwright.sync_api import sync_playwright
except ImportError:  # the test extra installs it
    sync_playwright = None
_why_no_browser = ("playwright is not installed (pip install -e '.[test]')" if sync_playwright is None
                   else None if find_chromium() else
                   f"no Chromium on this machine (make setup installs it as root: {INSTALL_COMMAND})")
needs_browser = pytest.mark.skipif(_why_no_browser is not None,
                                   reason=f"browser tests skipped: {_why_no_browser}")
needs_reference = pytest.mark.skipif(REFERENCE not in available_backends(),
                                     reason="the Mitsuba reference backend is unavailable")


def _scored_backends() -> list[str]:
    """Every registered backend with the preset PRESET (the reference is the score's own)."""
    from gipipe.backends.registry import get_backend

    return [n for n in sorted(available_backends()) if n != REFERENCE
            and PRESET in get_backend(n).presets]


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    code = main(["score", str(STAGE), "--backends", ",".join(_scored_backends()),
                 "--preset", PRESET, "--resolution", RES, "--spp", SPP, "--out", str(out)])
    assert code == 0
    assert main(["report", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def browser():
    from gipipe.browser import launch

    with sync_playwright() as playwright:
        chromium = launch(playwright)
        yield chromium
        chromium.close()


class Page:
    """The report opened in a fresh page, with every console message and request recorded."""

    def __init__(self, browser, folder: Path):
        self.folder = folder
        self.page = browser.new_page(viewport={"width": 1100, "height": 800})
        self.messages, self.requests = [], []
        self.page.on("console", lambda m: self.messages.append(f"{m.type}: {m.text}"))
        self.page.on("pageerror", lambda e: self.messages.append(f"pageerror: {e}"))
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.goto((folder / "report.html").as_uri())
        self.page.wait_for_function("window.gipipeReport && window.gipipeReport.ready")

    def js(self, code: str, arg=None):
        return self.page.evaluate(code, arg)

    def show(self, **options) -> None:
        self.js("o => gipipeReport.viewer.show(o)", options)
        self.page.wait_for_function("document.getElementById('v-status').textContent"
                                    ".startsWith(gipipeReport.viewer.state.stage)")

    def displayed(self, x: int, y: int, which: int = 0) -> list[int]:
        """The RGB bytes on view canvas ``which`` (0: the first; 1: B's, side by side) at the
        centre of image pixel (x, y)."""
        return self.js("""([x, y, which]) => {
            const canvas = document.getElementById(which ? 'v-canvas-b' : 'v-canvas-a');
            const [cx, cy] = gipipeReport.viewer.clientPoint(x, y, which);
            const r = canvas.getBoundingClientRect(), s = canvas.width / r.width;
            const d = canvas.getContext('2d').getImageData(Math.floor((cx - r.left) * s),
                                                           Math.floor((cy - r.top) * s), 1, 1).data;
            return [d[0], d[1], d[2]]; }""", [x, y, which])

    def close(self) -> None:
        self.page.close()


@pytest.fixture
def page(browser, report_dir):
    opened = Page(browser, report_dir)
    yield opened
    opened.close()


def _display_bytes(values: np.ndarray, ev: float) -> np.ndarray:
    """The page's display rule (report.js displayByte) on float16-stored values."""
    x = np.clip(values.astype(np.float16).astype(np.float64) * 2.0 ** ev, 0.0, 1.0)
    encoded = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.floor(encoded * 255 + 0.5).astype(int)


def _linear(byte: np.ndarray) -> np.ndarray:
    s = np.asarray(byte, np.float64) / 255
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)


def _image(folder: Path, backend: str, aov: str) -> np.ndarray:
    preset = "default" if backend == REFERENCE else PRESET
    return read_layers(output_dir(folder, STAGE.stem, backend, preset) / "aovs.exr")[0][aov]


def _radiance_backend(folder: Path) -> str:
    """A scored backend with a beauty AOV (the HDR case)."""
    rows = read_metrics(folder / "metrics.csv")
    found = sorted({r["backend"] for r in rows if r["aov"] == "beauty"} - {NOISE_BACKEND})
    assert found, "no backend scored the beauty AOV"
    return found[0]


# --------------------------------------------------------------------------------------------
# In the browser
# --------------------------------------------------------------------------------------------

@needs_browser
@needs_reference
def test_report_opens_offline_without_errors_and_loads_images_lazily(page, report_dir):
    assert page.js("document.querySelectorAll('table.overview tbody tr').length") > 0
    # The summary loads no pixel data: side files come when the viewer shows them.
    assert not [u for u in page.requests if "/report/img/" in u]
    backend = _radiance_backend(report_dir)
    page.show(stage=STAGE.stem, aov="beauty", a=f"{REFERENCE}/default:image",
              b=f"{backend}/{PRESET}:flip")
    side_files = sorted(u.rsplit("/report/img/", 1)[1] for u in page.requests if "/report/img/" in u)
    assert side_files == sorted([f"{STAGE.stem}/{REFERENCE}/default/beauty.js",
                                 f"{STAGE.stem}/{backend}/{PRESET}/flip_beauty.js"])
    page.page.keyboard.press("f")
    root = report_dir.resolve().as_uri() + "/"
    outside = [u for u in page.requests if not u.startswith(root)]
    assert not outside, f"requests outside the report folder: {outside}"
    errors = [m for m in page.messages if m.split(":")[0] in ("error", "warning", "pageerror")]
    assert not errors, errors


@needs_browser
@needs_reference
def test_summary_ranking_matches_metrics_csv(page, report_dir):
    rows = read_metrics(report_dir / "metrics.csv")
    aovs = sorted({r["aov"] for r in rows})
    # Stage sections are built when they scroll into view.
    page.page.locator(f"section.stage[data-stage='{STAGE.stem}']").scroll_into_view_if_needed()
    page.page.wait_for_selector(f"table.ranking[data-stage='{STAGE.stem}']")
    rankings_csv = report_dir / "rankings.csv"
    regions = {r["region"] for r in rows}
    region = "surfaces" if "surfaces" in regions else "all"
    for aov in aovs:
        if rankings_csv.exists():  # the score's paired comparisons: ascending debiased MSE
            with open(rankings_csv, newline="") as handle:
                pairs = [r for r in csv.DictReader(handle)
                         if r["aov"] == aov and r["region"] == region]
            error = {}
            for p in pairs:
                error[f"{p['a']}/{p['a_preset']}"] = float(p["mse_a"])
                error[f"{p['b']}/{p['b_preset']}"] = float(p["mse_b"])
            expected = sorted(error, key=lambda run: (error[run], run))
        else:  # lowest debiased (else plain) MSE first
            metric = "mse_debiased" if any(r["metric"] == "mse_debiased" for r in rows) else "mse"
            mse = sorted((r["value"], r["backend"], r["preset"]) for r in rows
                         if r["aov"] == aov and r["region"] == region and r["metric"] == metric
                         and r["backend"] != NOISE_BACKEND)
            expected = [f"{b}/{p}" for _, b, p in mse]
        assert expected
        shown = page.js("""([stage, aov]) => Array.from(document.querySelectorAll(
            `table.ranking[data-stage='${stage}'][data-aov='${aov}'] tbody tr`)).map(r => r.dataset.run)""",
                        [STAGE.stem, aov])
        assert shown == expected, aov
        best = page.js("""([stage, aov]) => document.querySelector(
            `table.overview tr[data-stage='${stage}'][data-aov='${aov}']`).cells[2].textContent""",
                       [STAGE.stem, aov])
        assert best == expected[0], aov


@needs_browser
@needs_reference
def test_flip_key_shows_the_other_images_pixels(page, report_dir):
    backend = _radiance_backend(report_dir)
    a, b = _image(report_dir, REFERENCE, "beauty"), _image(report_dir, backend, "beauty")
    page.show(stage=STAGE.stem, aov="beauty", a=f"{REFERENCE}/default:image",
              b=f"{backend}/{PRESET}:image", mode="a", ev=0)
    want_a, want_b = _display_bytes(a, 0), _display_bytes(b, 0)
    # Pixels whose displayed colours differ clearly between the two images.
    differ = np.argwhere(np.abs(want_a - want_b).max(axis=2) > 8)
    assert len(differ) >= 3, "the two renders display alike everywhere"
    pixels = [tuple(int(v) for v in differ[i]) for i in np.linspace(0, len(differ) - 1, 3).astype(int)]
    before = [page.displayed(x, y) for y, x in pixels]
    page.page.keyboard.press("f")
    after = [page.displayed(x, y) for y, x in pixels]
    for (y, x), shown_a, shown_b in zip(pixels, before, after):
        np.testing.assert_allclose(shown_a, want_a[y, x], atol=1)
        np.testing.assert_allclose(shown_b, want_b[y, x], atol=1)
    assert page.js("gipipeReport.viewer.state.mode") == "b"


@needs_browser
@needs_reference
def test_zoom_and_pan_move_both_images_side_by_side(page, report_dir):
    backend = _radiance_backend(report_dir)
    a, b = _image(report_dir, REFERENCE, "beauty"), _image(report_dir, backend, "beauty")
    page.show(stage=STAGE.stem, aov="beauty", a=f"{REFERENCE}/default:image",
              b=f"{backend}/{PRESET}:image", mode="side", ev=0)
    scale = page.js("gipipeReport.viewer.state.scale")
    box = page.page.locator("#v-canvas-b").bounding_box()
    page.page.mouse.move(box["x"] + box["width"] / 3, box["y"] + box["height"] / 3)
    page.page.mouse.wheel(0, -100)   # zoom in at the cursor, on B's canvas
    page.page.mouse.down()           # and drag it
    page.page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2, steps=4)
    page.page.mouse.up()
    assert page.js("gipipeReport.viewer.state.scale") == pytest.approx(1.25 * scale)
    h, w = a.shape[:2]
    centre = page.js("[gipipeReport.viewer.state.cx, gipipeReport.viewer.state.cy]")
    assert abs(centre[0] - w / 2) > 1 and abs(centre[1] - h / 2) > 1  # zoomed off-centre, panned
    for x, y in ((w // 2, h // 2), (w // 2 + 3, h // 2 - 2)):
        left = page.js("([x, y]) => gipipeReport.viewer.clientPoint(x, y, 0)", [x, y])
        right = page.js("([x, y]) => gipipeReport.viewer.clientPoint(x, y, 1)", [x, y])
        # The same image pixel sits at the same place in both canvases ...
        assert right[0] - box["x"] == pytest.approx(left[0] - page.page.locator(
            "#v-canvas-a").bounding_box()["x"], abs=0.5)
        assert right[1] == pytest.approx(left[1], abs=0.5)
        # ... and each canvas shows its own image there.
        np.testing.assert_allclose(page.displayed(x, y, 0), _display_bytes(a, 0)[y, x], atol=1)
        np.testing.assert_allclose(page.displayed(x, y, 1), _display_bytes(b, 0)[y, x], atol=1)


@needs_browser
@needs_reference
def test_exposure_control_scales_displayed_values_by_its_factor(page, report_dir):
    image = _image(report_dir, REFERENCE, "beauty")
    page.show(stage=STAGE.stem, aov="beauty", a=f"{REFERENCE}/default:image",
              b=f"{REFERENCE}/default:image", mode="a", ev=0)
    # Pixels mid-range at 0 EV that stay unclipped at +1 EV (so linear values double).
    at0 = _display_bytes(image, 0)
    lum = at0.max(axis=2)
    candidates = np.argwhere((at0.min(axis=2) >= 60) & (lum <= 170))
    assert len(candidates), "no mid-range pixel in the reference's beauty"
    y, x = (int(v) for v in candidates[len(candidates) // 2])
    before = np.array(page.displayed(x, y))
    page.page.keyboard.press("e")   # +0.5 EV, twice: the exposure control's key
    page.page.keyboard.press("e")
    assert page.js("Number(document.getElementById('v-exposure').value)") == 1.0
    after = np.array(page.displayed(x, y))
    np.testing.assert_allclose(before, at0[y, x], atol=1)
    np.testing.assert_allclose(after, _display_bytes(image, 1.0)[y, x], atol=1)
    # In linear light the factor is 2^1: 8-bit sRGB at these levels is good to ~1.5 % each.
    np.testing.assert_allclose(_linear(after) / _linear(before), 2.0, rtol=0.04)


@needs_browser
@needs_reference
def test_value_readout_is_the_exr_value_under_the_cursor(page, report_dir):
    backend = _radiance_backend(report_dir)
    errors = read_layers(output_dir(report_dir, STAGE.stem, backend, PRESET) /
                         "errors_beauty.exr")[0]
    reference, test = _image(report_dir, REFERENCE, "beauty"), _image(report_dir, backend, "beauty")
    # Tolerance per shown value: float16 storage; the readout prints 5 significant digits.
    f16 = lambda v: F16_REL * np.abs(v) + F16_ABS  # noqa: E731
    cases = ((f"{REFERENCE}/default:image", reference, f16(reference)),
             (f"{backend}/{PRESET}:image", test, f16(test)),
             (f"{backend}/{PRESET}:error", errors["error_abs"], f16(errors["error_abs"])),
             (f"{backend}/{PRESET}:flip", errors["flip"], f16(errors["flip"])))
    h, w = reference.shape[:2]
    for (a_id, want_a, tol_a), (b_id, want_b, tol_b) in (cases[:2], cases[2:]):
        page.show(stage=STAGE.stem, aov="beauty", a=a_id, b=b_id, mode="split", ev=0)
        for x, y in ((w // 2, h // 2), (w // 3, 2 * h // 3), (w - 1, 0)):
            client = page.js("([x, y]) => gipipeReport.viewer.clientPoint(x, y)", [x, y])
            page.page.mouse.move(*client)
            lines = page.page.locator("#v-readout").inner_text().splitlines()
            assert lines[0] == f"pixel ({x}, {y})", lines
            for line, want, tol in ((lines[1], want_a, tol_a), (lines[2], want_b, tol_b)):
                shown = np.array([float(v) for v in line.split(": ", 1)[1].split()])
                expect = np.atleast_1d(want[y, x]).astype(np.float64)
                atol = np.atleast_1d(tol[y, x]) + 5e-5 * np.abs(expect)
                assert np.all(np.abs(shown - expect) <= atol), f"{line}: EXR {expect} at {x},{y}"


@needs_browser
@needs_reference
def test_tables_sort_by_the_clicked_column(page):
    header = page.page.locator("table.backends th", has_text="time per frame ms")
    header.click()
    times = page.js("""Array.from(document.querySelectorAll('table.backends tbody tr'))
        .map(r => r.cells[3].dataset.sort).filter(v => v !== '').map(Number)""")
    assert times == sorted(times) and len(times) >= 2
    header.click()
    times = page.js("""Array.from(document.querySelectorAll('table.backends tbody tr'))
        .map(r => r.cells[3].dataset.sort).filter(v => v !== '').map(Number)""")
    assert times == sorted(times, reverse=True)


# --------------------------------------------------------------------------------------------
# Files and bad input (no browser)
# --------------------------------------------------------------------------------------------

@needs_reference
def test_report_files_reference_nothing_outside_the_folder(report_dir):
    page = (report_dir / "report.html").read_text()
    for src in re.findall(r'(?:src|href)="([^"]+)"', page):
        if src.startswith(("#", "data:")):
            continue
        assert not re.match(r"[a-z]+:", src), src
        assert (report_dir / src).is_file(), src
    for path in (report_dir / "report").rglob("*.js"):
        # The one URL the script holds is the SVG namespace name, which is never fetched.
        text = path.read_text().replace('"http://www.w3.org/2000/svg"', "")
        assert not re.search(r"https?://", text), path


@needs_reference
def test_side_files_hold_the_exr_pixels(report_dir):
    import json

    from gipipe.scoring.report import decode_pixels

    side = report_dir / "report" / "img" / STAGE.stem / REFERENCE / "default" / "beauty.js"
    key, payload = re.match(r"gipipeReport\.loaded\((\"[^\"]+\"), (.*)\);\n$",
                            side.read_text()).groups()
    payload = json.loads(payload)
    assert json.loads(key) == side.relative_to(report_dir).as_posix()
    want = _image(report_dir, REFERENCE, "beauty")
    np.testing.assert_array_equal(decode_pixels(payload), want.astype(np.float16))


def test_wide_values_are_stored_as_float32_and_non_finite_ones_refused():
    from gipipe.errors import GipipeError
    from gipipe.scoring.report import encode_pixels

    from gipipe.scoring.report import decode_pixels

    wide = np.array([[1.0e5, -3.0], [0.1, 7.0e-8]], np.float32)
    assert encode_pixels(wide)["dtype"] == "f4"
    np.testing.assert_array_equal(decode_pixels(encode_pixels(wide)), wide)
    narrow = np.linspace(-2, 2, 24, dtype=np.float32).reshape(2, 4, 3)
    assert encode_pixels(narrow)["dtype"] == "f2"
    np.testing.assert_array_equal(decode_pixels(encode_pixels(narrow)),
                                  narrow.astype(np.float16))
    with pytest.raises(GipipeError, match="1 non-finite"):
        encode_pixels(np.array([[1.0, math.nan]], np.float32))


@needs_reference
def test_bad_input_is_one_line_exit_2_naming_the_file(report_dir, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(report_dir, broken, ignore=shutil.ignore_patterns("report*"))
    (broken / "rankings.csv").write_text("stage,aov,rank\nx,ao,1\n")
    assert main(["report", str(broken)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "rankings.csv: missing column(s) region, a, a_preset" in err
    header = "stage,aov,region,a,a_preset,b,b_preset,mse_a,mse_b,z,verdict\n"
    (broken / "rankings.csv").write_text(header + "x,ao,all,gtao,low,ssao,low,oops,0.2,1,tie\n")
    assert main(["report", str(broken)]) == 2
    assert "rankings.csv:2: mse_a='oops' is not a number" in capsys.readouterr().err
    (broken / "rankings.csv").unlink()
    (broken / "pareto.csv").write_text("stage,backend\nx,y\n")
    assert main(["report", str(broken)]) == 2
    assert "pareto.csv: missing column(s) preset" in capsys.readouterr().err
    (broken / "pareto.csv").write_text("stage,backend,preset,aov,metric,time_ms,error,on_front,"
                                       "flicker\nx,gtao,low,ao,mse,1.0,0.1,true,steady\n")
    assert main(["report", str(broken)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and \
        "pareto.csv:2: time_ms/error/flicker/bake_ms is not a number" in err
    (broken / "pareto.csv").write_text("stage,backend,preset,aov,metric,time_ms,error,on_front,"
                                       "flicker,bake_ms\nx,bake,low,ao,mse,1.0,0.1,true,,soon\n")
    assert main(["report", str(broken)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and \
        "pareto.csv:2: time_ms/error/flicker/bake_ms is not a number" in err
    (broken / "pareto.csv").unlink()
    exr = output_dir(broken, STAGE.stem, REFERENCE, "default") / "aovs.exr"
    exr.write_bytes(b"not an exr")
    assert main(["report", str(broken)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(exr) in err
    (broken / "metrics.csv").write_text("stage,backend\n")
    assert main(["report", str(broken)]) == 2
    assert "metrics.csv: missing column(s)" in capsys.readouterr().err


def test_report_without_metrics_is_a_one_line_error(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "metrics.csv: not found" in capsys.readouterr().err


@pytest.fixture(scope="module")
def merged_dir(tmp_path_factory):
    """`make demo`'s layout: still stages at one resolution, then a 3-frame shot at a smaller
    one into the same folder with --merge, then the report."""
    out = tmp_path_factory.mktemp("merged")
    backends = ",".join(b for b in _scored_backends() if b in ("gtao", "ssao", "raster")) or \
        _scored_backends()[0]
    common = ["--backends", backends, "--spp", "4", "--no-flip", "--out", str(out)]
    assert main(["score", str(STAGE), "--resolution", "24x18", *common]) == 0
    assert main(["score", str(ROOT / "stages" / "hallway_walk.usda"), "--frames", "0:2",
                 "--resolution", "16x12", "--merge", *common]) == 0
    assert main(["report", str(out)]) == 0
    return out


@needs_browser
@needs_reference
def test_a_merged_shot_shows_its_per_frame_plot_and_flicker_in_the_pareto(browser, merged_dir):
    """In Chromium: the shot's section has a per-frame plot for every AOV with flicker and, in
    its Pareto plot, a flicker disc per run whose value is metrics.csv's whole-shot flicker; the
    still stage beside it (another resolution, same folder) has neither."""
    rows = read_metrics(merged_dir / "metrics.csv")
    flicker = {(f"{r['backend']}/{r['preset']}", r["aov"]): r["value"] for r in rows
               if r["stage"] == "hallway_walk" and r["frame"] == "shot"
               and r["metric"] == "flicker"}
    assert flicker
    page = Page(browser, merged_dir)
    try:
        for stage in (STAGE.stem, "hallway_walk"):
            page.page.locator(f"section.stage[data-stage='{stage}']").scroll_into_view_if_needed()
            page.page.wait_for_selector(f"section.stage[data-stage='{stage}'] svg.pareto")
        shown = page.js("""stage => Array.from(document.querySelectorAll(
            `section.stage[data-stage='${stage}'] svg.frames`)).length""", "hallway_walk")
        assert shown == len({aov for _, aov in flicker})
        discs = page.js("""stage => Array.from(document.querySelectorAll(
            `section.stage[data-stage='${stage}'] .aov`)).map(box => [
              box.previousElementSibling.textContent,
              Array.from(box.querySelectorAll('svg.pareto circle.flicker')).map(
                c => [c.dataset.run, Number(c.dataset.flicker), Number(c.getAttribute('r'))])])""",
                        "hallway_walk")
        drawn = {(run, aov): (value, radius) for aov, circles in discs
                 for run, value, radius in circles}
        assert drawn and set(drawn) <= set(flicker)
        for key, (value, radius) in drawn.items():
            assert value == pytest.approx(flicker[key], rel=1e-12) and radius > 0
        still = page.js("""stage => document.querySelectorAll(`section.stage[data-stage='${stage}']
            svg.frames, section.stage[data-stage='${stage}'] circle.flicker`).length""", STAGE.stem)
        assert still == 0
        errors = [m for m in page.messages if m.split(":")[0] in ("error", "pageerror")]
        assert not errors, errors
    finally:
        page.close()


# --------------------------------------------------------------------------------------------
# The scene's warnings travel with the results
# --------------------------------------------------------------------------------------------

# A catmull-clark quad (drawn as its control cage) on a stage without metersPerUnit: two
# warnings from the loader, whatever renders it.
WARNED = """
def Mesh "Floor"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-3, -3, 0), (3, -3, 0), (3, 3, 0), (-3, 3, 0)]
    uniform token subdivisionScheme = "catmullClark"
}
"""


def test_warning_lines_give_the_count_the_first_few_and_info_for_the_rest():
    from gipipe.io.scene_warnings import SHOWN, warning_lines

    assert warning_lines("a/s.usda", []) == []
    many = [f"w{i}" for i in range(SHOWN + 4)] + ["w0"]      # repeated ones count once
    lines = warning_lines("a/s.usda", many)
    assert lines[0].startswith(f"s.usda: {SHOWN + 4} scene warnings")
    assert lines[1:-1] == [f"  w{i}" for i in range(SHOWN)]
    assert lines[-1] == "  ... and 4 more: gipipe info a/s.usda"


def _warned_stage(folder: Path) -> Path:
    from conftest import stage_text

    stage = folder / "warned.usda"
    stage.write_text(stage_text(WARNED, meta='defaultPrim = "World"\n    upAxis = "Y"'))
    return stage


def _score_warned(stage: Path, out: Path) -> int:
    return main(["score", str(stage), "--backends", _scored_backends()[0], "--resolution", "8x8",
                 "--spp", "2", "--no-flip", "--out", str(out)])


@needs_reference
def test_render_and_score_print_the_warnings_once_and_store_them(tmp_path, caplog, capsys):
    from gipipe.io.scene_warnings import read_warnings
    from gipipe.scene import load_stage

    stage, out = _warned_stage(tmp_path), tmp_path / "out"
    expected = load_stage(stage).warnings
    assert len(expected) >= 2
    caplog.set_level("INFO", logger="gipipe")
    assert main(["render", str(stage), "--backend", _scored_backends()[0], "--resolution", "8x8",
                 "--out", str(tmp_path / "render")]) == 0
    assert read_warnings(tmp_path / "render", "warned") == expected
    assert f"warned.usda: {len(expected)} scene warnings" in caplog.text
    capsys.readouterr()
    assert _score_warned(stage, out) == 0
    lines = capsys.readouterr().err.splitlines()
    count = f"gipipe: warned.usda: {len(expected)} scene warnings"
    assert [m for m in lines if "scene warnings" in m] == [
        f"{count} (they qualify its images and numbers):"]
    assert all(f"gipipe:   {w}" in lines for w in expected)
    assert read_warnings(out, "warned") == expected        # DIR/<stage>/warnings.json
    # A broken warnings file: the report is one line naming it, exit 2.
    (out / "warned" / "warnings.json").write_text('{"warnings": "not a list"}')
    capsys.readouterr()
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(out / "warned" / "warnings.json") in err


@pytest.fixture(scope="module")
def warned_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("warned")
    assert _score_warned(_warned_stage(root), root / "out") == 0
    assert main(["report", str(root / "out")]) == 0
    return root / "out"


@needs_browser
@needs_reference
def test_the_report_shows_the_scene_warnings_in_the_stage_section(browser, warned_dir):
    from gipipe.io.scene_warnings import read_warnings

    expected = read_warnings(warned_dir, "warned")
    assert expected
    page = Page(browser, warned_dir)
    try:
        section = "section.stage[data-stage='warned']"
        page.page.locator(section).scroll_into_view_if_needed()
        page.page.wait_for_selector(f"{section} details.warnings")
        shown = page.js("""s => [document.querySelector(`${s} details.warnings summary`)
            .textContent, Array.from(document.querySelectorAll(`${s} details.warnings li`))
            .map(li => li.textContent)]""", section)
        assert shown[0].startswith(f"{len(expected)} scene warnings") and shown[1] == expected
        errors = [m for m in page.messages if m.split(":")[0] in ("error", "pageerror")]
        assert not errors, errors
    finally:
        page.close()


@pytest.fixture(scope="module")
def leak_dir(tmp_path_factory):
    """stages/two_rooms.usda scored by the screen-space backends with an indirect AOV, then
    reported: its indirect AOV has leak rows (docs/scoring.md, "Leak")."""
    from conftest import registered_backends

    backends = registered_backends(lambda b: b.screen_space and "indirect" in b.effects)
    out = tmp_path_factory.mktemp("leak")
    code = main(["score", str(ROOT / "stages" / "two_rooms.usda"), "--backends",
                 ",".join(backends), "--resolution", "16x12", "--spp", "8", "--no-flip",
                 "--out", str(out)])
    assert code in (0, 1)        # 1: some MSE not resolved at 8 spp
    assert main(["report", str(out)]) == 0
    return out


@needs_browser
@needs_reference
def test_the_indirect_ranking_shows_each_runs_leak(browser, leak_dir):
    rows = read_metrics(leak_dir / "metrics.csv")
    leak = {f"{r['backend']}/{r['preset']}": r["value"] for r in rows
            if r["region"] == "dark" and r["metric"] == "leak_rel" and r["backend"] != NOISE_BACKEND}
    assert leak
    page = Page(browser, leak_dir)
    try:
        page.page.locator("section.stage[data-stage='two_rooms']").scroll_into_view_if_needed()
        page.page.wait_for_selector("table.ranking[data-stage='two_rooms'][data-aov='indirect']")
        shown = page.js("""() => {
            const t = document.querySelector("table.ranking[data-stage='two_rooms'][data-aov='indirect']");
            const heads = Array.from(t.querySelectorAll('thead th')).map(h => h.textContent);
            const column = heads.indexOf('leak_rel (dark)');
            return [column, Array.from(t.querySelectorAll('tbody tr')).map(r =>
                [r.dataset.run, column < 0 ? null : Number(r.cells[column].dataset.sort)])];
        }""")
        column, values = shown
        assert column >= 0
        assert dict(values) == pytest.approx(leak)
        # AOVs without leak rows get no such column.
        ao_heads = page.js("""() => Array.from(document.querySelectorAll(
            "table.ranking[data-stage='two_rooms'][data-aov='ao'] thead th")).map(h => h.textContent)""")
        assert ao_heads and "leak_rel (dark)" not in ao_heads
        assert not [m for m in page.messages if m.startswith(("error", "pageerror"))]
    finally:
        page.close()


@pytest.fixture(scope="module")
def hallway_dir(tmp_path_factory):
    """The hallway's direct light at 32x24 against two 16-spp references: the shadow-mapped
    direct light is closer to the truth than the reference's noise can tell, so its debiased
    MSE is within its standard error of zero (-0.0015 +- 0.0033 for raster, measured)."""
    from conftest import registered_backends

    out = tmp_path_factory.mktemp("hallway")
    direct = registered_backends(lambda b: "direct" in b.effects and not b.monte_carlo)
    assert direct, "no backend draws direct light"
    code = main(["score", str(ROOT / "stages" / "hallway.usda"), "--backends", ",".join(direct),
                 "--resolution", RES, "--spp", SPP, "--no-flip", "--out", str(out)])
    assert code == 0
    assert main(["report", str(out)]) == 0
    return out


@needs_browser
@needs_reference
def test_legend_states_todays_rule_and_an_error_within_its_stderr_reads_as_zero(browser,
                                                                                 hallway_dir):
    """The summary explains "unresolved" by metrics.csv's rule (the reference's noise moves the
    error by 10 % or more), not by a retired one; every ranking cell whose debiased MSE is
    within its standard error of zero reads "≈0 ± se" (its value still the sort key), every
    other one its value."""
    rows = read_metrics(hallway_dir / "metrics.csv")
    page = Page(browser, hallway_dir)
    try:
        legend = page.js("document.querySelector('#summary p.dim').textContent")
        assert "10 % or more" in legend and "10x" not in legend and "noise floor" not in legend
        stage = "hallway"
        page.page.locator(f"section.stage[data-stage='{stage}']").scroll_into_view_if_needed()
        page.page.wait_for_selector(f"table.ranking[data-stage='{stage}']")
        cells = page.js("""stage => Array.from(document.querySelectorAll(
            `table.ranking[data-stage='${stage}'] tbody tr`)).map(r => [
              r.closest('table').dataset.aov, r.dataset.run, r.cells[3].textContent,
              Number(r.cells[3].dataset.sort)])""", stage)
        value = {(r["aov"], f"{r['backend']}/{r['preset']}", r["metric"]): r["value"]
                 for r in rows if r["region"] == "surfaces" and not r.get("frame")}
        zeros = 0
        for aov, run, text, sort_key in cells:
            mse, se = value[aov, run, "mse_debiased"], value[aov, run, "mse_stderr"]
            assert sort_key == pytest.approx(mse, rel=1e-12, abs=1e-300)
            if se > 0 and abs(mse) <= se:
                zeros += 1
                assert text.startswith("\u22480 \u00b1 "), (aov, run, text)
                assert float(text.split("\u00b1 ")[1]) == pytest.approx(se, rel=1e-3)
            else:
                assert "\u2248" not in text and float(text) == pytest.approx(mse, rel=1e-3)
        assert zeros, "no error within its standard error of zero: the case this test needs"
    finally:
        page.close()
