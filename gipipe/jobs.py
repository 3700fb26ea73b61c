"""The job model of a batch (``gipipe score``, ``gipipe sweep``): job identities, the one key
function, the records and locks on disk, and the two executors that run the same job graph, in
this process (`run_local`) or on a Dask cluster (`run_dask`).

The graph, per stage: a root job (the score's reference, which every other job of the stage
reads), then the jobs the root lists (`StageGraph.jobs`), independent of each other. A
`StageGraph` does the work of its jobs (`gipipe.scoring.score.StageJobs`); this module decides when
and where they run, records them and turns a failure into one line.

A job is a `JobId`, one field per dimension (stage, backend, preset, and a shot's frame). Its
record and its lock:

    DIR/_jobs/<stage>/<backend>/<preset>.json    the finished job's record, written atomically
    DIR/_jobs/<stage>/<backend>/.<preset>.lock   its ``fcntl.flock`` while it runs
    DIR/_jobs/<stage>/<backend>/<preset>/<frame>.json   the same for a frame of a shot

A record holds ``key`` (`job_key` of everything the job's output depends on), the job's fields
and what it produced (metric ``rows``, and whatever else the graph adds). A rerun skips every job
whose record has the same key, so a killed batch resumes to the output an uninterrupted one
writes; two processes on one ``DIR`` take the lock, so no job runs twice at once.

`job_key` is the one key function: a sha256 of the inputs the caller names plus `code_versions`
(the gipipe version and the ``code_version`` each backend declares: the reference's
``REFERENCE_VERSION``, the bake's ``BAKE_VERSION``; this module asks the registry and imports
no backend). Job records, the reference cache (`gipipe.backends.mitsuba.cache`), the bake's
lightmaps and Dask task names are keyed by it, so bumping any code version invalidates every
one of them.

Executors. `run_local` runs each stage's root, then its jobs, on the calling thread: first those
no other process holds, then it waits for the rest. `run_dask` submits each root, then the jobs
of a stage once its root is done. On a Dask worker every job body runs on one dedicated thread
per process (`_job_thread`): an EGL context is current on the thread that made it and Dask runs
tasks on executor threads, so a worker with several threads still renders one job at a time,
with one GL context for its lifetime. Both executors catch a failing job (``GIPIPE_DEBUG=1``
re-raises it) and report it as one line (`job_failure`, `stage_failure`); the other jobs still
run.
"""
from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import os
import socket
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple, Protocol

import numpy as np

from gipipe import __version__
from gipipe.backends.registry import available_backends, get_backend
from gipipe.errors import GipipeError
from gipipe.io.atomic import write_json
from gipipe.io.outputs import safe_name

JOBS_DIR = "_jobs"
ROOT_PRIORITY = 10   # Dask: roots first, every other job of a stage waits on its root


# --------------------------------------------------------------------------------------------
# Identity and key
# --------------------------------------------------------------------------------------------

class JobId(NamedTuple):
    """One job of a batch. A new dimension (a frame, say) is one more field with a default of
    None: it joins the record's fields and its path (a None field is left out of the path, so
    the records of jobs without it keep theirs), and callers that key by JobId need no change."""

    stage: str
    backend: str
    preset: str
    frame: str | None = None   # a shot's frame label (`gipipe.shot.frame_label`)
    # A reference job's own sample count (sweep's convergence line): a parameter its preset
    # label (``spp<n>``) already tells apart, so it joins the record, not the path or label.
    spp: int | None = None

    @property
    def place(self) -> tuple:
        """The fields that name the job (every field but `spp`), for its path and label."""
        return self[:4]

    @property
    def label(self) -> str:
        """"backend/preset" (and every further field that is set), for logs and failures."""
        return "/".join(str(v) for v in self.place[1:] if v is not None)

    def fields(self) -> dict[str, Any]:
        return {k: v for k, v in self._asdict().items() if v is not None}

    def paths(self, out: str | Path) -> tuple[Path, Path]:
        """(record, lock) paths; every part `safe_name`-d so nothing lands outside ``out``."""
        parts = [safe_name(str(v)) for v in self.place if v is not None]
        base = Path(out) / JOBS_DIR / Path(*parts[:-1])
        return base / f"{parts[-1]}.json", base / f".{parts[-1]}.lock"


def job_paths(out: str | Path, *job) -> tuple[Path, Path]:
    """(record, lock) paths of ``JobId(*job)``."""
    return JobId(*job).paths(out)


def code_versions() -> dict[str, Any]:
    """The versions of the code whose change changes a job's output for the same inputs: the
    gipipe version and each registered backend's declared ``code_version`` (`Backend`), by
    backend name."""
    versions: dict[str, Any] = {"gipipe": __version__}
    for name in _versioned_backends():
        versions[name] = get_backend(name).code_version
    return versions


@functools.lru_cache(maxsize=None)
def _versioned_backends() -> tuple[str, ...]:
    """The registered backends that declare a code version (the set is fixed for a process;
    the versions themselves are read on every key)."""
    return tuple(name for name in sorted(available_backends())
                 if get_backend(name).code_version is not None)


def job_key(**inputs: Any) -> str:
    """sha256 (hex) of ``inputs`` and `code_versions`. Values: anything JSON writes, numpy
    arrays (by dtype, shape and bytes) and scalars, paths; anything else by its ``repr``."""
    text = json.dumps({"inputs": inputs, "code": code_versions()}, sort_keys=True,
                      default=_encode)
    return hashlib.sha256(text.encode()).hexdigest()


def _encode(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        data = np.ascontiguousarray(value)
        return {"dtype": str(data.dtype), "shape": list(data.shape),
                "sha256": hashlib.sha256(data.tobytes()).hexdigest()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return repr(value)


# --------------------------------------------------------------------------------------------
# Records and locks
# --------------------------------------------------------------------------------------------

def read_record(out: str | Path, job: JobId, key: str) -> dict | None:
    """The record of ``job`` if it exists and was made under ``key`` (else None)."""
    try:
        record = json.loads(job.paths(out)[0].read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("key") == key else None


def write_record(out: str | Path, job: JobId, key: str, rows: list[dict], **extra) -> dict:
    """Record ``job`` as finished (atomically) and return the record."""
    record = {"key": key, **job.fields(), "rows": rows, **extra}
    write_json(job.paths(out)[0], record)
    return record


@contextlib.contextmanager
def job_lock(out: str | Path, job: JobId, blocking: bool = True):
    """An exclusive advisory lock on ``job``; yields False (without waiting) when another
    process holds it and ``blocking`` is False."""
    path = job.paths(out)[1]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


# --------------------------------------------------------------------------------------------
# Failures: one line each
# --------------------------------------------------------------------------------------------

@dataclass
class JobFailure:
    """A job or stage that failed; ``message`` is one line naming the stage file (and job)."""

    message: str
    input_error: bool = False  # bad input (a stage): exit code 2


def one_line(exc: BaseException) -> str:
    return str(exc) if isinstance(exc, GipipeError) else \
        f"{type(exc).__name__}: {' '.join(str(exc).split())}"


def stage_failure(path, exc: Exception, root: str = "reference") -> JobFailure:
    """A stage that could not be loaded or whose root job failed: the stage file, then why."""
    if isinstance(exc, GipipeError):
        text = str(exc)
        return JobFailure(text if text.startswith(str(path)) else f"{path}: {text}",
                          exc.exit_code == 2)
    return JobFailure(f"{path}: {root}: {one_line(exc)}")


def job_failure(path, job: JobId, exc: Exception) -> JobFailure:
    return JobFailure(f"{path}: {job.label}: {one_line(exc)}")


def _debug() -> bool:
    return bool(os.environ.get("GIPIPE_DEBUG"))


# --------------------------------------------------------------------------------------------
# The graph an executor runs
# --------------------------------------------------------------------------------------------

class StageGraph(Protocol):
    """The jobs of one stage, as an executor sees them (`gipipe.scoring.score.StageJobs`)."""

    name: str
    records: list[dict]   # records of the jobs it ran or reused, the root's first
    ran: int              # jobs it ran
    skipped: int          # jobs whose record it reused

    def run_root(self) -> None: ...
    def jobs(self) -> list[JobId]: ...
    def run_job(self, job: JobId, blocking: bool) -> bool: ...   # False: held elsewhere
    def root_state(self) -> Any: ...          # what its jobs need of the root (picklable)
    def adopt(self, state: Any) -> None: ...  # take a root's state (another process ran it)
    def summary(self) -> dict: ...            # small plain data for the client (no images)


@dataclass
class StageDone:
    """A stage whose root ran: its records (the root's first) and the graph's
    `StageGraph.summary`."""

    path: str
    name: str
    records: list[dict]
    summary: dict


@dataclass
class Batch:
    """What an executor returns."""

    stages: list[StageDone] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    input_errors: bool = False
    ran: int = 0
    skipped: int = 0
    workers: dict[JobId, str] = field(default_factory=dict)   # Dask: who finished each job

    def fail(self, failure: JobFailure) -> None:
        self.failures.append(failure.message)
        self.input_errors = self.input_errors or failure.input_error


# --------------------------------------------------------------------------------------------
# The local executor
# --------------------------------------------------------------------------------------------

def run_local(paths, open_graph: Callable[[Path], StageGraph], progress,
              drive: Callable | None = None) -> Batch:
    """Run every stage's graph in this process. ``drive(graph, run_jobs)``, when given, runs a
    stage's jobs instead of one ``run_jobs(graph.jobs())`` (``--until-resolved`` runs rounds)."""
    batch = Batch()
    task = progress.add_task("stages", total=len(paths), unit="stages")
    for path in paths:
        progress.update(task, description=f"score {Path(path).name}")
        try:
            graph = open_graph(path)
            graph.run_root()
            jobs = graph.jobs()
        except Exception as exc:  # a broken stage fails itself, not the batch
            if _debug() and not isinstance(exc, GipipeError):
                raise
            batch.fail(stage_failure(path, exc))
            progress.advance(task)
            continue

        def run_jobs(jobs, graph=graph, path=path) -> None:
            _run_jobs_local(graph, jobs, path, batch, progress)

        if drive is None:
            run_jobs(jobs)
        else:
            drive(graph, run_jobs)
        batch.stages.append(StageDone(str(path), graph.name, list(graph.records),
                                      graph.summary()))
        batch.ran, batch.skipped = batch.ran + graph.ran, batch.skipped + graph.skipped
        progress.advance(task)
    return batch


def _run_jobs_local(graph: StageGraph, jobs: list[JobId], path, batch: Batch, progress) -> None:
    """Run ``jobs``: first those no other process holds, then wait for the rest."""
    job_task = progress.add_task(f"  {graph.name}", total=len(jobs), unit="jobs")
    deferred = []
    for blocking in (False, True):
        for job in (jobs if not blocking else deferred):
            progress.update(job_task, description=f"  {graph.name}: {job.label}")
            try:
                done = graph.run_job(job, blocking)
            except Exception as exc:  # one broken backend must not end the batch
                if _debug():
                    raise
                batch.fail(job_failure(path, job, exc))
                done = True
            if done:
                progress.advance(job_task)
            else:
                deferred.append(job)
    progress.remove_task(job_task)


# --------------------------------------------------------------------------------------------
# The Dask executor
# --------------------------------------------------------------------------------------------

_executor: ThreadPoolExecutor | None = None
_executor_lock = threading.Lock()


def _job_thread() -> ThreadPoolExecutor:
    """The one thread of this process that runs job bodies (GL context + Mitsuba state)."""
    global _executor
    with _executor_lock:
        if _executor is None:
            _executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gipipe-jobs")
        return _executor


def worker_name() -> str:
    """"worker tcp://host:port (hostname)" inside a Dask task's thread; else this process."""
    try:
        from distributed import get_worker

        return f"worker {get_worker().address} ({socket.gethostname()})"
    except (ImportError, ValueError):
        return f"process {os.getpid()} ({socket.gethostname()})"


@dataclass
class RootDone:
    """A stage's root job, done on a worker: the state its jobs adopt (held on the workers),
    and the small part the client needs (``summary``: no images)."""

    path: str
    state: Any
    summary: dict


def _root_body(open_graph, path: str, worker: str):
    try:
        graph = open_graph(path, worker)
        graph.run_root()
        jobs = graph.jobs()
    except Exception as exc:  # a broken root fails its stage, not the batch
        if _debug() and not isinstance(exc, GipipeError):
            raise
        return stage_failure(path, exc)
    return RootDone(path, graph.root_state(), {
        "name": graph.name, "record": graph.records[-1], "jobs": jobs, "ran": graph.ran > 0,
        "graph": graph.summary()})


def root_task(open_graph, path: str):
    """Dask task: the root job of a stage (run, or read back from its record)."""
    return _job_thread().submit(_root_body, open_graph, path, worker_name()).result()


def summary_task(root) -> dict:
    """Dask task: what the client needs of a root (`RootDone.summary`, or its failure)."""
    return {"failure": root} if isinstance(root, JobFailure) else root.summary


def _job_body(open_graph, root: RootDone, job: JobId, worker: str) -> dict:
    try:
        graph = open_graph(root.path, worker)
        graph.adopt(root.state)
        graph.run_job(job, blocking=True)
    except Exception as exc:  # one broken backend must not end the batch
        if _debug():
            raise
        return {"failure": job_failure(root.path, job, exc)}
    return {"record": graph.records[-1] if graph.records else None, "ran": graph.ran > 0,
            "worker": worker}


def job_task(open_graph, root: RootDone, job: JobId) -> dict:
    """Dask task: one job of a stage, given its root."""
    return _job_thread().submit(_job_body, open_graph, root, JobId(*job), worker_name()).result()


def task_name(kind: str, path: str, open_graph, job: JobId | None = None) -> str:
    """A deterministic Dask task key, ``gipipe-<kind>[-<backend>-<preset>]-<stage>-<hash>``
    (`job_key` of the stage file, its mtime and size, the graph's options and the job): two
    clients scoring the same job share one task (and one root); a stage edited since gets new
    keys."""
    try:
        stat = os.stat(path)
        version = [stat.st_mtime_ns, stat.st_size]
    except OSError:  # the client need not see the stage; the worker reports it
        version = None
    job = None if job is None else JobId(*job)
    key = job_key(kind=kind, stage_file=path, stage_version=version, graph=repr(open_graph),
                  job=None if job is None else list(job.place if job.spp is None else job))
    label = kind if job is None else \
        "-".join([kind, *(str(v) for v in job.place[1:] if v is not None)])
    return f"gipipe-{label}-{Path(path).stem}-{key}"


def run_dask(client, paths: list[str], open_graph, out: Path, progress, label: str) -> Batch:
    """Run every stage's graph on the cluster behind ``client``. ``open_graph(path, worker)``
    runs on the workers (picklable); roots go first (`ROOT_PRIORITY`), a stage's jobs are
    submitted when its root is done and take the root's future, so the root is computed once
    per cluster and Dask moves its state from worker to worker."""
    from distributed import as_completed

    batch = Batch()
    summaries, records, roots, remaining, meta = {}, {}, {}, {}, {}

    def count(result: dict, fresh: bool = False) -> None:
        # fresh: the job's record did not exist when it was submitted, so this batch made it,
        # also when a worker died after recording it and Dask ran the task again (that second
        # run reads the record and reports ran=False).
        made = bool(result["ran"] or (fresh and result.get("record") is not None))
        batch.ran, batch.skipped = batch.ran + made, batch.skipped + (not made)

    bar = progress.add_task(f"score on {label}", total=len(paths), unit="jobs")
    first = []
    for path in paths:
        root = client.submit(root_task, open_graph, path, priority=ROOT_PRIORITY,
                             key=task_name("reference", path, open_graph))
        summary = client.submit(summary_task, root, key=task_name("summary", path, open_graph),
                                priority=ROOT_PRIORITY)
        roots[path], meta[summary.key] = root, (path, None, False)
        first.append(summary)
    pending = as_completed(first, loop=client.loop)
    del first
    for future in pending:
        path, job, fresh = meta.pop(future.key)
        try:
            result = future.result()
        except Exception as exc:  # KilledWorker: the job killed every worker it met
            result = {"failure": JobFailure(f"{path}: {job.label if job else 'reference'}: "
                                            f"{one_line(exc)}")}
        future.release()
        if "failure" in result:
            batch.fail(result["failure"])
        elif job is None:  # a stage's root is done: submit its jobs
            summaries[path], records[path] = result, {}
            count(result)
            remaining[path] = len(result["jobs"])
            progress.update(bar, total=progress.tasks[bar].total + len(result["jobs"]))
            for stage_job in map(JobId._make, result["jobs"]):
                task = client.submit(job_task, open_graph, roots[path], stage_job,
                                     key=task_name("job", path, open_graph, stage_job))
                meta[task.key] = (path, stage_job, not stage_job.paths(out)[0].exists())
                pending.add(task)
        else:
            if result["record"] is not None:
                records[path][job] = result["record"]
                batch.workers[job] = result["worker"]
            count(result, fresh)
        if job is not None:
            remaining[path] -= 1
        if (job is None and "failure" in result) or remaining.get(path) == 0:
            roots.pop(path).release()  # the workers may drop the root's state now
        progress.update(bar, description=f"score on {label}: {Path(path).stem} "
                                         f"{job.label if job else 'reference'}")
        progress.advance(bar)
    for path in paths:
        if path in summaries:
            found = summaries[path]
            done = [records[path][job] for job in found["jobs"] if job in records[path]]
            batch.stages.append(StageDone(path, found["name"], [found["record"]] + done,
                                          found["graph"]))
    return batch
