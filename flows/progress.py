"""Progress of a fan-out: a tqdm bar for the terminal and a Prefect progress artifact for the UI."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

from prefect.artifacts import create_progress_artifact, update_progress_artifact
from prefect.futures import PrefectFuture, as_completed
from tqdm import tqdm


def track(futures: Sequence[PrefectFuture], description: str) -> Iterator[object]:
    """Results of `futures` in completion order, reporting progress as they finish."""
    if not futures:
        return
    artifact = create_progress_artifact(progress=0.0, description=description)
    with tqdm(total=len(futures), desc=description, unit="ep") as bar:
        for done, future in enumerate(as_completed(futures), start=1):
            yield future.result()
            bar.update()
            update_progress_artifact(artifact, progress=100.0 * done / len(futures))


def in_processes(function, jobs: Sequence[tuple], workers: int, description: str) -> list:
    """`function(*job)` for every job in `workers` fresh processes (forkserver: nothing inherited from a parent
    holding GL contexts or Prefect clients), results in job order, with a tqdm bar and a progress artifact."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures import as_completed as done_in_order

    if not jobs:
        return []
    artifact = create_progress_artifact(progress=0.0, description=description)
    results: list = [None] * len(jobs)
    context = multiprocessing.get_context("forkserver")
    workers = max(1, min(workers, len(jobs)))
    threads = max(1, multiprocessing.cpu_count() // workers)
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_share_cores,
                             initargs=(threads,)) as pool, \
            tqdm(total=len(jobs), desc=description) as bar:
        futures = {pool.submit(function, *job): i for i, job in enumerate(jobs)}
        for finished, future in enumerate(done_in_order(futures), start=1):
            results[futures[future]] = future.result()
            bar.update()
            update_progress_artifact(artifact, progress=100.0 * finished / len(jobs))
    return results


def _share_cores(threads: int) -> None:
    """Each worker's torch uses its share of the cores: oversubscribed OpenMP threads spin against each other
    and against the renderer (a tiny policy's step went from milliseconds to seconds)."""
    import torch

    torch.set_num_threads(threads)
