"""``gipipe report DIR``: an offline, interactive report of what ``score`` / ``sweep`` wrote.

DIR/report.html opens from the file system (``file://``) with nothing fetched from a network
and nothing outside DIR read. It has two views:

- **Summary**: per stage and AOV, the backends ranked by their error against the reference,
  with the confidence of each place; each backend's time per frame and one-off (bake) cost;
  the accuracy-vs-time Pareto plot; the reference's spp and noise; the scene's warnings
  (``DIR/<stage>/warnings.json``, `gipipe.io.scene_warnings`); each run's settings. Every
  table sorts by a click on its header.
- **Viewer**: two images of one stage and AOV (the reference, any backend, a backend's error
  map ``error_abs`` or its FLIP map, both from score's ``errors_<aov>.exr``) in a split view or side by side, zoom and pan
  shared by both, a flip key, an exposure control, and the values of both images under the
  cursor. The values are the EXR's: the viewer shows pixel data, not the tonemapped PNGs.

Files written (all under DIR, all from gipipe's own package data; no CDN):

=============================================  ==============================================
``report.html``                                the page
``report/report.js``, ``report/report.css``    the viewer and the tables (`gipipe/report_assets`)
``report/data.js``                             the summary: ``window.GIPIPE_REPORT = {...}``
``report/img/<stage>/<backend>/<preset>/``     one ``<layer>.js`` side file per image: the
                                               layer's pixels as float16 (float32 where a value
                                               is beyond float16's 65504), deflated, base64
                                               (`encode_pixels`)
=============================================  ==============================================

Why side files are scripts: Chromium refuses ``fetch``/``XMLHttpRequest`` of ``file://`` URLs,
but it runs a ``<script src>`` from the page's own folder. The viewer inserts one such script
when an image is first shown (so a batch of 50 stages x 6 backends loads only what is looked
at), and the script hands its pixels to ``gipipeReport.loaded``. A rerun rewrites only the side
files older than their EXR.

Ranking (`rank_runs`): lowest debiased MSE first. With ``DIR/rankings.csv`` (the score's paired
comparisons, docs/scoring.md) each place says whether it beats the next one (``<``: decided at
the file's Sidak-corrected level, with its z) or ties with it (``~``). Without it, the
``mse_debiased`` (else ``mse``) rows of ``metrics.csv``, with the ``resolved`` verdict as the
confidence: an unresolved error is one the reference's noise moves by 10 % or more
(``mse_stderr`` >= 0.1 ``mse_debiased``, docs/scoring.md), so its place is not a ranking. An
error within its standard error of zero is shown as "≈0 ± se". The region is ``surfaces`` when
the score has it, else ``all``.
"""
from __future__ import annotations

import base64
import json
import math
import zlib
from importlib import resources
from pathlib import Path

import numpy as np

from gipipe.errors import GipipeError
from gipipe.io.aovs import FILE as AOVS_FILE
from gipipe.io.atomic import write_text
from gipipe.io.csv import FRAME_AGGREGATES, SHOT_FRAME, read_metrics
from gipipe.io.exr import read_layers
from gipipe.io.outputs import NOISE_BACKEND, REFERENCE, output_dir, safe_name
from gipipe.io.pareto import FILE as PARETO_FILE, pareto_points, read_pareto
from gipipe.io.rankings import FILE as RANKINGS_FILE, read_rankings
from gipipe.io.scene_warnings import read_warnings

AOV_ORDER = ("ao", "direct", "indirect", "emission", "beauty")
# Columns of the ranking tables, in this order, when metrics.csv has them (all-pixel region).
TABLE_METRICS = ("mse_debiased", "mse_stderr", "mse", "rmse", "relmse", "smape", "psnr", "ssim",
                 "flip_ldr", "flip_hdr")
RANK_METRICS = ("mse_debiased", "mse")  # the first one present ranks
RANK_REGIONS = ("surfaces", "all")       # the first one present is the ranking's region
FLOAT16_MAX = 65504.0
ASSETS = ("report.js", "report.css")
# Layers of score's errors_<aov>.exr the viewer shows, and the name it shows them by.
ERROR_LAYERS = {"error_abs": "error", "flip": "flip"}


def _finite_or_none(value):
    return value if isinstance(value, (int, float)) and math.isfinite(value) else None


def build_report(folder: str | Path) -> Path:
    """Write ``folder``/report.html and ``folder``/report/; returns the page's path.

    Needs ``folder``/metrics.csv with rows (`GipipeError` naming it when absent, empty or
    malformed)."""
    root = Path(folder)
    csv_path = root / "metrics.csv"
    if not csv_path.exists():
        raise GipipeError(f"{csv_path}: not found; run gipipe score or sweep with --out {root}")
    rows = read_metrics(csv_path)
    if not rows:   # an empty report would pass for a run that scored nothing
        raise GipipeError(f"{csv_path}: no metric rows; nothing was scored into {root}")
    assets = root / "report"
    for name in ASSETS:
        text = resources.files("gipipe.scoring.report_assets").joinpath(name).read_text()
        write_text(assets / name, text)
    data = report_data(root, rows)
    # "</" inside a string would end the <script> element; JSON allows "<\/" for it.
    payload = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    write_text(assets / "data.js", f"window.GIPIPE_REPORT = {payload};\n")
    page = resources.files("gipipe.scoring.report_assets").joinpath("report.html").read_text()
    path = root / "report.html"
    write_text(path, page)
    return path


# --------------------------------------------------------------------------------------------
# The summary data (report/data.js)
# --------------------------------------------------------------------------------------------

def report_data(root: Path, rows: list[dict]) -> dict:
    """Everything the page shows, as plain JSON types; writes the image side files it names."""
    rankings = read_rankings(root / RANKINGS_FILE)
    pareto = read_pareto(root / PARETO_FILE) or pareto_points(rows)
    stages = []
    for stage in sorted({r["stage"] for r in rows}):
        stage_rows = [r for r in rows if r["stage"] == stage]
        stages.append(_stage_data(root, stage, stage_rows,
                                  [p for p in pareto if p["stage"] == stage],
                                  [r for r in rankings["rows"] if r.get("stage") == stage]))
    plots = sorted(p.relative_to(root).as_posix() for p in (root / "plots").glob("*.svg")) \
        if (root / "plots").is_dir() else []
    return {"folder": root.resolve().name, "rows": len(rows), "stages": stages,
            "rank_source": RANKINGS_FILE if rankings["rows"] else "metrics.csv",
            "sweep_plots": plots,
            "magma": _magma_lut()}


def _magma_lut() -> list[int]:
    """matplotlib's magma as 256 sRGB triples, flattened (the FLIP maps' colour map)."""
    from matplotlib import colormaps

    rgb = colormaps["magma"](np.linspace(0.0, 1.0, 256))[:, :3]
    return [int(v) for v in np.round(rgb * 255).astype(int).ravel()]


def _stage_data(root: Path, stage: str, rows: list[dict], pareto: list[dict],
                ranking_rows: list[dict]) -> dict:
    frames = shot_frames(rows)
    shot = _shot_series(rows, frames) if frames else None
    if frames:   # a shot: its tables rank the mean over frames, its images are the first frame
        rows = [r for r in rows if r.get("frame") in SUMMARY_FRAMES]
        ranking_rows = []
    image_frame = frames[0] if frames else None
    first = rows[0]
    aovs = [a for a in AOV_ORDER if any(r["aov"] == a for r in rows)]
    aovs += sorted({r["aov"] for r in rows} - set(aovs))
    runs = sorted({(r["backend"], r["preset"]) for r in rows},
                  key=lambda bp: (bp[0] == NOISE_BACKEND, bp[0] == REFERENCE, bp))
    run_data = []
    for backend, preset in runs:
        mine = [r for r in rows if (r["backend"], r["preset"]) == (backend, preset)]
        settings = next((r["settings"] for r in mine if r.get("settings")), None)
        try:
            settings = json.loads(settings) if settings else {}
        except json.JSONDecodeError:
            settings = {"settings": settings}
        run_data.append({
            "backend": backend, "preset": preset, "noise": backend == NOISE_BACKEND,
            "time_ms": _finite_or_none(next((r["time_ms"] for r in mine
                                             if r.get("time_ms") is not None), None)),
            "bake_ms": _finite_or_none(next((r["bake_ms"] for r in mine
                                             if r.get("bake_ms") is not None), None)),
            "settings": settings,
            "metrics": _run_metrics(mine)})
    noise = {}
    for aov in aovs:
        stderr = next((r["reference_rel_stderr"] for r in rows if r["aov"] == aov
                       and r.get("reference_rel_stderr") is not None), None)
        noise[aov] = _finite_or_none(stderr)
    reference = output_dir(root, stage, REFERENCE, "default", image_frame)
    reference_settings = {}
    if (reference / AOVS_FILE).exists():

        try:
            _, meta = read_layers(reference / AOVS_FILE)
        except OSError as exc:
            raise GipipeError(str(exc)) from None
        try:
            reference_settings = json.loads(meta.get("gipipe:settings", "{}"))
        except json.JSONDecodeError:
            reference_settings = {}
    images, exposure = _write_side_files(root, stage, aovs, runs, image_frame)
    notes = []
    diffuse = sorted({r["backend"] for r in rows if r.get("reference_materials") == "diffuse"})
    if any(r.get("reference_materials") == "principled" for r in rows) and diffuse:
        notes.append("materials: the reference renders some materials principled (metallic or "
                     "glossy); " + ", ".join(diffuse) + " shade every material Lambertian and "
                     "are scored against a materials=diffuse reference (metrics.csv column "
                     "reference_materials)")

    return {"name": stage, "width": first["width"], "height": first["height"], "notes": notes,
            "warnings": read_warnings(root, stage),
            "reference_spp": first.get("reference_spp"), "reference_rel_stderr": noise,
            "reference_settings": reference_settings, "aovs": aovs, "runs": run_data,
            "ranking": {aov: rank_runs(rows, aov, [r for r in ranking_rows if r["aov"] == aov])
                        for aov in aovs},
            "pareto": [{**{k: p[k] for k in ("backend", "preset", "aov", "metric", "time_ms",
                                             "error", "on_front")},
                        "flicker": _finite_or_none(p.get("flicker"))} for p in pareto],
            "images": images, "exposure": exposure, "shot": shot, "image_frame": image_frame,
            "thumbs": _thumbnails(root, stage, aovs, runs, image_frame)}


# The frame column of the rows a stage's tables show: a single frame's (empty), a shot's mean
# over frames and its whole-shot flicker.
SUMMARY_FRAMES = (None, "", "mean", "shot")
SHOT_ERROR_METRICS = ("mse_debiased", "mse")   # the per-frame plot's error, first one present


def shot_frames(rows: list[dict]) -> list[str]:
    """The frame labels of a stage's rows, in time order (empty when it is not a shot)."""
    labels = {r.get("frame") for r in rows} - {None, "", SHOT_FRAME, *FRAME_AGGREGATES}
    return sorted(labels, key=_frame_time)


def _frame_time(label: str) -> float:
    """The time code of a frame label (f0003 -> 3, f-0002.5 -> -2.5)."""
    try:
        return float(label[1:])
    except ValueError:
        return math.inf


def _shot_series(rows: list[dict], frames: list[str]) -> dict:
    """{"frames": labels, "series": {aov: {"metric", "region", "runs": [{"label", "error":
    [per frame], "flicker": [per frame; None for the first]}]}}} for the per-frame plot."""
    index = {label: i for i, label in enumerate(frames)}
    series = {}
    for aov in sorted({r["aov"] for r in rows}):
        mine = [r for r in rows if r["aov"] == aov and r.get("frame") in index
                and r["backend"] != NOISE_BACKEND]
        region = _preferred_region({r["region"] for r in mine})
        metric = next((m for m in SHOT_ERROR_METRICS if any(
            r["metric"] == m and r["region"] == region for r in mine)), None)
        if metric is None:
            continue
        runs = {}
        for r in mine:
            if r["region"] != region or r["metric"] not in (metric, "flicker"):
                continue
            entry = runs.setdefault(f"{r['backend']}/{r['preset']}", {
                "error": [None] * len(frames), "flicker": [None] * len(frames)})
            key = "error" if r["metric"] == metric else "flicker"
            entry[key][index[r["frame"]]] = _finite_or_none(r["value"])
        series[aov] = {"metric": metric, "region": region,
                       "runs": [{"label": label, **values}
                                for label, values in sorted(runs.items())]}
    return {"frames": frames, "series": series}


def _run_metrics(rows: list[dict]) -> dict:
    """{aov: {region: {metric: value}, "resolved": bool | None}} of one run."""
    out: dict[str, dict] = {}
    for r in rows:
        entry = out.setdefault(r["aov"], {"resolved": None})
        entry.setdefault(r["region"], {})[r["metric"]] = _finite_or_none(r["value"])
        if r["region"] == "all" and r["metric"] == "mse" and r.get("resolved") is not None:
            entry["resolved"] = r["resolved"]
    return out


def _preferred_region(regions) -> str | None:
    """The region a ranking is stated over: ``surfaces`` (what measures GI, when the score has
    it), else ``all`` pixels."""
    return next((r for r in RANK_REGIONS if r in regions), next(iter(sorted(regions)), None))


def rank_runs(rows: list[dict], aov: str, ranking_rows: list[dict] | None = None) -> list[dict]:
    """The backends of one stage's ``aov``, best first.

    Each entry: {backend, preset, rank, region, metric, value, stderr, confident, next}, where
    ``next`` compares this place with the one after it: {verdict, z, delta, se, heavy_tailed}
    from ``rankings.csv``'s pair row (``verdict`` ``a_better`` or ``tie``), None without one.
    With ``rankings.csv`` rows the order is theirs (ascending debiased MSE, ``mse_a``/``mse_b``);
    without, the ``mse_debiased`` (else ``mse``) rows of ``metrics.csv``, lowest first, the
    reference-noise row left out. ``confident`` is the ``resolved`` verdict (None: unknown)."""
    mine = [r for r in rows if r["aov"] == aov and r["backend"] != NOISE_BACKEND]
    pairs = [r for r in (ranking_rows or []) if r.get("aov") == aov]
    region = _preferred_region({r["region"] for r in pairs} if pairs
                               else {r["region"] for r in mine})
    pairs = [r for r in pairs if r.get("region") == region]
    present = {r["metric"] for r in mine if r["region"] == region}
    metric = next((m for m in RANK_METRICS if m in present), None)
    by_run = {(r["backend"], r["preset"], r["metric"]): r for r in mine if r["region"] == region}
    if pairs:
        error = {}
        for p in pairs:
            error[(p["a"], p["a_preset"])] = p.get("mse_a")
            error[(p["b"], p["b_preset"])] = p.get("mse_b")
        order = sorted(error, key=lambda run: (error[run] is None, error[run] or 0.0, run))
        values = error
        metric = "mse_debiased"
    else:
        if metric is None:
            return []
        order = sorted(((b, p) for b, p, m in by_run if m == metric),
                       key=lambda run: (by_run[run + (metric,)]["value"], run))
        values = {run: by_run[run + (metric,)]["value"] for run in order}
    pair_of = {(p["a"], p["a_preset"], p["b"], p["b_preset"]): p for p in pairs}
    ranking = []
    for place, run in enumerate(order, start=1):
        following = order[place] if place < len(order) else None
        # Tied pairs may list either run as a (their MSEs are equal).
        pair = (pair_of.get(run + following) or pair_of.get(following + run)) if following \
            else None
        mse_row = by_run.get(run + (metric,)) if metric else None
        stderr_row = by_run.get(run + ("mse_stderr",))
        ranking.append({
            "backend": run[0], "preset": run[1], "rank": place, "region": region,
            "metric": metric, "value": _finite_or_none(values.get(run)),
            "stderr": _finite_or_none(stderr_row["value"]) if stderr_row else None,
            "confident": mse_row.get("resolved") if mse_row else None,
            "next": None if pair is None else {
                k: pair.get(k) for k in ("verdict", "z", "delta", "se", "heavy_tailed")}})
    return ranking


def _thumbnails(root: Path, stage: str, aovs: list[str], runs, frame: str | None = None) -> dict:
    """{aov: {"backend/preset": relative PNG path}} for the PNGs score wrote (of ``frame``, a
    shot's frame label, when given)."""
    out = {}
    for aov in aovs:
        found = {}
        for backend, preset in [(REFERENCE, "default")] + list(runs):
            png = output_dir(root, stage, backend, preset, frame) / f"{aov}.png"
            if png.exists():
                found[f"{backend}/{preset}"] = png.relative_to(root).as_posix()
        out[aov] = found
    return out


# --------------------------------------------------------------------------------------------
# Image side files (report/img/...): the EXR's pixels for the viewer
# --------------------------------------------------------------------------------------------

def encode_pixels(data: np.ndarray) -> dict:
    """(h, w) or (h, w, c) float -> {width, height, channels, dtype, encoding, data}.

    Values: little-endian float16 when every value fits it, float32 otherwise. Bytes: split
    into byte planes (every value's byte 0, then every byte 1, ...: the sign and exponent bytes
    of neighbouring pixels repeat, so this compresses), zlib-deflated, base64 (``encoding``
    ``"shuffle-deflate"``; the page inflates them with the browser's DecompressionStream). That
    halves HDR radiance side files against plain float16. NaN/Inf are refused (score never
    writes them; a side file with them would show values that are not there)."""
    data = np.asarray(data, dtype=np.float32)
    if not np.all(np.isfinite(data)):
        raise GipipeError(f"{int(np.count_nonzero(~np.isfinite(data)))} non-finite pixel values")
    h, w = data.shape[:2]
    channels = 1 if data.ndim == 2 else data.shape[2]
    wide = bool(data.size) and float(np.max(np.abs(data))) > FLOAT16_MAX
    values = np.ascontiguousarray(data.astype("<f4" if wide else "<f2")).ravel()
    planes = values.view(np.uint8).reshape(-1, values.itemsize).T.tobytes()
    return {"width": w, "height": h, "channels": channels, "dtype": "f4" if wide else "f2",
            "encoding": "shuffle-deflate",
            "data": base64.b64encode(zlib.compress(planes, 6)).decode("ascii")}


def decode_pixels(payload: dict) -> np.ndarray:
    """`encode_pixels`' inverse: the (h, w) or (h, w, c) float32 array (as the page sees it)."""
    dtype = np.dtype("<f4" if payload["dtype"] == "f4" else "<f2")
    planes = np.frombuffer(zlib.decompress(base64.b64decode(payload["data"])), np.uint8)
    values = planes.reshape(dtype.itemsize, -1).T.copy().view(dtype).ravel()
    shape = (payload["height"], payload["width"]) + \
        (() if payload["channels"] == 1 else (payload["channels"],))
    return values.astype(np.float32).reshape(shape)


def _side_file(path: Path, key: str, pixels: np.ndarray) -> None:
    payload = encode_pixels(pixels)
    write_text(path, f"gipipeReport.loaded({json.dumps(key)}, {json.dumps(payload)});\n")


def _write_side_files(root: Path, stage: str, aovs: list[str], runs,
                      frame: str | None = None) -> tuple[dict, dict]:
    """Side files of every (run, aov) image, error map and FLIP map (the error maps are score's
    own, so the viewer shows the error that was measured), of ``frame`` for a shot; returns
    ({"backend/preset": {aov: {"image" | "error" | "flip": rel path}}}, {aov: default exposure
    in stops})."""
    images: dict[str, dict] = {}
    exposure = {}
    for backend, preset in [(REFERENCE, "default")] + [r for r in runs
                                                        if r != (REFERENCE, "default")]:
        folder = output_dir(root, stage, backend, preset, frame)
        target = root / "report" / "img" / safe_name(stage) / safe_name(backend) / \
            safe_name(preset)
        label = f"{backend}/{preset}"
        sources = [(folder / AOVS_FILE, aov, aov, f"{aov}.js") for aov in aovs]
        for aov in aovs:
            sources += [(folder / f"errors_{aov}.exr", layer, aov, f"{kind}_{aov}.js")
                        for layer, kind in ERROR_LAYERS.items()]
        layers_cache: dict[Path, dict] = {}
        for exr, layer, aov, name in sources:
            if not exr.exists():
                continue
            out = target / name
            rel = out.relative_to(root).as_posix()
            fresh = out.exists() and out.stat().st_mtime >= exr.stat().st_mtime
            need_exposure = backend == REFERENCE and layer == aov
            if fresh and not need_exposure:
                images.setdefault(label, {}).setdefault(aov, {})[
                    ERROR_LAYERS.get(layer, "image")] = rel
                continue
            if exr not in layers_cache:
                try:
                    layers_cache[exr] = read_layers(exr)[0]
                except OSError as exc:
                    raise GipipeError(str(exc)) from None
            pixels = layers_cache[exr].get(layer)
            if pixels is None:
                continue
            if need_exposure:
                exposure[aov] = _default_exposure(aov, pixels)
            if not fresh:
                try:
                    _side_file(out, rel, pixels)
                except GipipeError as exc:
                    raise GipipeError(f"{exr}: layer {layer}: {exc}") from None
            images.setdefault(label, {}).setdefault(aov, {})[
                ERROR_LAYERS.get(layer, "image")] = rel
    return images, exposure


def _default_exposure(aov: str, pixels: np.ndarray) -> float:
    """Stops that put the reference's 99th percentile at display white (as score's PNGs do);
    0 for AO, which is in [0, 1] already."""
    if aov == "ao" or not pixels.size:
        return 0.0
    p99 = float(np.percentile(pixels, 99))
    return round(-math.log2(p99), 2) if p99 > 1.0 else 0.0
