"""The training dataset, mixtures and SQL selection over a real prepared catalog."""

import numpy as np
import pytest
import torch

from abc_core.data.augment import AugmentConfig
from abc_core.data.dataset import ChunkDataset, DataConfig, EpisodeRef, make_loader
from abc_core.data.mixture import MixtureSampler, mixture, weights_by_hours
from abc_core.data.norm import NormStats
from abc_core.formats import synthetic
from abc_core.video.cache import CacheEpisode
from abc_core.video.reader import FrameReader
from catalog import Catalog


@pytest.fixture(scope="module")
def prepared(tmp_path_factory, prefect_harness):
    """Two small datasets through the real pipeline, in a workspace of this module's own."""
    import os

    home = tmp_path_factory.mktemp("ws")
    old = os.environ.get("ABC_HOME")
    os.environ["ABC_HOME"] = str(home)
    from flows.prepare_data import prepare_data

    data = tmp_path_factory.mktemp("data")
    synthetic.write_dataset(data / "a", episodes=4, seconds=1.5, seed=1)
    synthetic.write_dataset(data / "b", episodes=2, seconds=1.0, seed=2)
    prepare_data([str(data / "a")], "recorder", "a", val_fraction=0.0)
    prepare_data([str(data / "b")], "recorder", "b", val_fraction=0.0)
    yield home
    if old is None:
        os.environ.pop("ABC_HOME", None)
    else:
        os.environ["ABC_HOME"] = old


def dataset(home, name, **config):
    catalog = Catalog(home / "catalog.duckdb")
    refs = [EpisodeRef(**r) for r in catalog.select_episodes(datasets=[name])]
    return ChunkDataset(refs, NormStats.load(home / "cache" / name / "norm_stats.json"), DataConfig(**config))


def test_a_sample_is_the_step_its_index_names(prepared):
    ds = dataset(prepared, "a")
    index = ds.episodes[0].num_steps + 3  # step 3 of the second episode
    ep, k = ds.locate(index)
    sample = ds[index]
    assert (ep, k) == (ds.episodes[1], 3)
    sa = CacheEpisode(ep.cache_uri).states_actions()
    norm = ds.norm
    assert sample["episode_id"] == ep.episode_id and sample["step"] == k
    assert np.allclose(sample["state"].numpy(), (sa[k, :14] - norm.state.mean) / (norm.state.std + 1e-6), atol=1e-5)
    assert np.allclose(sample["actions"].numpy(), (sa[k:k + 30, 14:] - norm.actions.mean) / (norm.actions.std + 1e-6),
                       atol=1e-5)
    frames = FrameReader(ep.cache_uri).frames([k])
    assert sample["images"].shape == (3, 3, 224, 224) and sample["images"].dtype == torch.uint8
    assert np.array_equal(sample["images"][1].permute(1, 2, 0).numpy(), frames["left"][0])
    assert sample["subtask"] == ep.subtask_at(k) != "" and sample["operator_id"] in ("op-0", "op-1")
    assert sample["prompt"] in synthetic.TASKS.values()


def test_chunks_past_the_end_repeat_the_last_action_and_are_masked(prepared):
    ds = dataset(prepared, "a")
    last = ds.episodes[0].num_steps - 1
    sample = ds[last]
    assert sample["action_is_pad"].sum() == 29 and not sample["action_is_pad"][0]
    assert torch.allclose(sample["actions"][1:], sample["actions"][:1].expand(29, 14))


def test_augmentation_is_deterministic_per_sample_and_changes_the_top_view(prepared):
    plain = dataset(prepared, "a")
    aug = dataset(prepared, "a", augment=AugmentConfig(), seed=7)
    a1, a2, p = aug[12]["images"], aug[12]["images"], plain[12]["images"]
    assert torch.equal(a1, a2)
    assert not torch.equal(a1[0], p[0])
    assert not torch.equal(aug[13]["images"], dataset(prepared, "a", augment=AugmentConfig(), seed=8)[13]["images"])


def test_resize_to_the_configured_size(prepared):
    assert dataset(prepared, "a", image_size=96)[0]["images"].shape == (3, 3, 96, 96)


def test_sql_selection_returns_exactly_the_selected_episodes(prepared):
    catalog = Catalog(prepared / "catalog.duckdb")
    where = "operator_id = 'op-0' AND collected_at >= '2026-01-05 10:00'"
    selected = {(r["dataset"], r["episode_id"]) for r in catalog.select_episodes(where)}
    expected = {(r["dataset"], r["episode_id"]) for r in catalog.episodes(status="indexed")
                if r["operator_id"] == "op-0" and str(r["collected_at"]) >= "2026-01-05 10:00"}
    assert selected == expected and 0 < len(selected) < len(catalog.episodes())
    rows = catalog.select_episodes("task = 'pick_cube'", datasets=["b"])
    assert rows and {r["dataset"] for r in rows} == {"b"}
    assert all(label for r in rows for _, _, label in r["subtasks"])


def test_mixture_weights_are_honoured(prepared):
    parts = {"a": dataset(prepared, "a"), "b": dataset(prepared, "b")}
    concat, sampler = mixture(parts, {"a": 0.3, "b": 0.7}, num_samples=10_000, seed=3)
    order = list(sampler)
    share_b = np.mean([i >= len(parts["a"]) for i in order])
    assert abs(share_b - 0.7) < 0.02
    assert order == list(mixture(parts, {"a": 0.3, "b": 0.7}, num_samples=10_000, seed=3)[1])
    assert concat[order[0]]["dataset"] == ("b" if order[0] >= len(parts["a"]) else "a")
    hours = weights_by_hours({"a": 3.0, "b": 1.0})
    assert hours == {"a": 0.75, "b": 0.25}
    with pytest.raises(ValueError, match="sum to"):
        MixtureSampler([10, 10], [0.5, 0.6], 100)


def test_sample_weights_decide_which_steps_of_a_part_are_drawn():
    weights = [np.r_[np.ones(90), np.full(10, 9.0)], np.ones(50)]  # part 0's last 10 steps: half its weight
    order = MixtureSampler([100, 50], [0.5, 0.5], 20_000, seed=2, sample_weights=weights).global_order()
    first = order[order < 100]
    assert abs(np.mean(first >= 90) - 0.5) < 0.02
    assert np.bincount(order[order >= 100] - 100, minlength=50).min() > 100  # part 1 stays uniform
    with pytest.raises(ValueError, match="one per step"):
        MixtureSampler([100, 50], [0.5, 0.5], 10, sample_weights=[np.ones(100), np.ones(49)])
    with pytest.raises(ValueError, match="non-negative"):
        MixtureSampler([2], [1.0], 10, sample_weights=[np.array([1.0, -1.0])])


def test_keyframe_scores_mark_where_the_motion_changes(prepared, tmp_path):
    """An episode that holds still, moves at a constant speed, holds again and closes a gripper: the scores peak
    where the motion starts and stops, are highest within a horizon of the gripper closing, and are zero while the
    arm holds or moves steadily."""
    from abc_core.data.norm import compute_norm_stats
    from abc_core.video.cache import STATES_ACTIONS

    ds = dataset(prepared, "a")
    t = np.arange(120, dtype=np.float32)
    actions = np.zeros((120, 14), np.float32)
    actions[:, 0] = np.clip(t - 30, 0, 40) / 40  # still until 30, steady until 70, then still
    actions[100:, 6] = 1.0  # the left gripper closes at 100
    sa = np.concatenate([actions, actions], axis=1).astype("<f8")
    (tmp_path / STATES_ACTIONS).write_bytes(sa.tobytes())
    mine = ChunkDataset([EpisodeRef(str(tmp_path), "x", "e", 120)], compute_norm_stats([sa]), ds.config)
    scores = mine.keyframe_scores(horizon=10)
    assert scores.shape == (120,)
    assert scores[:20].max() == pytest.approx(0, abs=1e-5) and scores[42:58].max() == pytest.approx(0, abs=1e-4)
    assert (int(np.argmax(scores[:50])), int(np.argmax(scores[50:85])) + 50) == (30, 70)  # starts, stops
    assert scores[90:110].min() > 2 * scores[:85].max() and scores[110:].max() == pytest.approx(0, abs=1e-5)
    real = ds.keyframe_scores()  # a prepared dataset's: one per sample, finite, not all equal
    assert np.isfinite(real).all() and real.std() > 0 and len(real) == len(ds)


def test_ranks_shard_the_epoch_without_overlap():
    samplers = [MixtureSampler([100, 50], [0.5, 0.5], 1001, seed=1, rank=r, world_size=4) for r in range(4)]
    shards = [list(s) for s in samplers]
    assert all(len(s) == 251 for s in shards)
    glob = samplers[0].global_order().tolist()
    assert sorted(sum(shards, [])) == sorted(glob)
    interleaved = [shards[i % 4][i // 4] for i in range(len(glob))]
    assert interleaved == glob
    samplers[0].set_epoch(1)
    assert list(samplers[0]) != shards[0]


def test_workers_give_the_same_samples(prepared):
    ds = dataset(prepared, "a")
    indices = [0, 31, 77, 5]
    ds[0]  # this process has decoded video before its workers start
    loader = make_loader(ds, batch_size=2, sampler=indices, workers=2)
    batches = [b for _ in range(2) for b in loader]  # two epochs through the same workers
    direct = [ds[i] for i in indices]
    got = [b["images"][j] for b in batches[:2] for j in range(2)]
    assert all(torch.equal(g, d["images"]) for g, d in zip(got, direct, strict=True))
    assert [s for b in batches[2:] for s in b["step"].tolist()] == [d["step"] for d in direct]
