"""The training cache: ABC's layout written exactly, checked independently here by reading packets back."""

import json
from fractions import Fraction

import av
import numpy as np
import pytest

from abc_core.data.norm import NormStats, compute_norm_stats
from abc_core.episode import Episode, EpisodeError
from abc_core.video import cache
from abc_core.video.cache import verify_cache_video
from abc_core.video.frame_index import FrameIndex
from abc_core.video.letterbox import letterbox
from abc_core.video.reader import FrameReader, verify_index


def make_episode(num_steps=75, sizes=None, episode_id="e1"):
    sizes = sizes or {"top": (160, 120), "left": (96, 96), "right": (120, 160)}  # (w, h)
    rng = np.random.default_rng(0)
    states, actions = rng.normal(size=(num_steps, 14)), rng.normal(size=(num_steps, 14))

    def image(role, k):
        w, h = sizes[role]
        y, x = np.mgrid[0:h, 0:w]
        base = {"top": 0, "left": 80, "right": 160}[role]
        img = np.stack([(x * 2 + k * 5) % 256, (y * 2 + base) % 256, np.full_like(x, (k * 3) % 256)], -1)
        return img.astype(np.uint8)

    def frames():
        for k in range(num_steps):
            yield {r: image(r, k) for r in sizes}

    ep = Episode(episode_id=episode_id, task="t", prompt="p", states=states, actions=actions, frames=frames,
                 camera_resolutions=sizes, source_uri="file:///nowhere", source_format="recorder")
    return ep, image


def psnr(a, b):
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return 10 * np.log10(255**2 / max(mse, 1e-9))


def test_cache_episode_has_abcs_layout(tmp_path):
    ep, image = make_episode()
    out = cache.write_episode(ep, tmp_path / "train" / "episode_e1")
    assert sorted(p.name for p in out.iterdir()) == sorted([cache.STATES_ACTIONS, cache.VIDEO, cache.METADATA])
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".tmp")]

    raw = np.fromfile(out / "states_actions.bin", dtype="<f8").reshape(75, 28)
    assert np.array_equal(raw[:, :14], ep.states) and np.array_equal(raw[:, 14:], ep.actions)

    meta = json.loads((out / "episode_metadata.json").read_text())
    assert meta["cameras"] == ["top-camera", "left-wrist-camera", "right-wrist-camera"]
    assert meta["num_steps"] == 75 and meta["tick_ns"] == 33_333_333
    assert meta["alignment"] == "fixed_clock_30hz_causal" and meta["task_name"] == "t"
    assert meta["camera_resolutions"]["top-camera"] == [160, 120]

    video = out / cache.VIDEO
    with av.open(str(video)) as c:
        s = c.streams.video[0]
        assert (s.width, s.height) == (224, 672)
        assert s.time_base == Fraction(1, 15360)
        assert s.codec_context.name == "h264" and s.codec_context.pix_fmt == "yuv420p"
        assert s.average_rate == 30
        packets = [p for p in c.demux(s) if p.size]
    assert [p.pts for p in packets] == [512 * k for k in range(75)]
    assert [p.dts for p in packets] == [p.pts for p in packets]  # no reordering: no B-frames
    assert [k for k, p in enumerate(packets) if p.is_keyframe] == [0, 30, 60]
    head = video.read_bytes()[:4096]
    assert 0 <= head.find(b"moov") < (head.find(b"mdat") if b"mdat" in head else 10**9)

    decoded = FrameReader(out).frames([0, 31, 74])
    for n, k in enumerate([0, 31, 74]):
        for role in ("top", "left", "right"):
            assert psnr(decoded[role][n], letterbox(image(role, k), 224)) > 30


def test_an_environment_state_reaches_the_samples_normalized_and_an_episode_without_one_is_flagged(tmp_path):
    from dataclasses import replace

    from abc_core.data.dataset import ChunkDataset, DataConfig, EpisodeRef, environment_stats

    ep, _ = make_episode(num_steps=40)
    world = np.random.default_rng(1).normal(3.0, 2.0, size=(40, 5))
    with_state = cache.write_episode(replace(ep, environment_state=world), tmp_path / "train" / "episode_e1")
    without = cache.write_episode(replace(ep, episode_id="e2"), tmp_path / "train" / "episode_e2")
    assert (with_state / cache.ENVIRONMENT).is_file() and not (without / cache.ENVIRONMENT).exists()
    assert np.array_equal(cache.CacheEpisode(str(with_state)).environment_state(), world)
    assert cache.CacheEpisode(str(without)).environment_state() is None

    refs = [EpisodeRef(str(f), "d", i, 40) for f, i in ((with_state, "e1"), (without, "e2"))]
    stats = environment_stats(refs)
    assert np.allclose(stats.mean, world.mean(0)) and np.allclose(stats.std, world.std(0))
    assert environment_stats(refs[1:]) is None
    narrow = cache.write_episode(replace(ep, episode_id="e3", environment_state=world[:, :2]),
                                 tmp_path / "train" / "episode_e3")
    with pytest.raises(ValueError, match="episode e3 .*: environment state 2 wide, expected 5"):
        environment_stats([*refs, EpisodeRef(str(narrow), "d", "e3", 40)])
    norm = compute_norm_stats([cache.CacheEpisode(r.cache_uri).states_actions() for r in refs])
    data = ChunkDataset(refs, norm, DataConfig(image_size=32, images=False), stats)
    first, other = data[7], data[40 + 7]
    assert first["has_environment_state"] and not other["has_environment_state"]
    assert np.allclose(first["environment_state"].numpy(), (world[7] - world.mean(0)) / world.std(0), atol=1e-5)
    assert not other["environment_state"].any()
    assert "environment_state" not in ChunkDataset(refs, norm, DataConfig(image_size=32, images=False))[0]
    with pytest.raises(EpisodeError, match="environment state of shape"):
        replace(ep, environment_state=world[:-1]).validate()
    with pytest.raises(EpisodeError, match="1 non-finite environment state values"):
        replace(ep, environment_state=np.where(np.arange(40)[:, None] == 3, np.nan, world)[:, :1]).validate()


def test_rewrite_replaces_the_episode_folder(tmp_path):
    ep, _ = make_episode(num_steps=31)
    dest = tmp_path / "train" / "episode_e1"
    cache.write_episode(ep, dest)
    (dest / "stale-file").write_text("x")
    cache.write_episode(ep, dest)
    assert not (dest / "stale-file").exists()
    assert sorted(p.name for p in dest.parent.iterdir()) == ["episode_e1"]


def test_frame_count_mismatch_is_an_error_and_leaves_nothing(tmp_path):
    ep, _ = make_episode(num_steps=40)
    frames = ep.frames
    ep.frames = lambda: (f for i, f in enumerate(frames()) if i < 39)
    with pytest.raises(EpisodeError, match="episode_e1: 39 video frames, 40 state rows"):
        cache.write_episode(ep, tmp_path / "train" / "episode_e1")
    assert list((tmp_path / "train").iterdir()) == []


def encode_default(path, n, **stream_options):
    """An MP4 as default tools write it: x264 defaults (GOP 250, B-frames) unless options say otherwise."""
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30, options=stream_options)
        s.width, s.height, s.pix_fmt = 224, 672, "yuv420p"
        rng = np.random.default_rng(1)
        for i in range(n):
            img = np.roll(rng.integers(0, 255, (672, 224, 3), dtype=np.uint8) // 4 + 64, i, axis=1)
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = i
            c.mux(s.encode(f))
        c.mux(s.encode(None))


def test_verifier_rejects_b_frames(tmp_path):
    encode_default(tmp_path / "b.mp4", 60)
    with pytest.raises(EpisodeError, match="episode_x: frame .*(no B-frames|keyframe)"):
        verify_cache_video(tmp_path / "b.mp4", 60, "episode_x")


def test_verifier_rejects_gop_other_than_30(tmp_path):
    encode_default(tmp_path / "g.mp4", 90, g="60", keyint_min="60", bf="0", sc_threshold="0")
    with pytest.raises(EpisodeError, match="frame 30 is not a keyframe"):
        verify_cache_video(tmp_path / "g.mp4", 90, "episode_x")


def test_index_reads_equal_a_sequential_decode(tmp_path):
    ep, _ = make_episode(num_steps=95)
    out = cache.write_episode(ep, tmp_path / "train" / "episode_e1")
    checked = verify_index(out, samples=10, seed=3)
    assert {0, 29, 30, 94} <= set(checked)
    index = FrameIndex(95)
    assert [index.keyframe(k) for k in (0, 29, 30, 59, 94)] == [0, 0, 30, 30, 90]
    assert index.pts(94) == 94 * 512
    with pytest.raises(IndexError):
        index.pts(95)


def test_norm_stats_match_numpy_and_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    episodes = [rng.normal(loc=i, scale=1 + i, size=(300 + 10 * i, 28)) for i in range(4)]
    stats = compute_norm_stats(iter(episodes))
    allrows = np.concatenate(episodes)
    assert np.allclose(stats.state.mean, allrows[:, :14].mean(0))
    assert np.allclose(stats.actions.std, allrows[:, 14:].std(0))
    assert np.allclose(stats.state.q01, np.quantile(allrows[:, :14], 0.01, axis=0))
    path = tmp_path / "norm_stats.json"
    path.write_text(json.dumps(stats.to_json()))
    loaded = NormStats.load(path)
    assert set(json.loads(path.read_text())["norm_stats"]) == {"state", "actions"}
    z = loaded.actions.normalize(allrows[:, 14:])
    assert np.allclose(z.mean(0), 0, atol=1e-9) and np.allclose(loaded.actions.unnormalize(z), allrows[:, 14:])


def test_torchcodec_backend_gives_the_same_frames_and_scans_nothing(tmp_path):
    ep, _ = make_episode(num_steps=95)
    out = cache.write_episode(ep, tmp_path / "train" / "episode_e1")
    indices = [0, 1, 29, 30, 31, 64, 94, 2]
    pyav, tc = FrameReader(out), FrameReader(out, backend="torchcodec")
    opened = tc.bytes_read
    assert np.array_equal(tc.stacked(indices), pyav.stacked(indices))
    assert tc.bytes_read - opened < (out / cache.VIDEO).stat().st_size  # random access, not a whole-file read


def test_the_position_axis_target_is_the_same_for_a_capsule_that_looks_the_same(tmp_path):
    """A capsule turned end over end or spun about its own axis looks the same, and its quaternion does not: the
    position_axis target (position and z zᵀ) is the same for all three, the pose target is not; samples carry the
    chosen target, normalized with stats of that target, and a state that is not 7 per object is an error that
    names the episode."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    from abc_core.data.dataset import ChunkDataset, DataConfig, EpisodeRef, environment_stats
    from abc_core.layout import environment_target

    lying = Rotation.from_euler("z", 0.7) * Rotation.from_euler("y", np.pi / 2)  # on the table, yawed 0.7 rad
    looks_alike = [lying, lying * Rotation.from_euler("x", np.pi), lying * Rotation.from_euler("z", 1.1)]
    poses = np.array([[0.3, -0.5, 0.02, *r.as_quat(scalar_first=True)] for r in looks_alike])
    target = environment_target(poses, "position_axis")
    assert target.shape == (3, 9) and np.allclose(target, target[0])
    axis = np.array([np.cos(0.7), np.sin(0.7), 0.0])
    assert np.allclose(target[0], [0.3, -0.5, 0.02, *np.outer(axis, axis)[np.triu_indices(3)]])
    assert not np.allclose(poses[1, 3:], poses[0, 3:]) and not np.allclose(poses[2, 3:], poses[0, 3:])
    assert np.array_equal(environment_target(poses, "position"), poses[:, :3])

    ep, _ = make_episode(num_steps=40)
    rng = np.random.default_rng(2)
    world = np.concatenate([rng.normal(size=(40, 3)), Rotation.random(40, rng).as_quat(scalar_first=True)], 1)
    folder = cache.write_episode(replace(ep, environment_state=world), tmp_path / "train" / "episode_e1")
    refs = [EpisodeRef(str(folder), "d", "e1", 40)]
    stats = environment_stats(refs, "position_axis")
    expected = environment_target(world, "position_axis")
    assert np.allclose(stats.mean, expected.mean(0))
    norm = compute_norm_stats([cache.CacheEpisode(str(folder)).states_actions()])
    sample = ChunkDataset(refs, norm, DataConfig(image_size=32, images=False, environment_target="position_axis"),
                          stats)[5]
    assert np.allclose(sample["environment_state"].numpy(), stats.normalize(expected[5]), atol=1e-5)
    odd = cache.write_episode(replace(ep, episode_id="e2", environment_state=world[:, :5]),
                              tmp_path / "train" / "episode_e2")
    with pytest.raises(ValueError, match="episode e2 .*environment state 5 wide: the 'position' target needs 7"):
        environment_stats([EpisodeRef(str(odd), "d", "e2", 40)], "position")
    with pytest.raises(ValueError, match="environment_target 'quaternion'"):
        DataConfig(environment_target="quaternion")
