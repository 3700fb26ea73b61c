"""The folder gate gives the same verdict on every CPU: the CI stages scored at every LLVM vector
width this machine can run (16 lanes as with AVX-512, 8 as with AVX2, 4 as with SSE; through
`tests/drjit_width.py`), each width in its own process with its own Dr.Jit kernel cache and
reference cache, and gated against a baseline made at another width, with the baseline's seed
and with other seeds: every run must pass. A change that makes the gate depend on the machine
again (a threshold that only one width meets, a zero variance that another width's rounding
breaks) fails here, on one machine.

Size: the stages of the Makefile's ``CI_SCORE`` at 32x32 and 256 spp with every backend and no
FLIP, whatever size ``make gate`` uses: what differs between widths is pixels (a primary ray
through a crease of the Cornell box, float32 rounding), and at 32x32 those pixels are the
largest share of the image, so this is the hardest size for the gate's outlier fraction and
the cheapest to render. Three scores of about 15-25 s each (2 cores), four gates.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import drjit_width
import pytest

import gipipe  # noqa: F401
from gipipe.backends.registry import available_backends

ROOT = Path(__file__).resolve().parents[1]

RESOLUTION = "32x32"
SPP = 256


def _ci_stages() -> list[str]:
    """The stages `make gate` scores (the Makefile's CI_SCORE), so both stay the same."""
    text = (ROOT / "Makefile").read_text()
    block = re.search(r"^CI_SCORE\s*=(.*?)(?:\n(?!\t)|\Z)", text, re.S | re.M)
    return re.findall(r"stages/\S+\.usda", block.group(1)) if block else []


def _score(root: Path, width: int, seed: int) -> Path:
    """One score of the CI stages at ``width`` lanes in a fresh process and caches."""
    name = f"w{width}s{seed}"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DRJIT_CACHE_DIR": str(root / f"drjit{width}"),
           "GIPIPE_CACHE": str(root / f"cache-{name}")}
    out = root / name
    done = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "drjit_width.py"), str(width), "score",
         *_ci_stages(), "--resolution", RESOLUTION, "--spp", str(SPP), "--seed", str(seed),
         "--no-flip", "--out", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"width {width}: exit {done.returncode}\n{done.stderr[-3000:]}"
    return out


def _failing(report) -> list[str]:
    return [f"{f.label} {f.status} value={f.value} z={f.z}" for f in report.findings if f.fails]


@pytest.mark.slow
def test_every_vector_width_and_seed_passes_against_another_widths_baseline(tmp_path):
    from gipipe.scoring.gate import gate_folder, write_folder_baseline

    widths = drjit_width.available_widths()
    if len(widths) < 2:
        pytest.skip("Dr.Jit's jit_llvm_set_target is not exported, or this CPU runs only "
                    f"{widths or 'no'} LLVM vector width(s): nothing to compare")
    if "reference" not in available_backends():
        pytest.skip("needs the reference backend (Mitsuba)")
    assert _ci_stages(), "no stages found in the Makefile's CI_SCORE"
    base_width = 8 if 8 in widths else widths[-1]
    others = [w for w in widths if w != base_width]
    # The baseline's seed at another width (the repeat signal must hold there), and another
    # seed at the last width (a new Monte Carlo estimate on another CPU).
    runs = {(base_width, 0): _score(tmp_path, base_width, 0),
            (others[0], 0): _score(tmp_path, others[0], 0),
            (others[-1], 1): _score(tmp_path, others[-1], 1)}
    first = write_folder_baseline(runs[(base_width, 0)], tmp_path / "baseline")
    second = write_folder_baseline(runs[(others[0], 0)], tmp_path / "baseline-other")
    verdicts = {}
    for (width, seed), out in runs.items():
        if (width, seed) != (base_width, 0):
            verdicts[f"width {width} seed {seed} vs width {base_width}"] = gate_folder(out, first)
        if (width, seed) != (others[0], 0):
            verdicts[f"width {width} seed {seed} vs width {others[0]}"] = gate_folder(out, second)
    failed = {name: _failing(report) for name, report in verdicts.items() if not report.passed}
    assert not failed, failed
    # The repeat signal was applied (same seed) and the reference was judged in every run.
    report = verdicts[f"width {others[0]} seed 0 vs width {base_width}"]
    assert any(f.key[-1] == "moved_fraction" for f in report.findings)
    assert all(any(f.key[1] == "reference" and f.key[-1] == "pooled_z" for f in r.findings)
               for r in verdicts.values())
