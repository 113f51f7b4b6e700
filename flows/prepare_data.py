"""prepare-data: ingest → re-encode → index, the data half of the DAG, as one flow whose reruns resume."""

from __future__ import annotations

from prefect import flow

from abc_core.workspace import Workspace
from flows.index import index
from flows.ingest import ingest
from flows.reencode import reencode_with
from tasks.summary import publish_summary


class NothingPrepared(RuntimeError):
    """Not one episode of the datasets is usable: the flow run fails (the failures stay recorded)."""


@flow(name="prepare-data")
def prepare_data(paths: list[str], format: str = "auto", dataset: str | None = None, task: str | None = None,
                 category: str | None = None, options: dict | None = None, val_fraction: float = 0.1,
                 image_size: int = 224, workers: int = 2, runner: str = "threads",
                 dask_address: str | None = None, cache: str | None = None) -> dict:
    ingested = [ingest(p, format, dataset, task, category, options, val_fraction) for p in paths]
    datasets = sorted({r["dataset"] for r in ingested})
    encoded = [reencode_with(runner, workers, dask_address)(ds, image_size, workers, cache) for ds in datasets]
    indexed = [index(ds) for ds in datasets]
    summary = publish_summary(str(Workspace.from_env().catalog_path), datasets)
    if not any(r["status"] == "indexed" for r in summary["by_status"]):
        raise NothingPrepared(f"{', '.join(datasets) or 'no dataset'}: no usable episode ({summary['failures']} "
                              "failed, `abc status` says why)")
    return {"datasets": datasets, "ingest": ingested, "reencode": encoded, "index": indexed, "summary": summary}
