"""prepare-data: ingest → re-encode → index → quality checks, the data half of the DAG, as one flow whose reruns
resume."""

from __future__ import annotations

from prefect import flow, get_run_logger

from abc_core.workspace import Workspace
from flows.index import index
from flows.ingest import ingest
from flows.outcome import NothingDone
from flows.quality import quality
from flows.reencode import reencode
from tasks.fanout import on_runner
from tasks.summary import publish_summary


def _stage(run, *args) -> dict | None:
    """A stage's result; None when it could do nothing (its run failed, its failures are recorded), and the
    rest of the data goes on."""
    try:
        return run(*args)
    except NothingDone as e:
        get_run_logger().warning("%s", e)
        return None


@flow(name="prepare-data")
def prepare_data(paths: list[str], format: str = "auto", dataset: str | None = None, task: str | None = None,
                 category: str | None = None, options: dict | None = None, val_fraction: float = 0.1,
                 image_size: int = 224, workers: int = 2, runner: str = "threads",
                 dask_address: str | None = None, cache: str | None = None) -> dict:
    """Fails (`NothingDone`) when not one episode of the datasets is usable at the end."""
    def on(stage):
        return on_runner(stage, runner, workers, dask_address)

    ingested, datasets = [], set()
    for p in paths:
        try:
            ingested.append(on(ingest)(p, format, dataset, task, category, options, val_fraction))
            datasets.add(ingested[-1]["dataset"])
        except NothingDone as e:
            get_run_logger().warning("%s", e)
            datasets |= {e.dataset} - {None}
    datasets = sorted(datasets)
    encoded = [_stage(on(reencode), ds, image_size, workers, cache) for ds in datasets]
    indexed = [_stage(on(index), ds) for ds in datasets]
    checked = [on(quality)(ds) for ds in datasets]
    summary = publish_summary(str(Workspace.from_env().catalog_path), datasets)
    if not any(r["status"] == "indexed" for r in summary["by_status"]):
        raise NothingDone(f"{', '.join(datasets) or 'no dataset'}: no usable episode ({summary['failures']} "
                          "failed, `abc status` says why)")
    return {"datasets": datasets, "ingest": ingested, "reencode": encoded, "index": indexed, "quality": checked,
            "summary": summary}
