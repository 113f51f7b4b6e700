"""prepare-data through a real Prefect harness: failures are recorded and kept apart, reruns resume."""

import shutil
from pathlib import Path

import pytest
from abc_mcap_builder import McapEpisode, write_episode
from lerobot_builder import write_lerobot_v3
from test_cache import encode_default
from test_lerobot import make_episodes

from abc_core.formats import synthetic
from abc_core.video.cache import CacheEpisode
from catalog import Catalog
from flows.outcome import NothingDone

pytestmark = pytest.mark.usefixtures("prefect_harness")


def episodes_by_status(ws):
    return {r["episode_id"]: r for r in Catalog(ws.catalog_path).episodes()}


def test_prepare_data_keeps_going_past_a_bad_episode_and_resumes_after_the_fix(workspace, tmp_path):
    from flows.prepare_data import prepare_data

    root = tmp_path / "release"
    for i in range(3):
        write_episode(root, McapEpisode(episode_id=f"ep{i}", duration_ns=1_500_000_000))
    bad = root / "fold_towel" / "episode_ep1" / "episode.mcap"
    good_bytes = bad.read_bytes()
    bad.write_bytes(good_bytes[: len(good_bytes) // 3])

    prepare_data([str(root)], "abc-mcap", "release")
    rows = episodes_by_status(workspace)
    assert {k: r["status"] for k, r in rows.items()} == {"ep0": "indexed", "ep1": "failed", "ep2": "indexed"}
    assert rows["ep1"]["failed_stage"] == "ingest"
    assert "episode_ep1" in rows["ep1"]["error"] and str(bad) in rows["ep1"]["error"]
    cached = CacheEpisode(rows["ep0"]["cache_uri"])
    assert Path(cached.uri).is_relative_to(workspace.dataset_cache("release"))
    assert Path(cached.uri).parent.name == rows["ep0"]["split"]
    assert cached.states_actions().shape == (rows["ep0"]["num_steps"], 28)
    assert workspace.norm_stats_path("release").exists()
    mtime = Path(cached.video_uri).stat().st_mtime_ns

    again = prepare_data([str(root)], "abc-mcap", "release")
    assert again["ingest"][0]["skipped"] == 2 and again["reencode"][0]["encoded"] == 0
    assert Path(cached.video_uri).stat().st_mtime_ns == mtime  # done work is not redone

    bad.write_bytes(good_bytes)
    fixed = prepare_data([str(root)], "abc-mcap", "release")
    assert fixed["reencode"][0]["encoded"] == 1
    assert {r["status"] for r in episodes_by_status(workspace).values()} == {"indexed"}
    assert Path(cached.video_uri).stat().st_mtime_ns == mtime


def test_index_rejects_a_cache_file_with_b_frames(workspace, tmp_path):
    from flows.index import index
    from flows.prepare_data import prepare_data

    synthetic.write_dataset(tmp_path / "rec", episodes=2, seconds=1.5)
    prepare_data([str(tmp_path / "rec")], "recorder", "rec")
    rows = episodes_by_status(workspace)
    victim = next(iter(rows.values()))
    video = Path(CacheEpisode(victim["cache_uri"]).video_uri)
    encode_default(video, victim["num_steps"])  # GOP 250 with B-frames, as default tools write
    with Catalog(workspace.catalog_path).writer() as con:
        con.execute("UPDATE episodes SET status = 'encoded' WHERE episode_id = ?", [victim["episode_id"]])
    with pytest.raises(NothingDone, match="all 1 episodes failed to index"):  # the one it had to index failed
        index("rec")
    after = episodes_by_status(workspace)[victim["episode_id"]]
    assert after["status"] == "failed" and after["failed_stage"] == "index"
    assert "no B-frames" in after["error"] or "keyframe" in after["error"]
    assert str(video) in after["error"]


def test_a_cache_file_swapped_after_indexing_is_named_as_changed_when_read(workspace, tmp_path):
    from abc_core.video.reader import FrameReader
    from flows.prepare_data import prepare_data

    synthetic.write_dataset(tmp_path / "rec", episodes=1, seconds=3.0)
    prepare_data([str(tmp_path / "rec")], "recorder", "rec", val_fraction=0.0)
    episode = next(iter(episodes_by_status(workspace).values()))
    FrameReader(episode["cache_uri"]).frames([episode["num_steps"] - 1])  # reads as indexed
    encode_default(Path(CacheEpisode(episode["cache_uri"]).video_uri), episode["num_steps"])
    with pytest.raises(ValueError, match="no longer has the layout it was indexed with .* re-encode the episode"):
        FrameReader(episode["cache_uri"]).frames([episode["num_steps"] - 1])


def test_lerobot_dataset_with_a_missing_video_file(workspace, tmp_path):
    from flows.prepare_data import prepare_data

    root = tmp_path / "lr"
    write_lerobot_v3(root, make_episodes(), episodes_per_video_file=1)
    missing = sorted((root / "videos" / "observation.images.cam_left_wrist").rglob("*.mp4"))[1]
    shutil.move(missing, tmp_path / "aside.mp4")
    prepare_data([str(root)], "lerobot", "lr")
    rows = episodes_by_status(workspace)
    assert {k: r["status"] for k, r in rows.items()} == {"000000": "indexed", "000001": "failed",
                                                         "000002": "indexed"}
    assert "missing video file" in rows["000001"]["error"] and "episode_000001" in rows["000001"]["error"]
    shutil.move(tmp_path / "aside.mp4", missing)
    prepare_data([str(root)], "lerobot", "lr")
    assert {r["status"] for r in episodes_by_status(workspace).values()} == {"indexed"}


def test_reencode_on_a_dask_local_cluster(workspace, tmp_path):
    from flows.ingest import ingest
    from flows.reencode import reencode
    from tasks.fanout import on_runner

    synthetic.write_dataset(tmp_path / "rec", episodes=2, seconds=1.0)
    ingest(str(tmp_path / "rec"), "recorder", "rec")
    result = on_runner(reencode, "dask", workers=2)("rec")
    assert result["encoded"] == 2 and result["failed"] == 0
    assert {r["status"] for r in episodes_by_status(workspace).values()} == {"encoded"}
