"""quality: check the indexed episodes not checked yet (or all of them again) and record their flags."""

from __future__ import annotations

from collections import Counter

from prefect import flow, get_run_logger

from abc_core.workspace import Workspace
from catalog import Catalog
from tasks.fanout import fan_out, task_runner
from tasks.quality import check_quality


@flow(name="quality", task_runner=task_runner())
def quality(dataset: str | None = None, recheck: bool = False) -> dict:
    logger = get_run_logger()
    catalog = Catalog(Workspace.from_env().create().catalog_path)
    jobs = [(str(catalog.path), r["dataset"], r["episode_id"], r["cache_uri"], r["source_uri"], r["source_format"])
            for r in catalog.quality_todo(dataset, recheck)]
    results = fan_out(check_quality, jobs, "check")
    failed = [r for r in results if r["status"] == "failed"]
    for r in failed:
        logger.warning("failed: %s", r["error"])
    flags = Counter(f for r in results for f in r.get("flags", ()))
    logger.info("%d episodes checked, %d failed; flags: %s", len(results) - len(failed), len(failed),
                dict(flags) or "none")
    return {"checked": len(results) - len(failed), "failed": len(failed), "flags": dict(flags)}
