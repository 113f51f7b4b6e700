"""The one way a stage runs many jobs at once: `fan_out`, with a tqdm bar in the terminal and a Prefect progress
artifact in the UI, results in job order.

Two ways underneath, and why:
- Data stages (ingest, re-encode, index) submit a Prefect task per episode to the flow's task runner
  (`task_runner`: threads on one machine, a process pool, or Dask, the path to many machines). Each episode is
  then a task run of its own in the UI, with its logs and state, and where it runs is the flow's choice.
- Sim trials and DAgger rollouts run a plain function in fresh `forkserver` processes (`processes=True`). A
  renderer's GL context and a torch policy must not be inherited from a parent that holds them, and a Prefect
  process-pool worker would start a temporary Prefect server of its own per process (each locking its SQLite
  file). Each worker's torch takes its share of the cores the machine's other work leaves free
  (`abc_core.cores`): oversubscribed OpenMP threads spin against each other and against the renderer (a tiny
  policy's step went from milliseconds to seconds)."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed

from prefect.artifacts import create_progress_artifact, update_progress_artifact
from prefect.futures import as_completed as futures_completed
from prefect.task_runners import ProcessPoolTaskRunner, TaskRunner, ThreadPoolTaskRunner
from tqdm import tqdm

from abc_core.cores import thread_share

RUNNERS = ("threads", "processes", "dask")


def task_runner(kind: str = "threads", workers: int = 2, dask_address: str | None = None) -> TaskRunner:
    """Where a data flow's episode tasks run."""
    if kind == "threads":
        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "processes":
        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "dask":
        from prefect_dask import DaskTaskRunner

        if dask_address:
            return DaskTaskRunner(address=dask_address)
        return DaskTaskRunner(cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True,
                                              "dashboard_address": None})
    raise ValueError(f"unknown runner {kind!r}; expected one of {', '.join(RUNNERS)}")


def on_runner(flow, runner: str = "threads", workers: int = 2, dask_address: str | None = None):
    """A data flow (ingest, reencode, index, quality) whose episode tasks run on a chosen task runner (threads,
    processes, or dask) with `workers` of them. Each flow's own default is 2 threads: Prefect's default thread pool
    has no bound, a thread per episode (300 episodes built 300 station models at once in the quality check)."""
    return flow.with_options(task_runner=task_runner(runner, workers, dask_address))


def fan_out(function: Callable, jobs: Sequence[tuple], description: str, *, workers: int = 2,
            processes: bool = False) -> list:
    """`function(*job)` for every job, results in job order. `function` is a Prefect task submitted to the
    running flow's task runner, or, with `processes`, a plain function run in `workers` fresh processes."""
    if not jobs:
        return []
    results: list = [None] * len(jobs)
    artifact = create_progress_artifact(progress=0.0, description=description)
    with tqdm(total=len(jobs), desc=description) as bar:
        for finished, (i, result) in enumerate(_run(function, jobs, workers, processes), start=1):
            results[i] = result
            bar.update()
            update_progress_artifact(artifact, progress=100.0 * finished / len(jobs))
    return results


def _run(function, jobs, workers, processes):
    """(job index, result) pairs as the jobs finish."""
    if not processes:
        futures = [function.submit(*job) for job in jobs]
        index = {id(f): i for i, f in enumerate(futures)}
        for future in futures_completed(futures):
            yield index[id(future)], future.result()
        return
    workers = max(1, min(workers, len(jobs)))
    threads = thread_share(workers)
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("forkserver"),
                             initializer=_share_cores, initargs=(threads,)) as pool:
        futures = {pool.submit(function, *job): i for i, job in enumerate(jobs)}
        for future in as_completed(futures):
            yield futures[future], future.result()


def _share_cores(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
