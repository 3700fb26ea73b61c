"""gipipe score on a Dask cluster (gipipe/distributed.py).

A real `distributed.LocalCluster` of two worker processes (one thread each) scores two tiny
stages (24x24, 16 spp, ssao + gtao); one worker is SIGKILLed in the middle of a job. The batch
must finish with the job retried on another worker, nothing lost or recorded twice, and a
``metrics.csv`` equal to the local run's (every column but the timings). The local run goes
through the CLI in a subprocess that reports which modules it imported: no Dask at all.
"""
from __future__ import annotations

import csv
import fcntl
import io
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rich.console import Console

import gipipe  # noqa: F401  (before mitsuba, as everywhere)
from gipipe.scoring import score
from gipipe.distributed import process_state, run_on_cluster
from gipipe.jobs import JobId, job_paths
from gipipe.scoring.score import ScoreOptions

from conftest import registered_backends

ROOT = Path(__file__).resolve().parents[1]
STAGES = [ROOT / "stages" / "wall_foot.usda", ROOT / "stages" / "lone_plane.usda"]
# Two cheap ones: a screen-space backend renders a G-buffer and a few full-screen passes.
BACKENDS = tuple(registered_backends(lambda b: b.screen_space)[:2])
RESOLUTION, SPP = (24, 24), 16
TIMINGS = {"time_ms", "bake_ms"}   # the only columns two runs may disagree on


def run_score(stages, options, console=None):
    """`gipipe.scoring.score.run_score` with the executor the CLI wires for ``--scheduler``."""
    return score.run_score(stages, options, console,
                           run_on_cluster if options.scheduler else None)


BATCH_TIMEOUT_S = 150

LOCAL_RUN = """
import sys
from gipipe.cli import main
code = main(sys.argv[1:])
print("DASK_MODULES", sorted(m for m in sys.modules if m.split(".")[0] in ("dask", "distributed")))
sys.exit(code)
"""


def metric_rows(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return [{k: v for k, v in row.items() if k not in TIMINGS}
                for row in csv.DictReader(handle)]


def quiet() -> Console:
    return Console(file=io.StringIO(), width=160)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The embedded default: ``gipipe score`` without --scheduler, its own reference cache."""
    base = tmp_path_factory.mktemp("local")
    env = {**os.environ, "GIPIPE_CACHE": str(base / "cache")}
    command = [sys.executable, "-c", LOCAL_RUN, "score", *map(str, STAGES), "--backends",
               ",".join(BACKENDS), "--resolution", "x".join(map(str, RESOLUTION)),
               "--spp", str(SPP), "--out", str(base / "out")]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return base / "out", done.stdout + done.stderr


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Two worker processes, one thread each; always shut down, whatever the tests do."""
    from distributed import Client, LocalCluster

    cache = tmp_path_factory.mktemp("cluster-cache")
    local = LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                         dashboard_address=":0", silence_logs=logging.ERROR,
                         env={"GIPIPE_CACHE": str(cache)})
    try:
        client = Client(local, set_as_default=False)
        try:
            yield local, client
        finally:
            client.close()
    finally:
        local.close()


def _options(out: Path, address: str, stages_backends=BACKENDS) -> ScoreOptions:
    return ScoreOptions(out=out, backends=stages_backends, resolution=RESOLUTION, spp=SPP,
                        scheduler=address)


def _kill_inside_job(client, job: tuple[str, str, str], runner: threading.Thread,
                     deadline_s: float = 90) -> tuple[str, int]:
    """Wait until a worker executes ``job`` (stage, backend, preset), SIGKILL its process, and
    return (its address, pid)."""
    prefix = "gipipe-job-{1}-{2}-{0}-".format(*job)  # gipipe.jobs.task_name's keys
    stop = time.monotonic() + deadline_s
    while time.monotonic() < stop and runner.is_alive():
        for address, state in client.run(process_state).items():
            if any(key.startswith(prefix) for key in state["executing"]):
                os.kill(state["pid"], signal.SIGKILL)
                return address, state["pid"]
        time.sleep(0.02)
    raise AssertionError(f"no worker started {job} in {deadline_s} s")


def _gone(pid: int, wait_s: float = 10) -> bool:
    """True once ``pid`` no longer runs (its nanny reaps it)."""
    import psutil

    stop = time.monotonic() + wait_s
    while time.monotonic() < stop:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        time.sleep(0.1)
    return False


def test_local_run_imports_no_dask(local_run):
    out, output = local_run
    assert "DASK_MODULES []" in output
    assert (out / "metrics.csv").exists()


def test_killed_worker_mid_batch_loses_nothing(local_run, cluster, tmp_path):
    local, client = cluster
    local_out, output = local_run
    local_jobs = int(re.search(r"(\d+) jobs run", output).group(1))
    out = tmp_path / "cluster"
    victim = ("wall_foot", BACKENDS[0], "default")
    record, lock = job_paths(out, *victim)
    lock.parent.mkdir(parents=True)
    result = {}
    runner = threading.Thread(daemon=True, target=lambda: result.update(
        summary=run_score(STAGES, _options(out, local.scheduler_address), console=quiet())))
    # The test holds the victim job's flock, so the worker that starts the job waits inside
    # it (its task executing, nothing rendered or recorded yet) until killed: a kill in the
    # middle of a job at a known moment, not a race against 50 ms renders.
    with open(lock, "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        runner.start()
        killed_address, killed_pid = _kill_inside_job(client, victim, runner)
        assert not record.exists()
        time.sleep(0.5)  # let the scheduler see the death and hand the job to another worker
    runner.join(BATCH_TIMEOUT_S)
    assert not runner.is_alive(), f"the batch did not finish in {BATCH_TIMEOUT_S} s"
    assert _gone(killed_pid)
    summary = result["summary"]
    assert summary.failures == [] and summary.exit_code == 0
    assert record.exists()
    assert summary.workers[JobId(*victim)] != \
        f"worker {killed_address} ({socket.gethostname()})"
    # Every job recorded exactly once (a reference recomputed after the kill reads its record).
    assert summary.jobs_run == local_jobs
    assert metric_rows(out / "metrics.csv") == metric_rows(local_out / "metrics.csv")


def test_each_worker_keeps_one_gl_context_and_mitsuba_variant(cluster, tmp_path):
    local, client = cluster
    states = []
    for run in range(2):
        summary = run_score(STAGES[1:], _options(tmp_path / f"run{run}",
                                                 local.scheduler_address), console=quiet())
        assert summary.exit_code == 0, summary.failures
        states.append(client.run(process_state))
    first, second = states
    with_gl = [a for a in first if first[a]["gl_context"] is not None and a in second]
    assert with_gl, first
    for address in with_gl:
        assert second[address]["pid"] == first[address]["pid"]
        assert second[address]["gl_context"] == first[address]["gl_context"]
    for state in second.values():
        assert state["mitsuba_variant"] in (None, "llvm_ad_rgb")
    assert any(state["mitsuba_variant"] == "llvm_ad_rgb" for state in second.values())


def test_worker_that_cannot_read_a_stage_fails_in_one_line(cluster, tmp_path):
    local, client = cluster
    missing = tmp_path / "not-mounted" / "elsewhere.usda"
    summary = run_score([missing, STAGES[1]], _options(tmp_path / "out", local.scheduler_address,
                                                       ("ssao",)), console=quiet())
    assert summary.exit_code == 2
    [line] = summary.failures
    assert "\n" not in line and line.startswith(str(missing))
    assert "worker tcp://" in line and "same path" in line
    assert {r["stage"] for r in summary.rows} == {"lone_plane"}  # the other stage still scored


def test_until_resolved_on_the_cluster_decides_as_the_local_loop_and_resumes(cluster, tmp_path):
    """The client drives the rounds, the workers build each round's reference from the sample
    batches recorded under --out: the same spp ladder and rankings as the loop in this process,
    and a rerun on the same --out traces no batch again."""
    local, _ = cluster
    # Every screen-space AO backend at 8x8 from 4 spp: a close pair keeps the loop going for
    # a few rounds (at 24x24, or with two of them, the first round decides everything).
    ao = tuple(registered_backends(lambda b: b.screen_space and "ao" in b.effects))
    common = dict(backends=ao, resolution=(8, 8), flip=False, seed=0, spp=4,
                  until_resolved=True)
    here = run_score(STAGES[:1], ScoreOptions(out=tmp_path / "here", **common), console=quiet())
    out = tmp_path / "there"
    options = ScoreOptions(out=out, scheduler=local.scheduler_address, **common)
    there = run_score(STAGES[:1], options, console=quiet())
    assert there.exit_code == 0 and here.exit_code == 0, (there.failures, here.failures)
    ladder = [r["spp"] for r in here.rounds["wall_foot"]]
    assert len(ladder) >= 2, "decided in the first round: nothing accumulated"
    assert [r["spp"] for r in there.rounds["wall_foot"]] == ladder
    assert (out / "rankings.csv").read_text() == (tmp_path / "here" / "rankings.csv").read_text()
    assert metric_rows(out / "metrics.csv") == metric_rows(tmp_path / "here" / "metrics.csv")
    # the pilot batches (batch-*), then one pixel batch per reference and round (pixels-*)
    batches = {p: p.stat().st_mtime_ns for pattern in ("batch-*.json", "pixels-*.json")
               for p in (out / "_jobs" / "wall_foot" / "reference").glob(pattern)}
    assert len(batches) == 2 * len(ladder)       # each round adds one batch per reference
    console = Console(file=io.StringIO(), width=200)
    again = run_score(STAGES[:1], options, console=console)
    assert f"resumed at {ladder[-1]} spp after {len(ladder) - 1} recorded round(s)" in \
        console.file.getvalue()
    assert [r["spp"] for r in again.rounds["wall_foot"]] == ladder
    assert {p: p.stat().st_mtime_ns for p in batches} == batches
    assert (out / "rankings.csv").read_text() == (tmp_path / "here" / "rankings.csv").read_text()


def test_a_preset_file_scores_on_the_cluster_as_in_this_process(cluster, tmp_path):
    """`ScoreOptions.preset_files` travels to the workers: the file's label and settings give
    the same rows there as here."""
    from gipipe.backends.registry import get_backend
    from gipipe.presets import score_presets, write_preset_file

    local, _ = cluster
    backend = BACKENDS[0]
    values = next(v for v in get_backend(backend).presets.values() if v)
    path = write_preset_file(tmp_path / "from-file.toml", backend, values)
    backends, presets, files = score_presets([path], None)
    rows = {}
    for where, address in (("here", None), ("cluster", local.scheduler_address)):
        out = tmp_path / where
        summary = run_score(STAGES, ScoreOptions(
            out=out, backends=backends, presets=presets, preset_files=files,
            resolution=RESOLUTION, spp=SPP, scheduler=address), console=quiet())
        assert not summary.failures, summary.failures
        rows[where] = metric_rows(out / "metrics.csv")
    labels = {r["preset"] for r in rows["here"] if r["backend"] == backend}
    assert labels == {"from-file"}
    assert rows["cluster"] == rows["here"]


def test_a_shot_scores_on_the_cluster_as_here_and_resumes(cluster, tmp_path):
    """Three frames of the hallway_walk camera path: every frame's jobs run on the workers,
    the CSV (frames, aggregates, flicker) equals this process's, a rerun reuses every job."""
    local, client = cluster
    walk = ROOT / "stages" / "hallway_walk.usda"

    def options(out, address=None):
        return ScoreOptions(out=out, backends=("gtao",), resolution=(24, 18), spp=4,
                            flip=False, frames="0:2", scheduler=address)

    here = run_score([walk], options(tmp_path / "here"), console=quiet())
    there = run_score([walk], options(tmp_path / "there", local.scheduler_address),
                      console=quiet())
    assert here.exit_code == there.exit_code == 0, there.failures
    assert metric_rows(tmp_path / "there" / "metrics.csv") == \
        metric_rows(tmp_path / "here" / "metrics.csv")
    frames = {r["frame"] for r in metric_rows(tmp_path / "there" / "metrics.csv")}
    assert frames == {"f0000", "f0001", "f0002", "mean", "worst", "shot"}
    again = run_score([walk], options(tmp_path / "there", local.scheduler_address),
                      console=quiet())
    assert again.jobs_run == 0 and again.jobs_skipped == there.jobs_run
