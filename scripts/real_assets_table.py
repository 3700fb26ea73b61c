"""Load, render and score every real production asset; write docs/real-assets.md.

    nice .venv/bin/python scripts/real_assets_table.py [--root DIR] [--scratch DIR]
        [--resolution 48x27] [--spp 16] [--backends a,b] [--no-write]

``--root`` defaults to ``real/`` under `tests.conftest.external_root` (``$GIPIPE_EXTERNAL_SCENES``
or ``../shared/external``). Everything runs in this process, through the same entry points the
command line uses, so a refusal or failure reads as a user would see it:

1. **Which files are stages.** Every ``.usd``/``.usda``/``.usdc``/``.usdz`` under the root is
   opened as a layer (`Sdf.Layer`, no composition) and its sublayer, reference and payload
   arcs, in every prim and variant spec, are collected. A file is a *stage* when no other file
   composes it, or when such a stage places it by reference (an asset placed in a scene is an
   asset in its own right: ``Teapot.usd`` in ``DrawModes.usd``). Files reached only as a
   sublayer, a payload body, or from a component (the Teapot's payload, material and geometry
   layers) are *components*: they get ``gipipe info`` only. Textures and ``.mtlx`` files are
   not USD layers and are not listed.
2. ``gipipe info --json FILE`` (`gipipe.cli.main`): exit code and warnings (what is not read).
3. **What a user does before scoring**: a stage without a camera gets ``gipipe configure FILE
   --frame``; a stage that asks for no effect gets ``--effects ao,direct,indirect,emission``,
   both written ``--into`` a scratch layer that sublayers the asset (the asset is untouched).
4. ``gipipe score`` (`gipipe.scoring.score.run_score`), once per registered approximation
   (`gipipe.backends.registry.available_backends`) at ``--resolution`` and ``--spp`` (the
   reference's samples per pixel), FLIP off, each backend's default preset, into one scratch
   folder per stage (the reference is rendered once and reused by the later calls). A backend
   is *refused* when score skips it (a logged reason: it produces none of the stage's effects,
   or it is not available) and *failed* when score records a failure; ``NaN`` marks a
   non-finite value in any metric row or rendered AOV. The time is the render's ``time_ms``
   (for the bake: the bake plus one frame), not the scoring.

The reference cache is a fresh folder per stage under the scratch folder, so every reference
time is a render (`-` marks one served by the cache: a run before the cache was per stage).
``--redraw`` rewrites the doc from the ``table.json`` an earlier run left in ``--scratch``.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
DOC = ROOT / "docs" / "real-assets.md"
ALL_EFFECTS = ["ao", "direct", "indirect", "emission"]


# --------------------------------------------------------------------------------------------
# Which files are stages
# --------------------------------------------------------------------------------------------

def layer_arcs(path: Path) -> list[tuple[str, Path]]:
    """(arc, file) for every sublayer, reference and payload the layer at ``path`` authors (in
    any prim or variant spec), files resolved against the layer's folder; [] when unreadable."""
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(str(path))
    if layer is None:
        return []
    arcs = [("sublayer", p) for p in layer.subLayerPaths]

    def items(list_op) -> list:
        return [*list_op.explicitItems, *list_op.prependedItems, *list_op.appendedItems,
                *list_op.addedItems]

    def visit(spec_path) -> None:
        spec = layer.GetObjectAtPath(spec_path)
        if not isinstance(spec, (Sdf.PrimSpec, Sdf.VariantSpec)):
            return
        prim = spec.primSpec if isinstance(spec, Sdf.VariantSpec) else spec
        arcs.extend(("reference", r.assetPath) for r in items(prim.referenceList) if r.assetPath)
        arcs.extend(("payload", p.assetPath) for p in items(prim.payloadList) if p.assetPath)

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return [(arc, (path.parent / asset).resolve()) for arc, asset in arcs]


def classify(files: list[Path]) -> tuple[list[Path], dict[Path, str]]:
    """(stages, {component: why}) by the rule of the module doc, step 1."""
    known = {f.resolve(): f for f in files}
    parents: dict[Path, list[tuple[str, Path]]] = {f: [] for f in known}
    for f in known:
        for arc, target in layer_arcs(f):
            if target in parents and target != f:
                parents[target].append((arc, f))
    roots = {f for f, ps in parents.items() if not ps}
    stages = {f for f, ps in parents.items()
              if f in roots or all(arc == "reference" and p in roots for arc, p in ps)}
    components = {}
    for f in sorted(set(known) - stages):
        arc, parent = parents[f][0]
        components[known[f]] = f"{arc} of {parent.name}"
    return sorted(known[f] for f in stages), components


# --------------------------------------------------------------------------------------------
# gipipe info, configure and score, in this process
# --------------------------------------------------------------------------------------------

def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``gipipe ARGV`` run in this process."""
    from gipipe.cli import main

    out, err = io.StringIO(), io.StringIO()
    handler = logging.StreamHandler(err)
    logging.getLogger().addHandler(handler)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main([str(a) for a in argv])
    finally:
        logging.getLogger().removeHandler(handler)
    return code, out.getvalue(), err.getvalue()


class Captured(logging.Handler):
    """The gipipe logger's records while a score runs (a skipped backend is logged)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.messages: list[str] = []

    def emit(self, record) -> None:
        self.messages.append(record.getMessage())


def short(text: str, limit: int = 160) -> str:
    text = " ".join(str(text).split()).replace("|", "\\|")
    return text if len(text) <= limit else text[:limit - 1] + "…"


def finite_rows(rows: list[dict]) -> bool:
    for row in rows:
        for key in ("value", "reference_non_finite"):
            value = row.get(key)
            if key == "reference_non_finite" and value:
                return False
            if isinstance(value, float) and not math.isfinite(value):
                return False
    return True


def finite_outputs(folder: Path) -> bool:
    import numpy as np

    from gipipe.render import read_result

    if not (folder / "aovs.exr").is_file():
        return True
    result = read_result(folder)
    return all(np.all(np.isfinite(aov.data)) for aov in result.aovs.values())


def score_one(stage: Path, backend: str, out: Path, resolution, spp: int) -> dict:
    """One ``gipipe score --backends BACKEND`` call: outcome, reason, ms."""
    from gipipe.backends.registry import get_backend
    from gipipe.errors import GipipeError
    from gipipe.io.outputs import output_dir
    from gipipe.scoring.score import ScoreOptions, run_score

    options = ScoreOptions(out=out, backends=(backend,), resolution=resolution, spp=spp,
                           flip=False)
    captured = Captured()
    logger = logging.getLogger("gipipe")
    logger.addHandler(captured)
    start = time.perf_counter()
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            summary = run_score([stage], options)
    except GipipeError as exc:
        return {"outcome": "refused", "reason": short(exc), "ms": None}
    except Exception as exc:  # a traceback is a bug: keep its one line for the table
        return {"outcome": "failed", "reason": short(f"{type(exc).__name__}: {exc}"),
                "ms": None, "bug": True}
    finally:
        logger.removeHandler(captured)
    wall_s = time.perf_counter() - start
    if summary.failures:
        text = summary.failures[-1]
        bug = "internal" in text or "Error:" in text
        return {"outcome": "failed", "reason": short(text), "ms": None, "bug": bug,
                "wall_s": wall_s}
    rows = [r for r in summary.rows if r["backend"] == backend]
    if not rows:
        skipped = [m for m in captured.messages if "skipped" in m or "unavailable" in m]
        return {"outcome": "refused", "reason": short(skipped[-1] if skipped else
                                                      "no rows and no reason logged"),
                "ms": None, "wall_s": wall_s}
    stage_name = summary.rows[0]["stage"]
    preset = rows[0]["preset"]
    folder = output_dir(out, stage_name, backend, preset, None)
    finite = finite_rows(rows) and finite_outputs(folder)
    reference_ms = next((float(r["time_ms"]) for r in summary.rows
                         if r["backend"] == "reference" and r.get("time_ms")), None)
    if reference_ms is None:
        record = out / "_jobs" / stage_name / "reference" / "default.json"
        if record.is_file():
            reference_ms = json.loads(record.read_text()).get("time_ms")
    return {"outcome": "ok" if finite else "NaN", "reason": "" if finite else
            "non-finite value in a metric or AOV", "ms": float(rows[0]["time_ms"]),
            "bake_ms": rows[0].get("bake_ms"), "wall_s": wall_s, "bug": not finite,
            "reference_ms": reference_ms,
            "aovs": sorted({r["aov"] for r in rows}),
            "reference_materials": rows[0].get("reference_materials")}


def reference_ms_of(out: Path) -> float | None:
    """The reference render's ms from its job record (a shot's: its first frame's)."""
    records = [*out.glob("_jobs/*/reference/default.json"),
               *sorted(out.glob("_jobs/*/reference/default/*.json"))]
    for record in records:
        return json.loads(record.read_text()).get("time_ms")
    return None


def prepare(stage: Path, info: dict, scratch: Path, effects: list[str] | None = None,
            suffix: str = "") -> tuple[Path, list[str]]:
    """The layer to score and the configure steps taken (module doc, step 3); ``effects``:
    ask for these whatever the stage asks for."""
    from gipipe.configure import configure_stage

    steps, frame = [], info["camera"] is None
    if frame:
        steps.append("--frame")
    if effects is None and not info["effects"]["requested"]:
        effects = ALL_EFFECTS
    if effects is not None:
        steps.append("--effects " + ",".join(effects))
    if not steps:
        return stage, steps
    layer = scratch / "layers" / f"{slug(stage)}{suffix}_gipipe.usda"
    layer.parent.mkdir(parents=True, exist_ok=True)
    configure_stage(stage, effects=effects, frame=frame, into=layer)
    return layer, steps


def slug(path: Path) -> str:
    return "_".join(path.with_suffix("").parts[-2:]).replace(" ", "_")


# --------------------------------------------------------------------------------------------
# The document
# --------------------------------------------------------------------------------------------

def cell(result: dict) -> str:
    if "after_effects" in result:
        return f"{result['outcome']}; {cell(result['after_effects'])}*"
    if result["outcome"] == "ok":
        ms = result["ms"]
        text = f"ok {ms:.0f}" if ms is not None else "ok"
        if result.get("bake_ms"):
            text += f" (bake {result['bake_ms']:.0f})"
        return text
    return result["outcome"]


def grouped(warnings: list[str]) -> list[str]:
    """Warnings of the form "/prim/path: what" that differ only in the prim, as one line
    naming the first prim and how many there are; others as they are, in order."""
    groups: dict[str, list[str]] = {}
    for warning in warnings:
        prim, sep, what = warning.partition(": ")
        key = what if sep and prim.startswith("/") else warning
        groups.setdefault(key, []).append(prim if key != warning else "")
    lines = []
    for what, prims in groups.items():
        if len(prims) == 1 or not prims[0]:
            lines.append(f"{prims[0]}: {what}" if prims[0] else what)
        else:
            lines.append(f"{prims[0]} and {len(prims) - 1} more prims: {what}")
    return lines


def write_doc(path: Path, assets: list[dict], components: list[dict], meta: dict) -> None:
    backends = meta["backends"]
    lines = [
        "# Real production assets: what loads, renders and scores",
        "",
        "Every USD stage under `../shared/external/real/` (its README), through `gipipe info`, "
        "`gipipe configure` where the asset lacks a camera or effects, and `gipipe score` with "
        "each registered backend. Written by `scripts/real_assets_table.py` (its docstring says "
        "how stages are told from components and what a user would have done); do not edit "
        "the tables by hand.",
        "",
        f"- command: `{meta['command']}`",
        f"- {meta['resolution'][0]}x{meta['resolution'][1]} px, reference {meta['spp']} spp, "
        "FLIP off, every backend's default preset; times are each render's `time_ms` "
        "(the bake's includes its bake, given in brackets), measured on a shared machine, so "
        "compare them only within a row",
        f"- machine: {meta['machine']}; load average {meta['load_before']} before and "
        f"{meta['load_after']} after; {meta['wall_s']:.0f} s wall in all",
        f"- date: {meta['date']}"
        + (f"; the warnings below re-read by `gipipe info` on {meta['warnings_date']}"
           if meta.get("warnings_date") else ""),
        "",
        "## Outcome and render time (ms) per asset and backend",
        "",
        "`info` is `gipipe info`'s exit code; `configured` the `gipipe configure ... --into` "
        "flags a user needs before scoring; `reference` the reference render (the score's "
        "first job). ok = scored, refused = score skipped it (reason below), failed = score "
        "recorded a failure, NaN = a non-finite metric or AOV; `-` in `reference`: the "
        "reference came from the reference cache (the same scene content as a row above). "
        "The bake's time in brackets is its first bake of that geometry and lighting in this "
        "process (identical content is served from its in-process lightmap cache). "
        "`refused; ok 5*`: refused "
        "because the stage asks for none of the backend's effects; then scored after what the "
        "refusal says to do, `gipipe configure FILE --effects ao,direct,indirect,emission "
        "--into LAYER` (plus `--frame` where the asset has no camera).",
        "",
        "| asset | info | configured | reference | " + " | ".join(backends) + " |",
        "|---|---|---|---|" + "---|" * len(backends),
    ]
    for a in assets:
        ref = f"{a['reference_ms']:.0f}" if a.get("reference_ms") is not None else "-"
        cells = [cell(a["scores"][b]) if b in a["scores"] else "-" for b in backends]
        lines.append(f"| `{a['name']}` | {a['info_code']} | {' '.join(a['steps']) or '-'} | "
                     f"{ref} | " + " | ".join(cells) + " |")
    reasons = [(a["name"], b, r) for a in assets for b, r in a["scores"].items()
               if r["outcome"] != "ok"]
    if reasons:
        lines += ["", "Why a cell is not ok:", ""]
        for name, b, r in reasons:
            lines.append(f"- `{name}` / {b}: {r['outcome']}: {r['reason']}")
            after = r.get("after_effects")
            if after is not None and after["outcome"] != "ok":
                lines.append(f"  - after `--effects`: {after['outcome']}: {after['reason']}")
    lines += ["", "## Components (info only)", "",
              "Layers that other files compose (module doc of the script): they load on their "
              "own, but are not scenes to score.", "",
              "| file | composed as | info | warnings |", "|---|---|---|---|"]
    for c in components:
        lines.append(f"| `{c['name']}` | {c['why']} | {c['info_code']} | {len(c['warnings'])} |")
    lines += ["", "## What is not read, per asset", "",
              "`gipipe info`'s warnings on each stage (the asset as it is, before configure); "
              "each names a feature gipipe does not read and the prim it is on.", "",
              "Partial opacity (`opacityThreshold` 0 with `opacity` below 1, from a constant "
              "or a texture's alpha, as McUsd's stained glass) is rendered, so it is not named "
              "here: stochastic transparency in the reference and the bake (a ray stops with "
              "probability opacity), an 8 x 8 ordered dither in the GL backends' cutout path "
              "(docs/reference.md, docs/realtime.md).", ""]
    for a in assets + components:
        lines.append(f"### `{a['name']}`")
        lines.append("")
        if a["info_code"] != 0:
            lines.append(f"- not loaded: {a['info_error']}")
        lines += [f"- {short(w, 400)}" for w in grouped(a["warnings"])] or ["- (no warnings)"]
        lines.append("")
    path.write_text("\n".join(lines).rstrip() + "\n")


# --------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    from conftest import external_root

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    found = external_root()
    parser.add_argument("--root", type=Path, default=found / "real" if found else None)
    parser.add_argument("--scratch", type=Path, default=None)
    parser.add_argument("--resolution", default="48x27")
    parser.add_argument("--spp", type=int, default=16)
    parser.add_argument("--backends", default=None)
    parser.add_argument("--only", default=None, help="substring of the stages to run")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--redraw", action="store_true",
                        help="rewrite the doc from SCRATCH/table.json of an earlier run")
    args = parser.parse_args(argv)
    if args.redraw:
        saved = json.loads((args.scratch / "table.json").read_text())
        if "components" not in saved:    # a run from before components were saved
            files = sorted(p for p in args.root.rglob("*") if p.suffix in USD_SUFFIXES)
            saved["components"] = []
            for path, reason in classify(files)[1].items():
                code, out, _ = run_cli(["info", "--json", path])
                saved["components"].append(
                    {"name": str(path.relative_to(args.root)), "why": reason, "info_code": code,
                     "warnings": json.loads(out)["warnings"] if code == 0 else []})
        # What is not read is what `gipipe info` says now (cheap), the table what the run found.
        for entry in saved["assets"]:
            if entry.get("reference_ms") is None:
                entry["reference_ms"] = reference_ms_of(
                    args.scratch / "score" / slug(args.root / entry["name"]))
        for entry in saved["assets"] + saved["components"]:
            code, out, _ = run_cli(["info", "--json", args.root / entry["name"]])
            entry["info_code"], entry["warnings"] = code, (json.loads(out)["warnings"]
                                                           if code == 0 else [])
        saved["meta"]["warnings_date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        write_doc(DOC, saved["assets"], saved["components"], saved["meta"])
        return 0
    if args.root is None or not args.root.is_dir():
        print("no real/ folder: set GIPIPE_EXTERNAL_SCENES or provide ../shared/external",
              file=sys.stderr)
        return 2
    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="gipipe-real-"))
    scratch.mkdir(parents=True, exist_ok=True)
    os.environ["GIPIPE_CACHE"] = str(scratch / "cache")
    logging.basicConfig(level=logging.INFO, format="gipipe: %(message)s", stream=sys.stderr)

    from gipipe.backends.registry import available_backends
    from gipipe.cli import parse_resolution

    resolution = parse_resolution(args.resolution)
    backends = ([b.strip() for b in args.backends.split(",")] if args.backends else
                [b for b in available_backends() if b != "reference"])
    files = sorted(p for p in args.root.rglob("*") if p.suffix in USD_SUFFIXES and p.is_file())
    stages, why = classify(files)
    if args.only:
        stages = [s for s in stages if args.only in str(s)]
    load_before = " ".join(f"{v:.1f}" for v in os.getloadavg())
    start = time.perf_counter()

    def info_of(path: Path) -> dict:
        code, out, err = run_cli(["info", "--json", path])
        data = json.loads(out) if code == 0 else None
        return {"name": str(path.relative_to(args.root)), "info_code": code, "data": data,
                "warnings": data["warnings"] if data else [],
                "info_error": short(err.strip().splitlines()[-1] if err.strip() else "")}

    components = []
    for path, reason in why.items():
        components.append({**info_of(path), "why": reason})
    assets = []
    for path in stages:
        asset = {**info_of(path), "steps": [], "scores": {}}
        assets.append(asset)
        print(f"{asset['name']}: info exit {asset['info_code']}, "
              f"{len(asset['warnings'])} warnings", file=sys.stderr, flush=True)
        if asset["info_code"] != 0:
            continue
        try:
            layer, asset["steps"] = prepare(path, asset["data"], scratch)
        except Exception as exc:
            asset["steps"] = [f"configure failed: {short(exc)}"]
            continue
        out = scratch / "score" / slug(path)
        # A cache per stage: a stage whose content equals an earlier one's still renders.
        os.environ["GIPIPE_CACHE"] = str(scratch / "cache" / slug(path))
        for backend in backends:
            result = score_one(layer, backend, out, resolution, args.spp)
            asset["scores"][backend] = result
            if asset.get("reference_ms") is None:
                asset["reference_ms"] = reference_ms_of(out)
            print(f"  {backend}: {result['outcome']} {result.get('ms')} {result['reason']}",
                  file=sys.stderr, flush=True)
        # A backend refused because the stage asks for none of its effects: do what the
        # refusal says (configure --effects into a layer) and score that layer too.
        unasked = [b for b, r in asset["scores"].items()
                   if r["outcome"] == "refused" and "produces none of the effects" in r["reason"]]
        if unasked and asset["steps"] != ["--effects " + ",".join(ALL_EFFECTS)]:
            layer = prepare(path, asset["data"], scratch, effects=ALL_EFFECTS,
                            suffix="_all_effects")[0]
            for backend in unasked:
                result = score_one(layer, backend, out.with_name(out.name + "_all_effects"),
                                   resolution, args.spp)
                asset["scores"][backend]["after_effects"] = result
                print(f"  {backend} after --effects: {result['outcome']} {result.get('ms')} "
                      f"{result['reason']}", file=sys.stderr, flush=True)
    wall_s = time.perf_counter() - start
    meta = {"backends": backends, "resolution": resolution, "spp": args.spp,
            "command": "nice .venv/bin/python scripts/real_assets_table.py --resolution "
                       f"{args.resolution} --spp {args.spp}"
                       + (f" --backends {args.backends}" if args.backends else "")
                       + (f" --only {args.only}" if args.only else ""),
            "machine": f"{platform.node() or 'host'}, {os.cpu_count()} CPU cores "
                       f"({platform.processor() or platform.machine()})",
            "load_before": load_before,
            "load_after": " ".join(f"{v:.1f}" for v in os.getloadavg()),
            "wall_s": wall_s, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    components = [{k: v for k, v in c.items() if k != "data"} for c in components]
    (scratch / "table.json").write_text(json.dumps(
        {"assets": [{k: v for k, v in a.items() if k != "data"} for a in assets],
         "components": components, "meta": meta}, indent=1, default=str))
    if not args.no_write:
        write_doc(DOC, assets, components, meta)
        print(f"wrote {DOC}", file=sys.stderr)
    if args.scratch is None:
        shutil.rmtree(scratch / "cache", ignore_errors=True)
    print(f"scratch: {scratch}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
