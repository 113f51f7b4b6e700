"""Quality: check each indexed cache episode (frozen cameras, joint limits, velocity spikes, grippers, idle share)
and record the numbers and flags in the catalog. An episode whose cache cannot be read fails, with its reason."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.cache_policies import NONE

from abc_core.data.quality import check_episode
from abc_core.episode import EpisodeError
from abc_core.video.cache import CacheEpisode
from catalog import Catalog


@task(name="check-quality", cache_policy=NONE, task_run_name="check {episode_id}")
def check_quality(catalog_path: str, dataset: str, episode_id: str, cache_uri: str, source_uri: str,
                  source_format: str) -> dict:
    catalog = Catalog(Path(catalog_path))
    try:
        quality = check_episode(CacheEpisode(cache_uri))
    except Exception as e:  # noqa: BLE001 - whatever one episode's cache does, it is that episode's failure
        error = str(e) if isinstance(e, EpisodeError) else f"{CacheEpisode(cache_uri).name}: {type(e).__name__}: " \
                f"{e} ({cache_uri})"
        catalog.record_failed(dataset, episode_id, source_uri, source_format, "quality", error)
        return {"dataset": dataset, "episode_id": episode_id, "status": "failed", "error": error}
    catalog.record_quality(dataset, episode_id, quality.to_row())
    return {"dataset": dataset, "episode_id": episode_id, "status": "checked", "flags": list(quality.flags)}
