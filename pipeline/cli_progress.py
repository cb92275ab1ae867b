"""Progress of the long CLI commands: a rich bar on a terminal, one summary line in a pipe or a log.

Each command reports at the finest grain its engine gives without changing it: ``convert`` per task (the
convert engine calls back once a task of ``chunk_scans`` scans is committed: scans, points and points/s
so far), ``demo`` and ``export las`` per source / dataset (the CLI calls the writer once each),
``validate``, ``stats`` and ``export mcap`` as one activity with its elapsed time (their functions take
no callback). Output goes to stderr, so stdout keeps only the tables or the JSON.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

from rich.console import Console


class Steps:
    """A bar over a known number of steps (demo sources, exported datasets, convert tasks)."""

    def __init__(self, console: Console, label: str, total: int, unit: str) -> None:
        self.console, self.label, self.total, self.unit = console, label, total, unit
        self.done = 0
        self.started = time.perf_counter()
        self.bar = None
        if console.is_terminal:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
                                TextColumn(unit, markup=False), TextColumn("{task.fields[note]}", markup=False),
                                TimeElapsedColumn(), console=console, transient=True)
            self.bar.start()
            self.task = self.bar.add_task(label, total=total, note="")

    def advance(self, steps: int = 1, note: str = "") -> None:
        self.done += steps
        if self.bar is not None:
            self.bar.update(self.task, advance=steps, note=note)

    def close(self, summary: str | None = None) -> None:
        """Stop the bar; print ``summary`` (else ``label: done/total unit``) with the elapsed seconds."""
        if self.bar is not None:
            self.bar.stop()
            self.bar = None
        seconds = time.perf_counter() - self.started
        line = summary if summary is not None else f"{self.label}: {self.done}/{self.total} {self.unit}"
        self.console.print(f"{line} in {seconds:.1f} s", highlight=False, markup=False, soft_wrap=True)


@contextmanager
def activity(console: Console, label: str) -> Iterator[None]:
    """One step of unknown length: a spinner with the elapsed time on a terminal, nothing in a pipe (the
    command's own result line follows)."""
    if not console.is_terminal:
        yield
        return
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    with Progress(SpinnerColumn(), TextColumn("{task.description}", markup=False), TimeElapsedColumn(),
                  console=console, transient=True) as progress:
        progress.add_task(label, total=None)
        yield


class ConvertProgress:
    """``convert``'s per-task callback: scans and points converted, Mpts/s, tasks done of the total."""

    def __init__(self, console: Console, dataset: str) -> None:
        self.console, self.dataset = console, dataset
        self.steps: Steps | None = None
        self.scans = self.points = 0
        self.started = time.perf_counter()

    def __call__(self, result, done: int, total: int) -> None:
        if self.steps is None:
            self.steps = Steps(self.console, self.dataset, total, "tasks")
            self.steps.started = self.started  # the run began before its first task ended
        record = result.record or {}
        self.scans += record.get("n_scans", 0)
        self.points += record.get("n_points", 0)
        rate = self.points / max(time.perf_counter() - self.started, 1e-9) / 1e6
        self.steps.advance(note=f"{self.scans} scans, {rate:.2f} Mpts/s")

    def close(self, report) -> None:
        """The one summary line (stderr) once the dataset is done."""
        summary = (f"{report.dataset}: {report.scans} scans, {report.points} points, "
                   f"{report.points_per_second / 1e6:.2f} Mpts/s, {report.tasks} tasks ({report.tasks_resumed} "
                   f"resumed), {len(report.skipped)} skipped")
        if self.steps is None:  # every task was already committed: no callback ran
            self.steps = Steps(self.console, self.dataset, report.tasks, "tasks")
            self.steps.started = self.started
        self.steps.close(summary)
