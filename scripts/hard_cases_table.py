"""Score every backend on every hard case and write the ranking tables of docs/hard-cases.md.

    .venv/bin/python scripts/hard_cases_table.py [--out out/hard] [--spp 512] [--backends a,b]

Runs ``gipipe score stages/hard --out OUT --spp SPP`` (each backend's default preset, each
stage's authored resolution; reruns resume), checks every written ``aovs.exr`` for the bounds of
every backend (finite, AO in [0, 1], radiance >= 0), and replaces what lies between the markers
``<!-- hard-cases-table:begin -->`` and ``<!-- hard-cases-table:end -->`` of docs/hard-cases.md
with one table per (AOV, region): per case the backends from lowest debiased MSE up, each
neighbour pair with its delta +- SE and z, ``<`` where the pair is decided and ``~`` where it
is a tie (`gipipe.scoring.score.ranking_text`). The ``surfaces`` tables are the score's
``rankings.csv`` as written (its Sidak family: every row of the file); the ``edges`` tables rank
the same images over the edge band (`gipipe.scoring.score.stage_rankings`), decided as a family of
their own. The prose around the markers (what fails and why) is written by hand.

    .venv/bin/python scripts/hard_cases_table.py --leak [--out out/leak] [--spp 256]

scores the leak stages (``LEAK_STAGES``: closed rooms, one dark) with every backend instead and
replaces what lies between ``<!-- leak-table:begin -->`` and ``<!-- leak-table:end -->`` with
their ``leak`` rows (docs/scoring.md, "Leak") beside each backend's indirect error and costs.
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import gipipe  # noqa: E402,F401
from gipipe.io.exr import read_layers  # noqa: E402

STAGES = ROOT / "stages" / "hard"
LEAK_STAGES = (ROOT / "stages" / "two_rooms.usda", ROOT / "stages" / "corridor_door.usda")
DOC = ROOT / "docs" / "hard-cases.md"
BEGIN, END = "<!-- hard-cases-table:begin -->", "<!-- hard-cases-table:end -->"
LEAK_BEGIN, LEAK_END = "<!-- leak-table:begin -->", "<!-- leak-table:end -->"
# (aov, region): the tables, in this order
TABLES = [("ao", "surfaces"), ("ao", "edges"), ("direct", "surfaces"), ("indirect", "surfaces"),
          ("beauty", "surfaces"), ("beauty", "edges")]
TITLES = {"surfaces": "surfaces (no background, no emitter)",
          "edges": "3-pixel band around depth discontinuities"}


def run_score(out: Path, spp: int, backends: str | None, stages=(STAGES,)) -> None:
    cmd = [sys.executable, "-m", "gipipe", "score", *map(str, stages), "--out", str(out),
           "--spp", str(spp)]
    if backends:
        cmd += ["--backends", backends]
    print("$", " ".join(cmd), flush=True)
    code = subprocess.call(cmd, cwd=ROOT)
    if code not in (0, 1):       # 1: some rows unresolved or a backend failed; still tabulate
        raise SystemExit(f"gipipe score exited {code}")


def read_rankings(out: Path) -> list[dict]:
    """rankings.csv's rows, numbers as floats."""
    with open(out / "rankings.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for key in ("mse_a", "mse_b", "delta", "se", "z", "z_threshold"):
            row[key] = float(row[key])
        row["equivalent"] = row["equivalent"] == "true"
    return rows


def edge_rankings(out: Path, stages: list[str], reference_spp: dict) -> list[dict]:
    """The pairs of every stage ranked over its ``edges`` band, decided as one family."""
    from gipipe.jobs import JOBS_DIR
    from gipipe.io.regions import read_regions
    from gipipe.scoring.score import decide_rankings, stage_rankings

    rows = []
    for stage in stages:
        records = [json.loads(p.read_text()) for p in sorted((out / JOBS_DIR / stage).glob("*/*.json"))]
        rows += stage_rankings(out, stage, records, "default", read_regions(out, stage),
                               reference_spp.get(stage), region_names=("edges",))
    return decide_rankings(rows)


def bounds_check(out: Path) -> dict[tuple[str, str], str]:
    """(stage, backend) -> "ok" or what is wrong with its aovs.exr."""
    verdicts = {}
    for exr in sorted(out.glob("*/*/*/aovs.exr")):
        stage, backend = exr.parts[-4], exr.parts[-3]
        layers, _ = read_layers(exr)
        problems = []
        for name, data in layers.items():
            if not np.all(np.isfinite(data)):
                problems.append(f"{name} NaN/Inf")
            elif name == "ao" and (data.min() < 0 or data.max() > 1):
                problems.append("ao outside [0, 1]")
            elif not name.endswith("_var") and name != "ao" and data.min() < 0:
                problems.append(f"{name} < 0")
        verdicts[(stage, backend)] = "ok" if not problems else ", ".join(problems)
    return verdicts


def tables(rankings: list[dict], verdicts: dict) -> str:
    from gipipe.scoring.score import ranking_text

    groups = defaultdict(list)
    for row in rankings:
        groups[(row["aov"], row["region"], row["stage"])].append(row)
    stages = sorted({r["stage"] for r in rankings})
    thresholds = {region: ", ".join(sorted({f"{r['z_threshold']:.2f}" for r in rankings
                                              if r["region"] == region}))
                  for region in ("surfaces", "edges")}
    counts = {region: sum(r["region"] == region for r in rankings)
              for region in ("surfaces", "edges")}
    spp = ", ".join(sorted({str(r["reference_spp"]) for r in rankings}))
    lines = [f"Reference: `gipipe score stages/hard --spp {spp}` (default presets, authored "
             "resolutions; the references sample pixel centres, docs/scoring.md). Per case the "
             "backends from lowest debiased MSE up, and between neighbours: `=` where the pair "
             "is equivalent (\\|delta\\| + 2 SE under 1 % of the larger MSE + 1e-7: the same "
             "error for any practical purpose), `<` where it is decided (\\|z\\| above the "
             f"two-sided Sidak threshold at family-wise 0.01: {thresholds['surfaces']} over the "
             f"{counts['surfaces']} `surfaces` pairs of rankings.csv, {thresholds['edges']} over "
             f"the {counts['edges']} `edges` pairs), `~` where it is a tie; with delta = "
             "MSE(left) - MSE(right) +- its standard error, and z. No row: the region holds no "
             "pixel of the case, or fewer than two backends give the AOV.", ""]
    for aov, region in TABLES:
        cases = [s for s in stages if (aov, region, s) in groups]
        if not cases:
            continue
        lines += [f"**{aov}, {TITLES[region]}**", "", "| case | lowest MSE | ranking |",
                  "|---|---|---|"]
        for case in cases:
            group = groups[(aov, region, case)]
            lowest = min(min(r["mse_a"], r["mse_b"]) for r in group)
            lines.append(f"| {case} | {lowest:.2g} | {ranking_text(group)} |")
        lines.append("")
    lines += ["**Bounds (finite, AO in [0, 1], radiance >= 0) of every aovs.exr**", ""]
    bad = {k: v for k, v in verdicts.items() if v != "ok"}
    lines.append(f"{len(verdicts) - len(bad)} of {len(verdicts)} renders within bounds." +
                 ("" if not bad else " Out of bounds: " +
                  "; ".join(f"{s}/{b}: {v}" for (s, b), v in sorted(bad.items())) + "."))
    return "\n".join(lines)


def leak_table(out: Path) -> str:
    """The leak rows of OUT's metrics.csv: per stage and run, leak and leak_rel (+- their noise
    band), the indirect debiased MSE over the surfaces, time per frame and one-off bake."""
    from gipipe.io.csv import read_metrics
    from gipipe.scoring.metrics import DARK_REGION, LEAK_DARK_FRACTION

    rows = read_metrics(out / "metrics.csv")
    runs = sorted({(r["stage"], r["backend"], r["preset"]) for r in rows})
    value = {(r["stage"], r["backend"], r["preset"], r["region"], r["aov"], r["metric"]): r
             for r in rows}
    size = sorted({f"{r['width']}x{r['height']}" for r in rows})
    leaking = {r["backend"] for r in rows if r["region"] == DARK_REGION}
    without = sorted({r["backend"] for r in rows} - leaking)
    spp = sorted({str(r["reference_spp"]) for r in rows if r["reference_spp"]})
    lines = [f"Reference: `gipipe score {' '.join(p.relative_to(ROOT).as_posix() for p in LEAK_STAGES)}"
             f" --spp {', '.join(spp)}` at {', '.join(size)} (`scripts/hard_cases_table.py "
             "--leak`; default presets). `leak`: the backend's mean indirect radiance over the "
             "surfaces the reference sees dark (received light under "
             f"{LEAK_DARK_FRACTION * 100:g} % of the stage's mean), `leak_rel` that over the "
             "stage's mean received light (a backend that matches the reference stays under "
             f"{LEAK_DARK_FRACTION:g}), each +- its noise band; `reference-noise`: the second "
             "reference over the first one's dark region, the floor at this spp. No indirect "
             f"AOV, so no leak row: {', '.join(without) or 'none'}.", "",
             "| stage | backend/preset | leak | leak_rel | indirect MSE (surfaces) | ms per "
             "frame | bake ms |", "|---|---|---|---|---|---|---|"]

    def cell(row) -> str:
        if row is None:
            return "-"
        band = row.get("noise_band")
        return f"{row['value']:.3g}" + ("" if band is None else f" +- {band:.2g}")

    for stage, backend, preset in runs:
        key = (stage, backend, preset, DARK_REGION, "indirect")
        leak, rel = value.get((*key, "leak")), value.get((*key, "leak_rel"))
        if leak is None:
            continue
        mse = value.get((stage, backend, preset, "surfaces", "indirect", "mse_debiased"))
        time_ms = "-" if leak["time_ms"] is None else f"{leak['time_ms']:.0f}"
        bake_ms = "-" if not leak["bake_ms"] else f"{leak['bake_ms']:.0f}"
        lines.append(f"| {stage} | {backend}/{preset} | {cell(leak)} | {cell(rel)} | "
                     f"{'-' if mse is None else format(mse['value'], '.3g')} | {time_ms} | "
                     f"{bake_ms} |")
    return "\n".join(lines)


def write_doc(text: str, begin: str = BEGIN, end: str = END) -> None:
    doc = DOC.read_text() if DOC.exists() else f"# Hard cases\n\n{begin}\n{end}\n"
    if begin not in doc or end not in doc:
        doc += f"\n{begin}\n{end}\n"
    head, rest = doc.split(begin, 1)
    _, tail = rest.split(end, 1)
    DOC.write_text(f"{head}{begin}\n{text}\n{end}{tail}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "hard")
    parser.add_argument("--spp", type=int, default=512)
    parser.add_argument("--backends", default=None, help="comma-separated (default: all)")
    parser.add_argument("--no-render", action="store_true", help="tabulate OUT as it is")
    parser.add_argument("--leak", action="store_true",
                        help="score and tabulate the leak stages instead (default OUT out/leak)")
    args = parser.parse_args(argv)
    if args.leak:
        out = ROOT / "out" / "leak" if args.out == parser.get_default("out") else args.out
        if not args.no_render:
            run_score(out, args.spp, args.backends, LEAK_STAGES)
        text = leak_table(out)
        write_doc(text, LEAK_BEGIN, LEAK_END)
        print(text)
        print(f"wrote {DOC}")
        return 0
    if not args.no_render:
        run_score(args.out, args.spp, args.backends)
    surfaces = [r for r in read_rankings(args.out) if r["region"] == "surfaces"]
    spp = {r["stage"]: int(r["reference_spp"]) for r in surfaces if r["reference_spp"]}
    edges = edge_rankings(args.out, sorted({r["stage"] for r in surfaces}), spp)
    text = tables(surfaces + edges, bounds_check(args.out))
    write_doc(text)
    print(text)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
