"""reencode: write the training cache of every ingested episode, in parallel across cores or machines."""

from __future__ import annotations

from prefect import flow, get_run_logger

from abc_core.video.storage import join_uri
from abc_core.workspace import Workspace, remove_stale_temps
from catalog import Catalog
from flows.outcome import check_done
from tasks.fanout import fan_out, task_runner
from tasks.reencode import reencode_episode


def _todo(catalog: Catalog, dataset: str | None) -> list[dict]:
    rows = catalog.episodes(dataset, ["ingested", "failed"])
    return [r for r in rows if r["status"] == "ingested" or r["failed_stage"] == "reencode"]


@flow(name="reencode", task_runner=task_runner())
def reencode(dataset: str | None = None, image_size: int = 224, workers: int = 2, cache: str | None = None) -> dict:
    """`cache`: an s3://bucket/prefix to keep the training cache in (episodes go to <prefix>/<dataset>/...);
    by default, and for datasets already placed, where the dataset's cache is."""
    logger = get_run_logger()
    ws = Workspace.from_env().create()
    catalog = Catalog(ws.catalog_path)
    todo = _todo(catalog, dataset)
    names = sorted({r["dataset"] for r in todo} | ({dataset} if dataset else set()))
    roots = {n: join_uri(cache, n) if cache else catalog.dataset(n)["cache_uri"] or str(ws.dataset_cache(n))
             for n in names}
    for name in names:  # refused before anything moves: a dataset's episodes and norm stats stay in one cache
        placed, encoded = catalog.dataset(name)["cache_uri"], catalog.episodes(name, ["encoded", "indexed"])
        if placed and placed != roots[name] and encoded:
            raise ValueError(f"dataset {name}: its cache is {placed}, with {len(encoded)} episodes encoded there; "
                             f"--cache {cache} would split it. Leave --cache out, or re-encode the source as "
                             "another dataset")
    for name in names:
        root = roots[name]
        catalog.set_cache_uri(name, root)
        local = ws.dataset_cache(name)  # S3 caches encode here first, too
        for stale in remove_stale_temps([local, *(p for p in local.glob("*") if p.is_dir())]):
            logger.info("removed %s, left by an interrupted write", stale)
    datasets = {d: catalog.dataset(d) for d in {r["dataset"] for r in todo}}
    logger.info("re-encoding %d episodes with %d workers", len(todo), workers)
    # With several episodes at once, one x264 thread each keeps the cores busy without oversubscribing them.
    threads = 1 if workers > 1 else 0
    jobs = [(str(ws.root), r["dataset"], r["episode_id"], r["source_uri"], r["source_format"],
             datasets[r["dataset"]]["options"], datasets[r["dataset"]]["val_fraction"],
             datasets[r["dataset"]]["cache_uri"], image_size, threads) for r in todo]
    results = fan_out(reencode_episode, jobs, "reencode")
    failed = [r for r in results if r["status"] == "failed"]
    for r in failed:
        logger.warning("failed: %s", r["error"])
    check_done("re-encode", len(results) - len(failed), len(failed), dataset)
    return {"encoded": len(results) - len(failed), "failed": len(failed),
            "steps": sum(r.get("num_steps", 0) for r in results)}

