"""Progress of a long command, for a person at a terminal and for a CI log, and constant log text
printed once per run.

`batch_progress` yields the part of `rich.progress.Progress` the executors use (``add_task``,
``update``, ``advance``, ``remove_task``, ``tasks[task].total``). On a terminal it is a rich
bar per task: description, bar, done/total, elapsed, estimated remaining. Elsewhere (a CI log,
a pipe) it is a `LineProgress`: every `interval_s` seconds one line with the same figures,
written from a timer thread, so a render that takes minutes (a bake, a reference) still shows
that the run is alive and how far it is:

    gipipe: progress: score cornell_box.usda 0/2 stages; cornell_box: bake/default 3/8 jobs;
            elapsed 0:40, about 2:10 left

The estimate extrapolates the elapsed time from the fraction done: the outermost task's
completed units plus the fraction of the innermost one (a stage two-thirds through its jobs
counts two-thirds); before anything is done it says so rather than guess.

`OncePerRun` is the logging filter `gipipe.cli.main` installs for one command: a line (below
ERROR) it has already logged word for word is not logged again (a shot's frames, a reference
and its noise twin log the same lines), and the text in `ONCE_TEXTS` (the AO definition every
reference render states) is written out in full the first time and referred to after that.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from dataclasses import dataclass

from gipipe.scene.effects import AO_DEFINITION
from gipipe.errors import GipipeError

PROGRESS_INTERVAL_ENV = "GIPIPE_PROGRESS_INTERVAL"
# Seconds between two lines without a terminal: often enough that a CI job which stalls is seen
# within a minute, rare enough that a 10-minute sweep logs about 60 lines.
DEFAULT_INTERVAL_S = 10.0

# Constant text that every render of a kind logs: in full once per run, then the short form.
ONCE_TEXTS = ((AO_DEFINITION, "the AO definition above"),)


def interval_s() -> float:
    """The seconds between progress lines: ``$GIPIPE_PROGRESS_INTERVAL`` (> 0), else
    `DEFAULT_INTERVAL_S`; a value that is not a positive number is an error naming it."""
    text = os.environ.get(PROGRESS_INTERVAL_ENV)
    if text is None or not text.strip():
        return DEFAULT_INTERVAL_S
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise GipipeError(f"{PROGRESS_INTERVAL_ENV}={text!r}: expected seconds > 0, e.g. 30")
    return value


def clock(seconds: float) -> str:
    """``m:ss`` (``h:mm:ss`` from an hour): 0:07, 2:10, 1:02:03."""
    seconds = int(round(max(seconds, 0.0)))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


@dataclass
class LineTask:
    """One task of a `LineProgress` (the fields of `rich.progress.Task` the executors read)."""

    description: str
    total: float | None
    completed: float = 0.0
    unit: str = ""


class LineProgress:
    """Progress as plain lines on ``console``, one per ``interval`` seconds (module doc)."""

    def __init__(self, console, interval: float):
        self.console, self.interval = console, interval
        self.tasks: dict[int, LineTask] = {}
        self._next_id = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = time.perf_counter()
        self.lines = 0   # lines written so far

    # -- the rich.progress.Progress interface the executors use ------------------------------
    def add_task(self, description: str, total: float | None = None, unit: str = "",
                 **_fields) -> int:
        with self._lock:
            task_id, self._next_id = self._next_id, self._next_id + 1
            self.tasks[task_id] = LineTask(description, total, 0.0, unit)
        return task_id

    def update(self, task_id: int, *, description: str | None = None, total=None,
               completed=None, advance=None, **_fields) -> None:
        with self._lock:
            task = self.tasks[task_id]
            if description is not None:
                task.description = description
            if total is not None:
                task.total = total
            if completed is not None:
                task.completed = completed
            if advance is not None:
                task.completed += advance

    def advance(self, task_id: int, advance: float = 1) -> None:
        self.update(task_id, advance=advance)

    def remove_task(self, task_id: int) -> None:
        with self._lock:
            self.tasks.pop(task_id, None)

    # -- the lines ----------------------------------------------------------------------------
    def line(self) -> str:
        """The progress line now (module doc)."""
        with self._lock:
            tasks = list(self.tasks.values())
        elapsed = time.perf_counter() - self._started
        parts = []
        for task in tasks:
            count = f"{task.completed:g}" + ("" if task.total is None else f"/{task.total:g}")
            parts.append(f"{task.description.strip()} {count}"
                         + (f" {task.unit}" if task.unit else ""))
        fraction = self.fraction(tasks)
        if fraction is None or fraction <= 0:
            left = "remaining time unknown until the first part is done"
        elif fraction >= 1:
            left = "done"
        else:
            left = f"about {clock(elapsed * (1 - fraction) / fraction)} left"
        return f"progress: {'; '.join(parts) or 'starting'}; elapsed {clock(elapsed)}, {left}"

    @staticmethod
    def fraction(tasks: list[LineTask]) -> float | None:
        """Done fraction: the outermost task's units plus the innermost one's fraction."""
        if not tasks or not tasks[0].total:
            return None
        outer, done = tasks[0], tasks[0].completed
        if len(tasks) > 1 and tasks[-1].total and outer.completed < outer.total:
            done += min(tasks[-1].completed / tasks[-1].total, 1.0)
        return min(done / outer.total, 1.0)

    def write(self) -> None:
        self.console.print(f"gipipe: {self.line()}", markup=False, highlight=False,
                           soft_wrap=True)
        self.lines += 1

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.write()

    def start(self) -> None:
        self._started = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="gipipe-progress", daemon=True)
        self._thread.start()

    def stop(self, finished: bool = True) -> None:
        """Stop the timer; a run that printed progress and ``finished`` ends with one more line
        (its total; a run that fails ends with its error line instead)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self.lines and finished:
            self.write()


@contextlib.contextmanager
def batch_progress(console, transient: bool = True):
    """A rich progress bar on ``console`` when it is a terminal, else a `LineProgress` every
    `interval_s` seconds (module doc); stopped when the block ends."""
    if console.is_terminal:
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TimeRemainingColumn(), console=console,
                      transient=transient) as progress:
            yield progress
        return
    progress = LineProgress(console, interval_s())
    progress.start()
    try:
        yield progress
    except BaseException:
        progress.stop(finished=False)
        raise
    progress.stop()


class OncePerRun(logging.Filter):
    """Logs a line below ERROR once per run, and `ONCE_TEXTS` in full once (module doc);
    errors always pass."""

    def __init__(self):
        super().__init__()
        self.lines: set[str] = set()
        self.texts: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR:
            return True
        message = record.getMessage()
        if message in self.lines:
            return False
        self.lines.add(message)
        for text, short in ONCE_TEXTS:
            if text in message:
                if text in self.texts:
                    message = message.replace(text, short)
                self.texts.add(text)
        record.msg, record.args = message, ()
        return True


@contextlib.contextmanager
def once_per_run(logger: logging.Logger):
    """`OncePerRun` on ``logger`` for the block (one command)."""
    found = OncePerRun()
    logger.addFilter(found)
    try:
        yield found
    finally:
        logger.removeFilter(found)
