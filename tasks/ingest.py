"""Ingest: read an episode from its source, validate it, and record it (or its failure) in the catalog."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.cache_policies import NONE

from abc_core.episode import EpisodeError, episode_id_of, episode_name
from abc_core.formats import get_format
from catalog import Catalog
from catalog.db import EpisodeRow


@task(name="discover-episodes", cache_policy=NONE)
def discover_episodes(path: str, format: str, options: dict) -> list[str]:
    return get_format(format).discover(Path(path), **options)


@task(name="ingest-episode", cache_policy=NONE, task_run_name="ingest {uri}")
def ingest_episode(catalog_path: str, dataset: str, format: str, uri: str, options: dict,
                   task_name: str | None = None, category: str | None = None) -> dict:
    fmt = get_format(format)
    catalog = Catalog(Path(catalog_path))
    try:
        ep = fmt.read(uri, **options)
    except Exception as e:  # noqa: BLE001 - whatever one episode's input does, it is that episode's failure
        if not isinstance(e, EpisodeError):  # a reader's own slip: still named by the episode and its file
            e = EpisodeError(episode_name(fmt.guess_id(uri)), f"{type(e).__name__}: {e}", uri)
        episode_id = episode_id_of(e.episode)
        catalog.record_failed(dataset, episode_id, uri, format, "ingest", str(e), task=task_name)
        return {"uri": uri, "episode_id": episode_id, "status": "failed", "error": str(e)}
    catalog.record_ingested(EpisodeRow(
        dataset=dataset, episode_id=ep.episode_id, task=task_name or ep.task, operator_id=ep.operator_id,
        prompt=ep.prompt, collected_at=ep.collected_at, duration_s=ep.duration_s, num_steps=ep.num_steps,
        source_uri=uri, source_format=format,
        subtasks=[(s.start_step, s.end_step, s.label) for s in ep.subtasks]), category=category)
    return {"uri": uri, "episode_id": ep.episode_id, "status": "ingested", "num_steps": ep.num_steps}
