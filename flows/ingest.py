"""ingest: discover the episodes under a path and record each in the catalog; finished ones are skipped."""

from __future__ import annotations

import re
from pathlib import Path

from prefect import flow, get_run_logger

from abc_core.episode import check_id
from abc_core.formats import detect_format, get_format
from abc_core.formats.source import source_uri
from abc_core.workspace import Workspace
from catalog import Catalog
from flows.outcome import NothingDone, check_done
from tasks.fanout import fan_out, task_runner
from tasks.ingest import discover_episodes, ingest_episode


def dataset_name(path: Path) -> str:
    """A dataset name from a folder's, within the identifier rule."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", Path(path).resolve().name).lstrip("._-").rstrip("-")[:128] or "dataset"


@flow(name="ingest", task_runner=task_runner())
def ingest(path: str, format: str = "auto", dataset: str | None = None, task: str | None = None,
           category: str | None = None, options: dict | None = None, val_fraction: float = 0.1) -> dict:
    logger = get_run_logger()
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"{root}: no such file or directory")
    if format == "auto":
        format = detect_format(root)
    get_format(format)  # an unknown name fails here, before anything is recorded
    dataset = check_id("dataset", dataset or dataset_name(root))  # refused before anything is recorded
    options = options or {}
    uris = discover_episodes(str(root), format, options)  # a root that is not of its format fails here, first
    if not uris:
        raise NothingDone(f"{root}: no {format} episodes found", dataset)
    catalog = Catalog(Workspace.from_env().create().catalog_path)
    if category is not None:
        catalog.check_category(category)  # refused before anything is recorded
    catalog.ensure_dataset(dataset, format, source_uri(root), options, val_fraction)
    owners = catalog.ingested_sources(dataset, uris)
    elsewhere = sorted({owners[u][0] for u in uris if u in owners and owners[u][0] != dataset})
    todo = [u for u in uris if u not in owners or owners[u] == (dataset, "failed")]
    logger.info("%s: %d %s episodes found, %d already ingested", dataset, len(uris), format, len(uris) - len(todo))
    if elsewhere:  # a split or merge moved them: reading them again here would hold them twice
        logger.info("some sources are episodes of %s (moved there by a split or merge): left there",
                    ", ".join(elsewhere))
    results = fan_out(ingest_episode, [(str(catalog.path), dataset, format, u, options, task, category)
                                       for u in todo], f"ingest {dataset}")
    failed = [r for r in results if r["status"] == "failed"]
    for r in failed:
        logger.warning("failed: %s", r["error"])
    check_done("ingest", len(results) - len(failed) + len(uris) - len(todo), len(failed), dataset)
    return {"dataset": dataset, "format": format, "found": len(uris), "ingested": len(results) - len(failed),
            "skipped": len(uris) - len(todo), "failed": len(failed)}

