"""The catalog summary of a data run as Prefect artifacts (episodes by status, hours by task, failures), and the
workspace report."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.artifacts import create_table_artifact
from prefect.cache_policies import NONE

from abc_core.report import write_report
from catalog import Catalog


@task(name="catalog-summary", cache_policy=NONE)
def publish_summary(catalog_path: str, datasets: list[str]) -> dict:
    status = Catalog(Path(catalog_path)).status(datasets)
    create_table_artifact(key="episodes-by-status", table=status["by_status"],
                          description="episodes by dataset and status")
    create_table_artifact(key="hours-by-task", table=status["by_task"], description="usable hours by task")
    if status["failures"]:
        create_table_artifact(key="failed-episodes", table=status["failures"], description="failed episodes and why")
    return {"by_status": status["by_status"], "failures": len(status["failures"])}


@task(name="workspace-report", cache_policy=NONE)
def workspace_report(catalog_path: str, out_dir: str, workspace: str) -> str:
    """`abc report`'s page (index.html and its PNGs) in `out_dir`."""
    return str(write_report(Catalog(Path(catalog_path)).workspace_summary(), Path(out_dir), workspace))
