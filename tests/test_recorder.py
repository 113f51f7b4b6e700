"""Our recorder format: what the simulator and the DAgger recorder write, read back as the same Episode."""

import json
from datetime import UTC, datetime

import numpy as np
import pytest

from abc_core.episode import EpisodeError, Subtask
from abc_core.formats import detect_format, recorder, synthetic


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    states, actions = rng.normal(size=(45, 14)), rng.normal(size=(45, 14))
    roles = ("top", "left", "right")
    frames = [{r: np.full((48, 64, 3), (k * 5 + i * 60) % 256, np.uint8) for i, r in enumerate(roles)}
              for k in range(45)]
    folder = recorder.write_episode(
        tmp_path, episode_id="r1", task="wipe", prompt="wipe the table", states=states, actions=actions,
        frames=iter(frames), operator_id="op-3", collected_at=datetime(2026, 3, 1, tzinfo=UTC),
        subtasks=[Subtask(0, 20, "reach"), Subtask(20, 45, "wipe")], interventions=np.arange(45) > 30,
        environment_state=states[:, :5] * 2)
    assert folder == tmp_path / "wipe" / "episode_r1"
    assert detect_format(tmp_path) == "recorder"
    meta = json.loads((folder / "episode.json").read_text())
    assert meta["format"] == "abc-recorder" and meta["num_steps"] == 45
    assert meta["camera_resolutions"]["top"] == [64, 48]

    [uri] = recorder.discover(tmp_path)
    ep = recorder.read(uri)
    assert ep.episode_id == "r1" and ep.operator_id == "op-3" and ep.prompt == "wipe the table"
    assert ep.collected_at == datetime(2026, 3, 1, tzinfo=UTC)
    assert np.array_equal(ep.states, states) and np.array_equal(ep.actions, actions)
    assert ep.subtasks == [Subtask(0, 20, "reach"), Subtask(20, 45, "wipe")]
    assert ep.extra["interventions"].sum() == 14
    assert np.array_equal(ep.environment_state, states[:, :5] * 2)
    decoded = list(ep.frames())
    assert len(decoded) == 45
    for k in (0, 22, 44):
        for r in ("top", "left", "right"):
            assert np.abs(decoded[k][r].astype(int) - frames[k][r]).mean() < 3


def test_video_state_length_mismatch(tmp_path):
    [folder] = synthetic.write_dataset(tmp_path, episodes=1, seconds=1.0)
    states = np.load(folder / "states.npy")
    np.save(folder / "states.npy", np.vstack([states, states[-1:]]))
    np.save(folder / "actions.npy", np.vstack([states, states[-1:]]))
    with pytest.raises(EpisodeError) as info:
        recorder.read(recorder.discover(tmp_path)[0])
    assert f"episode_{folder.name[8:]}: {len(states)} video frames in top.mp4, {len(states) + 1} state rows" in str(
        info.value)
    assert str(folder / "top.mp4") in str(info.value)


def test_missing_video_file(tmp_path):
    [folder] = synthetic.write_dataset(tmp_path, episodes=1, seconds=1.0)
    (folder / "left.mp4").unlink()
    with pytest.raises(EpisodeError, match="missing video file left.mp4 for camera left"):
        recorder.read(recorder.discover(tmp_path)[0])
