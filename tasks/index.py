"""Index: check each cache episode through its analytic frame index, then the dataset's normalization stats."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

from prefect import task
from prefect.cache_policies import NONE

from abc_core.data.norm import compute_norm_stats
from abc_core.episode import EpisodeError
from abc_core.video.cache import NORM_STATS, CacheEpisode, verify_cache_video
from abc_core.video.reader import verify_index
from abc_core.video.storage import is_s3, join_uri, write_bytes
from abc_core.workspace import Workspace
from catalog import Catalog


@task(name="index-episode", cache_policy=NONE, task_run_name="index {episode_id}")
def index_episode(catalog_path: str, dataset: str, episode_id: str, cache_uri: str, source_uri: str,
                  source_format: str, num_steps: int, samples: int = 8) -> dict:
    ep = CacheEpisode(cache_uri)
    try:
        rows = ep.states_actions().shape[0]
        if rows != num_steps or ep.num_steps != num_steps:
            raise EpisodeError(ep.name, f"{rows} rows in states_actions.bin, metadata says {ep.num_steps}, "
                                        f"catalog says {num_steps}", ep.uri)
        verify_cache_video(ep.video_uri, num_steps, ep.name)
        checked = verify_index(ep.uri, samples=samples, seed=zlib.crc32(episode_id.encode()))
    except (EpisodeError, ValueError, OSError) as e:
        Catalog(Path(catalog_path)).record_failed(dataset, episode_id, source_uri, source_format, "index", str(e))
        return {"dataset": dataset, "episode_id": episode_id, "status": "failed", "error": str(e)}
    return {"dataset": dataset, "episode_id": episode_id, "status": "indexed", "checked": checked}


@task(name="record-indexed", cache_policy=NONE)
def record_indexed(catalog_path: str, dataset: str, episode_ids: list[str]) -> None:
    Catalog(Path(catalog_path)).record_indexed(dataset, episode_ids)


@task(name="norm-stats", cache_policy=NONE)
def norm_stats(home: str, dataset: str) -> dict:
    """Stats over the indexed train episodes of `dataset`, written as norm_stats.json in the workspace and, for
    a cache on S3, beside the episodes there."""
    ws = Workspace(Path(home))
    catalog = Catalog(ws.catalog_path)
    rows = [r for r in catalog.episodes(dataset, "indexed") if r["split"] == "train"] or \
        catalog.episodes(dataset, "indexed")  # a dataset too small to have a train episode still gets stats
    stats = compute_norm_stats(CacheEpisode(r["cache_uri"]).states_actions() for r in rows)
    data = json.dumps(stats.to_json(), indent=2).encode()
    uri = str(ws.norm_stats_path(dataset))
    write_bytes(uri, data)
    cache_root = catalog.dataset(dataset)["cache_uri"]
    if cache_root and is_s3(cache_root):
        uri = join_uri(cache_root, NORM_STATS)
        write_bytes(uri, data)
    catalog.set_norm_stats(dataset, uri)
    return {"dataset": dataset, "episodes": stats.num_episodes, "steps": stats.num_steps, "path": uri}
