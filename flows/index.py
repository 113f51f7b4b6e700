"""index: verify each encoded episode through its analytic frame index, then refresh the dataset's norm stats."""

from __future__ import annotations

from prefect import flow, get_run_logger

from abc_core.workspace import Workspace
from catalog import Catalog
from flows.outcome import check_done
from tasks.fanout import fan_out, task_runner
from tasks.index import index_episode, norm_stats, record_indexed


@flow(name="index", task_runner=task_runner())
def index(dataset: str | None = None, samples: int = 8) -> dict:
    logger = get_run_logger()
    ws = Workspace.from_env().create()
    catalog = Catalog(ws.catalog_path)
    rows = [r for r in catalog.episodes(dataset, ["encoded", "failed"])
            if r["status"] == "encoded" or r["failed_stage"] == "index"]
    jobs = [(str(catalog.path), r["dataset"], r["episode_id"], r["cache_uri"], r["source_uri"], r["source_format"],
             r["num_steps"], samples) for r in rows]
    indexed: dict[str, list[str]] = {}
    failed = 0
    for res in fan_out(index_episode, jobs, "index"):
        if res["status"] == "indexed":
            indexed.setdefault(res["dataset"], []).append(res["episode_id"])
        else:
            failed += 1
            logger.warning("failed: %s", res["error"])
    for ds, ids in indexed.items():
        record_indexed(str(catalog.path), ds, ids)
    # Stats change only when episodes were added; a dataset without a stats file gets one either way.
    stale = [ds for ds in ([dataset] if dataset else catalog.datasets())
             if (ds in indexed or not ws.norm_stats_path(ds).exists()) and catalog.episodes(ds, "indexed")]
    stats = [norm_stats(str(ws.root), ds) for ds in stale]
    check_done("index", sum(map(len, indexed.values())), failed, dataset)
    return {"indexed": sum(map(len, indexed.values())), "failed": failed, "norm_stats": stats}
