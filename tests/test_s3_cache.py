"""The training cache on S3 (a real SeaweedFS server on 127.0.0.1): the same frames as from local files, bytes
read close to local, clear errors for what is missing, bounded retries when the server goes away."""

import os
import shutil
import time

import numpy as np
import pytest
from s3_server import SeaweedS3
from test_cache import make_episode

from abc_core.data.dataset import ChunkDataset, EpisodeRef
from abc_core.data.norm import NormStats
from abc_core.formats import synthetic
from abc_core.video import cache
from abc_core.video.reader import FrameReader
from abc_core.video.storage import SourceError, read_bytes
from catalog import Catalog

BUCKET = "abc-cache"


@pytest.fixture(scope="module")
def s3():
    with SeaweedS3() as server:
        saved = {k: os.environ.get(k) for k in server.env()}
        os.environ.update(server.env())
        server.create_bucket(BUCKET)
        yield server
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(scope="module")
def episode(s3, tmp_path_factory):
    """One 95-step cache episode, locally and on S3."""
    root = tmp_path_factory.mktemp("cache")
    local = cache.write_episode(make_episode(num_steps=95)[0], root / "train" / "episode_e1")
    staged = root / "staged"
    shutil.copytree(local, staged)
    uri = cache.publish(staged, f"s3://{BUCKET}/ds/train/episode_e1")
    return local, uri


def test_frames_from_s3_equal_local_frames(episode):
    local, uri = episode
    indices = [0, 1, 2, 29, 30, 47, 94, 3]
    from_disk = FrameReader(local).frames(indices)
    for backend in ("pyav", "torchcodec"):
        from_s3 = FrameReader(uri, backend=backend).frames(indices)
        for role in ("top", "left", "right"):
            assert np.array_equal(from_s3[role], from_disk[role]), backend


def test_bytes_per_decode_from_s3_stay_close_to_local(episode):
    local, uri = episode
    readers = {"s3": FrameReader(uri), "local": FrameReader(local)}
    opened = {k: r.bytes_read for k, r in readers.items()}
    for k in np.random.default_rng(0).integers(0, 95, 20):
        for r in readers.values():
            r.stacked([int(k)])
            r._next = None  # every access a random one: no decoding on from the previous position
    per = {k: (r.bytes_read - opened[k]) / 20 for k, r in readers.items()}
    assert per["s3"] <= 1.3 * per["local"], per
    assert readers["s3"].requests - 2 <= 2 * 20  # about one ranged GET per access


def test_missing_object_and_bucket_are_clear_errors(s3):
    with pytest.raises(SourceError, match=f"s3://{BUCKET}/nope/episode_x/episode_metadata.json: no such object"):
        FrameReader(f"s3://{BUCKET}/nope/episode_x")
    with pytest.raises(SourceError, match="no such bucket 'no-such-bucket'"):
        read_bytes("s3://no-such-bucket/x/episode_metadata.json")


def test_missing_or_wrong_credentials_are_clear_errors(episode, monkeypatch):
    _, uri = episode
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "not-the-secret")
    with pytest.raises(SourceError, match="access denied .*check the S3 credentials"):
        FrameReader(uri)
    for name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        monkeypatch.delenv(name)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", "/nonexistent")
    monkeypatch.setenv("AWS_CONFIG_FILE", "/nonexistent")
    with pytest.raises(SourceError, match="no S3 credentials"):
        FrameReader(uri)


def test_reencode_to_s3_then_index_and_train_from_it(s3, tmp_path, monkeypatch, prefect_harness):
    monkeypatch.setenv("ABC_HOME", str(tmp_path / "ws"))
    from flows.prepare_data import prepare_data

    synthetic.write_dataset(tmp_path / "rec", episodes=2, seconds=1.0)
    prepare_data([str(tmp_path / "rec")], "recorder", "rec", cache=f"s3://{BUCKET}/prefix", val_fraction=0.0)
    catalog = Catalog(tmp_path / "ws" / "catalog.duckdb")
    rows = catalog.episodes("rec")
    assert {r["status"] for r in rows} == {"indexed"}
    assert all(r["cache_uri"].startswith(f"s3://{BUCKET}/prefix/rec/train/episode_") for r in rows)
    assert not list((tmp_path / "ws" / "cache" / "rec" / "train").glob("episode_*"))  # nothing left locally
    assert catalog.dataset("rec")["norm_stats_uri"] == f"s3://{BUCKET}/prefix/rec/norm_stats.json"
    with pytest.raises(ValueError, match="would split it"):  # its episodes stay where its norm stats are
        prepare_data([str(tmp_path / "rec")], "recorder", "rec", cache=f"s3://{BUCKET}/elsewhere")
    assert catalog.dataset("rec")["cache_uri"] == f"s3://{BUCKET}/prefix/rec"
    norm = NormStats.load(tmp_path / "ws" / "cache" / "rec" / "norm_stats.json")
    assert b"norm_stats" in read_bytes(f"s3://{BUCKET}/prefix/rec/norm_stats.json")
    ds = ChunkDataset([EpisodeRef(**r) for r in catalog.select_episodes(datasets=["rec"])], norm)
    assert ds[3]["images"].shape == (3, 3, 224, 224)


def test_a_wrong_key_fails_each_upload_at_once_and_leaves_nothing_behind(s3, tmp_path, monkeypatch, prefect_harness):
    monkeypatch.setenv("ABC_HOME", str(tmp_path / "ws"))
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "not-the-secret")
    from abc_core.video import storage
    from flows.outcome import NothingDone
    from flows.prepare_data import prepare_data

    waits = []
    monkeypatch.setattr(storage, "_pause", waits.append)  # a retry would wait first (time.sleep is global)
    synthetic.write_dataset(tmp_path / "rec", episodes=2, seconds=1.0)
    with pytest.raises(NothingDone, match="no usable episode"):
        prepare_data([str(tmp_path / "rec")], "recorder", "rec", cache=f"s3://{BUCKET}/prefix", val_fraction=0.0)
    rows = Catalog(tmp_path / "ws" / "catalog.duckdb").episodes("rec")
    assert [r["failed_stage"] for r in rows] == ["reencode", "reencode"]
    assert all("access denied" in r["error"] and "check the S3 credentials" in r["error"] for r in rows)
    assert waits == []  # refused credentials are not retried
    assert not list((tmp_path / "ws" / "cache" / "rec").rglob("episode_*"))  # no local leftovers


def test_server_gone_mid_read_fails_after_bounded_retries(s3, episode):
    _, uri = episode
    reader = FrameReader(uri)
    reader.stacked([0])
    s3.kill()
    try:
        start = time.monotonic()
        with pytest.raises(SourceError, match="S3 request failed 5 times"):
            reader.stacked([93])  # a GOP not fetched yet
        assert time.monotonic() - start < 15
    finally:
        s3.start()
    assert FrameReader(uri).stacked([93]).shape == (1, 672, 224, 3)  # the data survived the crash
