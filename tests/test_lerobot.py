"""LeRobot reader: v3.0 and v2.1 datasets written on disk by `lerobot_builder`, read back as `Episode`s."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from lerobot_builder import write_lerobot_v3, write_lerobot_v21, write_mp4

from abc_core.episode import EpisodeError
from abc_core.formats import lerobot
from abc_core.formats.source import source_uri

CAMS = {"top": "observation.images.cam_high", "left": "observation.images.cam_left_wrist",
        "right": "observation.images.cam_right_wrist"}
LENGTHS = (20, 31, 25)
H, W = 48, 64


def blocky_frames(episode: int, camera: int, length: int) -> np.ndarray:
    """Four flat quadrants whose colours depend on (episode, camera, frame), so any frame decoded in the
    wrong place is closest to some other source frame."""
    i = np.arange(length)[:, None]
    frames = np.zeros((length, H, W, 3), np.uint8)
    for q, (ys, xs) in enumerate([(slice(0, 24), slice(0, 32)), (slice(0, 24), slice(32, 64)),
                                  (slice(24, 48), slice(0, 32)), (slice(24, 48), slice(32, 64))]):
        steps = np.array([37, 53, 71]) + 11 * q
        color = (i * steps + 90 * episode + 45 * camera + 60 * q) % 256
        frames[:, ys, xs] = color[:, None, None, :]
    return frames


def make_episodes(state_dim: int = 14, cams: dict[str, str] = CAMS, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [{
        "states": rng.normal(size=(t, state_dim)).astype(np.float32),
        "actions": rng.normal(size=(t, state_dim)).astype(np.float32),
        "frames": {key: blocky_frames(e, c, t) for c, key in enumerate(cams.values())},
        "task": f"fold towel {e}",
    } for e, t in enumerate(LENGTHS)]


def check_frames(episode, source: list[dict], index: int, cams: dict[str, str] = CAMS) -> None:
    """Every decoded frame is close to its own source frame and closer to it than to any other frame of any
    episode in the same camera (so the v3.0 timestamp window and frame alignment are both right)."""
    decoded = list(episode.frames())
    assert len(decoded) == episode.num_steps == LENGTHS[index]
    for role, key in cams.items():
        pool = np.concatenate([ep["frames"][key] for ep in source]).astype(np.float32)
        offset = sum(LENGTHS[:index])
        for step, frames in enumerate(decoded):
            image = frames[role]
            assert image.shape == (H, W, 3) and image.dtype == np.uint8
            diffs = np.abs(pool - image.astype(np.float32)).mean(axis=(1, 2, 3))
            assert diffs[offset + step] < 8, (role, step, diffs[offset + step])
            assert int(np.argmin(diffs)) == offset + step, (role, step)


@pytest.fixture(scope="module")
def v3_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("v3") / "bimanual"
    # Video files hold 2 episodes each, metadata files 2, data one file: three different groupings.
    write_lerobot_v3(root, make_episodes(), episodes_per_video_file=2, episodes_per_meta_file=2)
    return root


@pytest.fixture(scope="module")
def v21_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("v21") / "bimanual"
    write_lerobot_v21(root, make_episodes(), chunks_size=2)  # episode 2 lands in chunk-001
    return root


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_round_trip(version, v3_root, v21_root):
    root = v3_root if version == "v3.0" else v21_root
    source = make_episodes()
    uris = lerobot.discover(root)
    assert uris == [source_uri(root, episode_index=i) for i in range(3)]
    for i, uri in enumerate(uris):
        ep = lerobot.read(uri)
        assert ep.episode_id == f"{i:06d}" and ep.name == f"episode_{i:06d}"
        assert ep.task == ep.prompt == f"fold towel {i}"
        assert ep.states.dtype == ep.actions.dtype == np.float64
        np.testing.assert_array_equal(ep.states, source[i]["states"].astype(np.float64))
        np.testing.assert_array_equal(ep.actions, source[i]["actions"].astype(np.float64))
        assert ep.camera_resolutions == {"top": (W, H), "left": (W, H), "right": (W, H)}
        assert (ep.source_uri, ep.source_format, ep.t0_ns) == (uri, "lerobot", 0)
        assert ep.extra["lerobot_version"] == version and ep.extra["fps"] == 30
        check_frames(ep, source, i)


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_the_environment_state_is_read_where_the_dataset_has_one(version, v3_root, tmp_path):
    source = make_episodes()
    for i, ep in enumerate(source):
        ep["observation.environment_state"] = np.random.default_rng(i).normal(size=(LENGTHS[i], 6)).astype(np.float32)
    root = tmp_path / "with-environment"
    (write_lerobot_v3 if version == "v3.0" else write_lerobot_v21)(root, source)
    for i, uri in enumerate(lerobot.discover(root)):
        ep = lerobot.read(uri)
        np.testing.assert_array_equal(ep.environment_state, source[i]["observation.environment_state"])
    assert lerobot.read(lerobot.discover(v3_root)[0]).environment_state is None


def test_v3_episode_in_second_half_of_shared_file_gets_its_own_frames(v3_root):
    # Episode 1 starts 20 frames into videos/<key>/chunk-000/file-000.mp4; episode 2 opens file-001.
    meta = pq.read_table(v3_root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert meta[1][f"videos/{CAMS['top']}/file_index"] == 0
    assert meta[1][f"videos/{CAMS['top']}/from_timestamp"] == pytest.approx(20 / 30)
    ep = lerobot.read(source_uri(v3_root, episode_index=1))
    check_frames(ep, make_episodes(), 1)
    assert len(list(ep.frames())) == 31  # re-iterable


def test_v3_av1_gop2_like_lerobot_defaults(tmp_path):
    source = make_episodes()
    root = write_lerobot_v3(tmp_path / "av1", source, codec="libsvtav1", episodes_per_video_file=3)
    for i in range(3):
        check_frames(lerobot.read(source_uri(root, episode_index=i)), source, i)


def test_custom_mapping(tmp_path):
    cams = {"top": "observation.images.front", "left": "observation.images.wrist_l",
            "right": "observation.images.wrist_r"}
    source = make_episodes(state_dim=16, cams=cams)
    for ep in source:  # grippers in metres at source positions 7 and 15, partly outside [0, 0.08]
        ep["states"][:, [7, 15]] = np.linspace(-0.02, 0.1, len(ep["states"]))[:, None]
    root = write_lerobot_v3(tmp_path / "custom", source, state_key="observation.qpos")
    order = [8, 9, 10, 11, 12, 13, 15, 0, 1, 2, 3, 4, 5, 7]  # the source stores the right arm first
    options = {"state_key": "observation.qpos", "state_indices": order, "action_indices": list(range(14)),
               "cameras": {"top": "observation.images.front", "left": ["observation.images.nope",
                                                                       "observation.images.wrist_l"],
                           "right": "observation.images.wrist_r"},
               "gripper_range": [0.0, 0.08]}
    ep = lerobot.read(lerobot.discover(root, **options)[0], **options)
    states = source[0]["states"].astype(np.float64)
    np.testing.assert_array_equal(ep.states[:, [0, 1, 2, 3, 4, 5]], states[:, 8:14])
    np.testing.assert_array_equal(ep.states[:, 7:13], states[:, 0:6])
    np.testing.assert_allclose(ep.states[:, 6], np.clip(states[:, 15] / 0.08, 0, 1))
    np.testing.assert_allclose(ep.states[:, 13], np.clip(states[:, 7] / 0.08, 0, 1))
    assert ep.states[0, 6] == 0.0 and ep.states[-1, 6] == 1.0
    np.testing.assert_allclose(ep.actions[:, 6], np.clip(source[0]["actions"][:, 6] / 0.08, 0, 1))
    assert ep.extra["camera_keys"] == cams
    check_frames(ep, source, 0, cams)


def test_default_cameras_try_other_common_names(tmp_path):
    cams = {"top": "observation.images.top", "left": "observation.images.left_wrist",
            "right": "observation.images.right_wrist"}
    root = write_lerobot_v21(tmp_path / "names", make_episodes(cams=cams)[:1])
    assert lerobot.read(lerobot.discover(root)[0]).extra["camera_keys"] == cams


def test_detect_discover_guess_id(v3_root, v21_root, tmp_path):
    assert lerobot.detect(v3_root) and lerobot.detect(v21_root)
    assert not lerobot.detect(tmp_path) and not lerobot.detect(v3_root / "meta/info.json")
    uris = lerobot.discover(v21_root)
    assert [lerobot.guess_id(u) for u in uris] == ["000000", "000001", "000002"]
    with pytest.raises(ValueError, match="meta/info.json"):
        lerobot.discover(tmp_path)


@pytest.mark.parametrize("options, message", [
    ({"state_indices": list(range(13))}, "13 entries, expected 14"),
    ({"action_indices": [-1] + list(range(13))}, "non-negative integers"),
    ({"cameras": {"front": "observation.images.x"}}, "unknown role"),
    ({"gripper_range": [1.0, 0.0]}, "lo < hi"),
])
def test_mapping_validation(options, message):
    with pytest.raises(ValueError, match=message):
        lerobot.LeRobotMapping(**options)


def copy_dataset(src, dst):
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_task_falls_back_to_task_index(version, v3_root, v21_root, tmp_path):
    # An episode row that lists no tasks: the first data row's task_index is looked up in the tasks table.
    root = copy_dataset(v3_root if version == "v3.0" else v21_root, tmp_path / "ds")
    if version == "v3.0":
        path = root / "meta/episodes/chunk-000/file-001.parquet"  # holds episode 2
        table = pq.read_table(path)
        empty = pa.array([[] for _ in range(table.num_rows)], type=pa.list_(pa.string()))
        pq.write_table(table.set_column(table.column_names.index("tasks"), "tasks", empty), path)
    else:
        path = root / "meta/episodes.jsonl"
        rows = [{**json.loads(line), "tasks": []} for line in path.read_text().splitlines()]
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    ep = lerobot.read(source_uri(root, episode_index=2))
    assert ep.task == ep.prompt == "fold towel 2"


def test_missing_video_file(v3_root, v21_root, tmp_path):
    root = copy_dataset(v3_root, tmp_path / "v3")
    (root / f"videos/{CAMS['left']}/chunk-000/file-001.mp4").unlink()
    lerobot.read(source_uri(root, episode_index=1))  # episode 1 lives in file-000 and is unaffected
    with pytest.raises(EpisodeError, match=r"missing video file videos/observation.images.cam_left_wrist/"
                                           r"chunk-000/file-001.mp4 for camera left") as e:
        lerobot.read(source_uri(root, episode_index=2))
    assert e.value.episode == "episode_000002"

    root = copy_dataset(v21_root, tmp_path / "v21")
    (root / f"videos/chunk-001/{CAMS['top']}/episode_000002.mp4").unlink()
    with pytest.raises(EpisodeError, match=r"missing video file videos/chunk-001/observation.images.cam_high/"
                                           r"episode_000002.mp4 for camera top"):
        lerobot.read(source_uri(root, episode_index=2))


def test_frame_count_mismatch(v3_root, v21_root, tmp_path):
    root = copy_dataset(v21_root, tmp_path / "v21")
    video = root / f"videos/chunk-000/{CAMS['right']}/episode_000001.mp4"
    write_mp4(video, blocky_frames(1, 2, 28))
    with pytest.raises(EpisodeError, match="28 video frames for camera right .* 31 data rows") as e:
        lerobot.read(source_uri(root, episode_index=1))
    assert e.value.path == str(video)

    # v3.0: metadata whose window ends two frames early no longer covers the episode's rows.
    root = copy_dataset(v3_root, tmp_path / "v3")
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    col = f"videos/{CAMS['top']}/to_timestamp"
    ends = table.column(col).to_pylist()
    ends[0] -= 2 / 30
    pq.write_table(table.set_column(table.column_names.index(col), col, pa.array(ends)), path)
    with pytest.raises(EpisodeError, match=r"18 video frames in \[0.000, 0.600\) s for camera top"):
        lerobot.read(source_uri(root, episode_index=0))


def test_missing_feature_and_wrong_width(v3_root):
    uri = source_uri(v3_root, episode_index=0)
    missing = r"missing feature 'observation.qpos' \(state\) in meta/info.json"
    with pytest.raises(EpisodeError, match=missing) as e:
        lerobot.read(uri, state_key="observation.qpos")
    assert e.value.path.endswith("meta/info.json")
    with pytest.raises(EpisodeError, match="state indices reach position 20 but feature 'observation.state' "
                                           "is 14 wide"):
        lerobot.read(uri, state_indices=list(range(13)) + [20])
    with pytest.raises(EpisodeError, match=r"no feature for camera role 'top'.*observation.images.cam_high"):
        lerobot.read(uri, cameras={"top": "observation.images.front"})


def test_data_width_disagrees_with_info(tmp_path):
    root = write_lerobot_v21(tmp_path / "wide", make_episodes(state_dim=16)[:1])
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [14]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(EpisodeError, match=r"vectors of width \[16\], meta/info.json says 14") as e:
        lerobot.read(source_uri(root, episode_index=0))
    assert e.value.path.endswith("data/chunk-000/episode_000000.parquet")


def test_fps_other_than_30_is_refused(tmp_path):
    root = write_lerobot_v21(tmp_path / "fps50", make_episodes()[:1], fps=50)
    with pytest.raises(EpisodeError, match="dataset fps is 50; our clock is 30 Hz"):
        lerobot.read(source_uri(root, episode_index=0))


@pytest.mark.parametrize("template, value, reason", [
    ("data_path", "../../outside/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "outside the dataset root"),
    ("data_path", "/tmp/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "outside the dataset root"),
    ("data_path", "data/{chunk_index.__class__}/file-{file_index:03d}.parquet", "uses {chunk_index.__class__}"),
    ("video_path", "videos/{video_key}/{secret}.mp4", "uses {secret}"),
    ("video_path", 7, "expected a path template"),
])
def test_info_json_paths_stay_inside_the_dataset(v3_root, tmp_path, template, value, reason):
    """data_path and video_path come from the dataset: a template that leads out of its root, or that looks up
    anything but its own fields, fails the episode and reads nothing."""
    root = copy_dataset(v3_root, tmp_path / "v3")
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, template: value}))
    with pytest.raises(EpisodeError, match=re.escape(reason)) as e:
        lerobot.read(source_uri(root, episode_index=0))
    assert e.value.episode == "episode_000000" and "meta/info.json" in str(e.value)
