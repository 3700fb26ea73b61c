"""Batches over a Dask cluster: ``gipipe score/sweep --scheduler ADDRESS``.

The same job graph as a local run (`gipipe.scoring.score.StageJobs`), run by `gipipe.jobs.run_dask`
on the workers of a running ``dask scheduler`` instead of this process: the same jobs, keys,
records, locks and output contract. This module holds what is particular to a cluster: the
connection, the checks a worker makes before it opens a stage, and a worker's long-lived state.
Without ``--scheduler`` nothing here is imported and no Dask process exists (the embedded
default).

The task graph, per stage::

    reference(stage) --> summary(stage)             small: job list, resolution, spp; to client
          |
          +--> job(stage, reference-noise, default)
          +--> job(stage, ssao, default)           each takes the reference *future*: the
          +--> ...                                 reference is rendered once per cluster, and
                                                   Dask moves it from worker to worker

The reference task also computes the stage's regions (edge band and surfaces, from one render of
geometry AOVs), which every job reuses.
The client never loads a stage or touches an image: it receives job records (metric rows), and
`gipipe.scoring.score.run_score` builds ``metrics.csv`` from them as it does for a local run, so the
two CSVs hold the same rows and values (timings aside).

Assumptions a cluster must meet (docs/cluster.md):

- **A shared filesystem.** Stage files (and everything they reference) and ``--out`` are read
  and written by the workers at the *same absolute path* the client names. A worker that
  cannot read a stage, or cannot see ``--out``, fails that stage with one line naming itself,
  the path and this assumption.
- **The same gipipe on every worker** (checked: a worker with another ``gipipe.__version__``,
  or none, stops the batch before it starts).

Per-process state: a worker process keeps one GL context (`gipipe.backends.gl.context`, a
process singleton) and one Mitsuba variant (`gipipe.backends.mitsuba.translate.set_variant`,
idempotent) for its lifetime. An EGL context is current on the thread that created it only,
and Dask runs tasks on executor threads, so every job body runs on one dedicated thread per
process (`gipipe.jobs`); a worker with several Dask threads then still renders one job at a time.

A worker that dies mid-job (killed, out of memory, machine lost): the scheduler reschedules
the job elsewhere (up to Dask's ``distributed.scheduler.allowed-failures``, default 3 deaths
per task, then the job is reported as failed). Its ``flock`` died with the process and its
record was never written (records are written atomically, at the end), so the retry starts
clean. If the reference's result was only on the dead worker, Dask recomputes the reference
task, which finds its record and reads the reference back from ``--out`` instead of path
tracing it again.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

from gipipe import __version__
from gipipe.backends.gl.context import context_id
from gipipe.errors import GipipeError
from gipipe.jobs import Batch, one_line, run_dask
from gipipe.scene import load_stage
from gipipe.scoring.score import ScoreOptions, StageJobs, resume_point

CONNECT_TIMEOUT_S = 30     # a scheduler that does not answer in 30 s is not there
WORKER_WAIT_S = 120        # workers started next to the scheduler may still be importing
SCENES_KEPT = 4            # loaded scenes a worker keeps (a stage's jobs reuse its scene)


class ClusterError(GipipeError):
    """The cluster cannot run the batch (no scheduler, no workers, a mismatched worker)."""


# --------------------------------------------------------------------------------------------
# Worker side
# --------------------------------------------------------------------------------------------

_scenes: dict[tuple, object] = {}


@dataclass(frozen=True)
class WorkerStages:
    """Opens a stage's `StageJobs` on a worker (`gipipe.jobs.run_dask`'s ``open_graph``), its
    scene loaded once per worker process. Raises a one-line `GipipeError` when this worker
    cannot read the stage or see --out (the shared-filesystem assumption)."""

    options: ScoreOptions
    # --until-resolved: the reference's spp this round; None: the stage's resume point
    # (`gipipe.scoring.score.resume_point`, the same on every worker until the client records a
    # round)
    spp: int | None = None

    def __call__(self, path, worker: str) -> StageJobs:

        # path: a stage file, or a `gipipe.shot.ShotFrame` (os.PathLike: its stage file)
        stage_path, out = Path(path), Path(self.options.out)
        time = getattr(path, "time", None)
        if not os.access(stage_path, os.R_OK) or not stage_path.is_file():
            raise GipipeError(f"{stage_path}: {worker} cannot read this stage; stages must "
                              "be on a filesystem every worker mounts at the same path "
                              "(docs/cluster.md)")
        if not out.is_dir() or not os.access(out, os.W_OK):
            raise GipipeError(f"{out}: {worker} cannot write --out; it must be on a "
                              "filesystem every worker mounts at the same path "
                              "(docs/cluster.md)")
        stat = stage_path.stat()
        key = (str(stage_path), stat.st_mtime_ns, stat.st_size, self.options.resolution, time)
        if key not in _scenes:
            while len(_scenes) >= SCENES_KEPT:
                _scenes.pop(next(iter(_scenes)))
            _scenes[key] = load_stage(stage_path, time=time, resolution=self.options.resolution)
        stage = StageJobs(path, self.options, scene=_scenes[key])
        if self.options.until_resolved:
            stage.spp = self.spp if self.spp is not None else resume_point(stage)[0]
        return stage


def process_state(dask_worker=None) -> dict:
    """This worker process's long-lived state, for ``client.run`` (tests, diagnostics): pid,
    the id of its GL context (None before its first GL job), its Mitsuba variant, and the keys
    of the tasks it is executing now."""
    import sys


    variant = getattr(sys.modules.get("mitsuba"), "variant", None)
    try:  # client.run calls this on the event loop, maybe while a job imports mitsuba
        variant = variant() if callable(variant) else None
    except Exception:
        variant = None
    executing = [] if dask_worker is None else \
        sorted(str(task.key) for task in dask_worker.state.executing)
    return {"pid": os.getpid(), "gl_context": context_id(), "mitsuba_variant": variant,
            "executing": executing, "gipipe": __version__}


def _worker_version() -> str:
    return __version__


# --------------------------------------------------------------------------------------------
# Client side
# --------------------------------------------------------------------------------------------

def connect(address: str):
    """A `distributed.Client` on ``address`` with at least one worker running this gipipe."""
    try:
        from distributed import Client
    except ImportError as exc:
        raise ClusterError(f"--scheduler needs Dask ({exc}); fix: pip install "
                           "'dask[distributed]'") from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"--scheduler {address}: no Dask scheduler answers "
                           f"({' '.join(str(exc).split())[:160]}); start one with "
                           "`dask scheduler` (docs/cluster.md)") from None
    try:
        client.wait_for_workers(1, timeout=WORKER_WAIT_S)
    except TimeoutError:
        client.close()
        raise ClusterError(f"--scheduler {address}: no worker joined in {WORKER_WAIT_S} s; "
                           f"start some with `dask worker {address}` (docs/cluster.md)") from None
    try:
        versions = client.run(_worker_version)
    except Exception as exc:
        client.close()
        raise ClusterError(f"--scheduler {address}: a worker cannot run gipipe "
                           f"({one_line(exc)[:160]}); install the same gipipe on every "
                           "worker (docs/cluster.md)") from None
    wrong = {w: v for w, v in versions.items() if v != __version__}
    if wrong:
        client.close()
        worker, version = next(iter(wrong.items()))
        raise ClusterError(f"--scheduler {address}: {worker} runs gipipe {version}, this "
                           f"client {__version__}; install the same version everywhere")
    return client


def run_on_cluster(paths, options: ScoreOptions, progress, drive_rounds=None) -> tuple[Batch, Path]:
    """(the batch, the absolute --out) of ``paths``' job graphs run on the cluster at
    ``options.scheduler``. Workers see absolute paths (the shared filesystem) and run their
    jobs in-process. ``drive_rounds(paths, run_round, out)``, when given, runs
    ``--until-resolved``'s rounds (`gipipe.scoring.score.until_resolved_rounds`) on one client:
    ``run_round(paths, spp)`` is one `run_dask` batch with the reference at that spp."""
    out = Path(options.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    worker_options = dataclasses.replace(options, out=out, scheduler=None)
    stage_paths = [_absolute(p) for p in paths]
    client = connect(options.scheduler)

    def run_round(round_paths, spp=None) -> Batch:
        return run_dask(client, round_paths, WorkerStages(worker_options, spp), out, progress,
                        options.scheduler)

    try:
        if drive_rounds is not None:
            return drive_rounds(stage_paths, run_round, out), out
        return run_round(stage_paths), out
    finally:
        client.close()


def _absolute(unit):
    """A batch unit with its stage file as an absolute path (a `gipipe.shot.ShotFrame` keeps
    its time code and label)."""
    path = str(Path(unit).resolve())
    return unit._replace(path=path) if hasattr(unit, "_replace") else path
