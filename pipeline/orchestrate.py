"""Dask as the engine: one task per (dataset, sequence chunk); in-process, local processes or a cluster.

Only plain data travels to a worker: the dataset name, the source root and output as strings, the
options (a frozen dataclass) and the task (its name and scan references). The converter module, the
label map and every open file are rebuilt where the task runs (see ``convert.run_task``), so the same
jobs run unchanged in this process, on ``--workers N`` local processes or on a dask.distributed cluster
named by ``--scheduler tcp://host:8786``.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cola_etl.converters.base import ConvertOptions
from cola_etl.schema.errors import MissingDependencyError


@dataclass(frozen=True)
class Job:
    """One conversion task of one output dataset: the arguments of ``convert.run_task``."""

    dataset: str  # the output dataset (``NAME`` or ``NAME@RECIPE``)
    root: str
    out: str
    task: object  # convert.Task: its name and scan references
    options: ConvertOptions
    run: str = ""  # the run's token (commit.begin): a task of an abandoned run stages nothing

    @property
    def key(self) -> str:
        return f"{self.dataset}/{self.task.name}"  # type: ignore[attr-defined]


def _run(job: Job):
    from .commit import RemoteStore, stage_remote
    from .convert import run_task
    from .storage import is_remote

    if not is_remote(job.out):
        return run_task(job.dataset, job.root, job.out, job.task, job.options, run=job.run)
    # An object store has no rename: the task stages into a local folder on this worker, then uploads
    # its files into the store's staging in commit order (commit.stage_remote).
    with tempfile.TemporaryDirectory(prefix="cola-stage-") as staging:
        result = run_task(job.dataset, job.root, staging, job.task, job.options)
        if result.record is not None:
            stage_remote(Path(staging), RemoteStore(job.out), job.dataset, result.task, job.run)
    return result


def local_cluster(workers: int):
    """A dask LocalCluster of ``workers`` single-threaded processes, every socket on loopback.

    One thread per process: converters and numpy hold the GIL in places, and a worker's memory is then
    one task's scans (see README "Bounded memory"). The scheduler's HTTP endpoint takes a free loopback
    port, so two clusters never fight over 8787 and nothing listens beyond this machine.
    """
    try:
        from dask.distributed import LocalCluster
    except ImportError as exc:
        raise MissingDependencyError("dask.distributed", "dask", "a local dask cluster") from exc
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address="127.0.0.1:0")


def run_jobs(jobs: Sequence[Job], workers: int = 1, scheduler: str | None = None,
             on_done: Callable[[Job, object], None] = lambda job, result: None) -> None:
    """Run every job; ``on_done(job, TaskResult)`` is called in this process as each one finishes.

    ``workers <= 1`` without a scheduler runs them here, one after the other. The first failure cancels
    what has not started and is raised here; tasks that committed before it stay committed."""
    if not jobs:
        return
    if workers <= 1 and scheduler is None:
        for job in jobs:
            try:
                result = _run(job)
            except Exception as exc:
                exc.failed_job = job  # type: ignore[attr-defined]  # which dataset failed, for the caller
                raise
            on_done(job, result)
        return
    try:
        from dask.distributed import Client, as_completed
    except ImportError as exc:
        raise MissingDependencyError("dask.distributed", "dask", "--workers > 1 or --scheduler") from exc

    cluster = None
    if scheduler is None:
        cluster = local_cluster(workers)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        by_key = {job.key: job for job in jobs}
        # One submit per job, in the given order: dask runs them first come first served, so the largest-first
        # order of commit.execute holds (a client.map graph would be ordered by key names instead).
        futures = [client.submit(_run, job, key=job.key, pure=False) for job in jobs]
        pending = as_completed(futures)
        try:
            for future in pending:
                job = by_key[future.key]
                try:
                    result = future.result()
                except Exception as exc:
                    exc.failed_job = job  # type: ignore[attr-defined]
                    raise
                on_done(job, result)
        except BaseException:
            for future in futures:
                future.cancel()
            raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_tasks(dataset: str, root: str, out: str, tasks: list, options: ConvertOptions, workers: int,
              scheduler: str | None, on_done: Callable) -> None:
    """``convert``'s entry point: the tasks of one dataset, in this process unless ``workers`` > 1 or a
    ``scheduler`` is given; ``on_done(TaskResult)`` as each finishes."""
    jobs = [Job(dataset, root, out, task, options) for task in tasks]
    run_jobs(jobs, workers, scheduler, lambda job, result: on_done(result))
