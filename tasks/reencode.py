"""Re-encode: turn one ingested episode into its training-cache folder (local, or uploaded to S3) and record
where it lives."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.cache_policies import NONE

from abc_core.data.split import split_of
from abc_core.episode import EpisodeError
from abc_core.formats import get_format
from abc_core.video import cache
from abc_core.video.encode import EncoderSettings
from abc_core.video.storage import is_s3, join_uri
from abc_core.workspace import Workspace
from catalog import Catalog


@task(name="reencode-episode", cache_policy=NONE, task_run_name="reencode {episode_id}")
def reencode_episode(home: str, dataset: str, episode_id: str, source_uri: str, source_format: str,
                     options: dict, val_fraction: float, cache_root: str, image_size: int = 224,
                     threads: int = 1) -> dict:
    ws = Workspace(Path(home))
    catalog = Catalog(ws.catalog_path)
    split = split_of(episode_id, val_fraction)
    try:
        local = ws.episode_cache(dataset, split, episode_id)  # an id outside the rule: this episode's failure
        ep = get_format(source_format).read(source_uri, **options)
        cache.write_episode(ep, local, image_size=image_size, encoder=EncoderSettings(threads=threads),
                            extra_metadata={"dataset": dataset, "split": split})
        size = cache.folder_bytes(local)
        uri = str(local)
        if is_s3(cache_root):
            uri = cache.publish(local, join_uri(cache_root, split, local.name))
    except (EpisodeError, ValueError, OSError) as e:
        catalog.record_failed(dataset, episode_id, source_uri, source_format, "reencode", str(e))
        return {"episode_id": episode_id, "status": "failed", "error": str(e)}
    catalog.record_encoded(dataset, episode_id, uri, size, split)
    return {"episode_id": episode_id, "status": "encoded", "num_steps": ep.num_steps, "split": split}
