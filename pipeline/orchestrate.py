"""Dask as the engine: one task per (dataset, sequence chunk); local processes or a real cluster."""

from __future__ import annotations

from collections.abc import Callable

from cola_etl.converters.base import ConvertOptions
from cola_etl.schema.errors import MissingDependencyError


def run_tasks_dask(dataset: str, root: str, out: str, tasks: list, options: ConvertOptions, workers: int,
                   scheduler: str | None, on_done: Callable) -> None:
    """Run ``run_task`` for every task on dask; ``scheduler`` is a dask.distributed address or None."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise MissingDependencyError("dask.distributed", "dask", "--workers > 1") from exc
    from .convert import run_task

    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = [client.submit(run_task, dataset, root, out, task, options, key=f"{dataset}-{task.name}",
                                 pure=False)
                   for task in tasks]
        for future in as_completed(futures):
            on_done(future.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
