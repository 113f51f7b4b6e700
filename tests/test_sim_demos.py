"""The sim as an environment, the bottles expert in every operator style, and its demonstrations going through
the data pipeline like teleoperated data."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core.formats import recorder
from abc_core.sim.demos import DemoSpec, generate, record_demo, render_placements, render_rollout, run_expert, segments
from abc_core.sim.env import make_env
from abc_core.sim.experts import STYLES
from abc_core.sim.station import HOME
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.bottles import BIN_CENTRE, BIN_INNER
from abc_core.train.placements import through_codec
from abc_core.video.cache import CacheEpisode
from abc_core.video.decode import count_video_frames, iter_video
from catalog import Catalog


def test_env_observations_have_the_configured_shape_and_a_seed_reproduces_the_start():
    env = make_env("bottles", seed=5, image_size=64, bottles=2)
    obs = env.reset()
    assert set(obs["images"]) == {"top", "left", "right"}
    assert all(im.shape == (64, 64, 3) and im.std() > 5 for im in obs["images"].values())
    assert obs["state"].shape == (14,) and np.allclose(obs["state"], HOME, atol=1e-6)
    start = env.station.data.qpos.copy()
    obs, info = env.step(HOME)
    assert info.rubric.max_score == 2 and info.step == 1 and not info.done
    env.reset(5)
    assert np.array_equal(env.station.data.qpos, start)
    env.reset(6)
    assert not np.array_equal(env.station.data.qpos, start)
    with pytest.raises(ValueError, match=r"\(14,\)"):
        env.step(np.zeros(7))
    env.close()


@pytest.mark.parametrize("bottles, seed", [(1, 0), (6, 0)])
@pytest.mark.parametrize("style", list(STYLES))
def test_the_bottles_expert_succeeds_in_every_style(style, bottles, seed):
    env = make_env("bottles", render=False, bottles=bottles)
    steps = list(run_expert(env, style, seed))
    labels, info = [s[2] for s in steps], steps[-1][3]
    assert info.rubric.strict_success, info.rubric.items
    assert info.time_s < env.task.time_limit_s
    assert {"reach bottle", "grasp", "lift", "move over bin", "release"} <= set(labels)
    assert np.allclose(env.station.state()[[0, 1, 2, 7, 8, 9]], HOME[[0, 1, 2, 7, 8, 9]], atol=0.05)  # home


def test_a_bottle_dropped_beside_the_bin_scores_nothing():
    env = make_env("bottles", render=False, bottles=2)
    env.reset(0)
    beside = BIN_CENTRE[0] + BIN_INNER[0] + 0.08
    set_free_pose(env.station, "bottle0", [beside, BIN_CENTRE[1], 0.25])  # just past the far wall
    set_free_pose(env.station, "bottle1", [BIN_CENTRE[0], BIN_CENTRE[1], 0.25])  # into it
    for _ in range(45):
        _, info = env.step(HOME)
    assert info.rubric.items == {"bottle0 in bin": 0, "bottle1 in bin": 1}
    x, _, z = env.station.data.body("bottle0").xpos
    assert x > beside - 0.03 and z < 0.1  # it really fell, and stands on the table


def test_subtask_segments_are_runs_of_labels():
    spans = segments(["reach", "reach", "grasp", "lift", "lift", "lift"])
    assert [(s.start_step, s.end_step, s.label) for s in spans] == [(0, 2, "reach"), (2, 3, "grasp"), (3, 6, "lift")]


def test_a_recorded_demo_has_frames_states_actions_and_phases_in_step(tmp_path):
    spec = DemoSpec("bottles", 3, "fast", image_size=48, task_options={"bottles": 1})
    folder, info = record_demo(spec, tmp_path)
    meta = json.loads((folder / "episode.json").read_text())
    states, actions = np.load(folder / "states.npy"), np.load(folder / "actions.npy")
    assert len(states) == len(actions) == meta["num_steps"] == info.step
    assert all(count_video_frames(folder / f"{r}.mp4") == len(states) for r in ("top", "left", "right"))
    assert meta["operator_id"] == "op-fast" and meta["prompt"] == "throw the plastic bottles into the bin"
    assert meta["extra"]["sim"]["strict_success"] is True
    spans = meta["subtasks"]
    assert spans[0]["start_step"] == 0 and spans[-1]["end_step"] == len(states)
    assert all(a["end_step"] == b["start_step"] for a, b in zip(spans, spans[1:], strict=False))
    grasp = next(s for s in spans if s["label"] == "lift")
    assert actions[grasp["start_step"], [6, 13]].min() < 0.1  # the left or right gripper is closed while lifting
    # the state is the observation before each action: the arm follows the commands with a lag
    assert np.abs(states[1:, :6] - actions[:-1, :6]).mean() < np.abs(states[:-1, :6] - actions[1:, :6]).mean() + 0.05
    # the bottle's pose at every step, recorded as the privileged environment state: where the seed put it at the
    # start, in the bin at the end
    env = make_env("bottles", 3, render=False, bottles=1)
    start = env.reset()["environment_state"]
    env.close()
    world = np.load(folder / "environment_state.npy")
    assert world.shape == (len(states), 7) and np.allclose(world[0], start, atol=1e-9)
    assert np.allclose(np.linalg.norm(world[:, 3:], axis=1), 1) and (world[:, 3] >= 0).all()
    assert np.linalg.norm(world[-1, :2] - BIN_CENTRE[:2]) < np.linalg.norm(world[0, :2] - BIN_CENTRE[:2]) - 0.05
    # a placement render is that first frame without the expert's run: the same poses, and the same views once
    # through the recorder's encoder (what no other placement's are)
    views, poses = render_placements("bottles", range(3, 5), image_size=48, bottles=1)
    assert poses.shape == (2, 7) and np.allclose(poses[0], world[0], atol=1e-9) and not np.allclose(*poses)
    first = next(iter_video(folder / "top.mp4")).astype(float)
    encoded = through_codec(views["top"], recorder.ENCODER, tmp_path / "renders.mp4")
    off = [(np.abs(frame - first).max(-1) > 50).sum() for frame in encoded]
    assert views["top"].shape == (2, 48, 48, 3) and off[0] <= 2 < off[1], off


def test_sim_demos_go_through_prepare_data(workspace, tmp_path, prefect_harness):
    from flows.prepare_data import prepare_data

    out = tmp_path / "sim demos"  # a space, which the source URI quotes
    folders = generate("bottles", 2, out, operators=2, workers=2, progress=False, image_size=48,
                       task_options={"bottles": 1})
    assert all((f / "episode.json").is_file() for f in folders)
    stamp = (folders[0] / "episode.json").stat().st_mtime_ns
    generate("bottles", 2, out, operators=2, progress=False, image_size=48, task_options={"bottles": 1})
    assert (folders[0] / "episode.json").stat().st_mtime_ns == stamp  # a rerun keeps what was recorded

    prepare_data([str(out)], "recorder", "sim-bottles", category="pick-and-place")
    catalog = Catalog(workspace.catalog_path)
    _, rows = catalog.query("SELECT episode_id, operator_id, status FROM episodes ORDER BY episode_id")
    assert rows == [("bottles-bottles1-seed00000", "op-careful", "indexed"),
                    ("bottles-bottles1-seed00001", "op-fast", "indexed")]
    labels = {r[0] for r in catalog.query("SELECT label FROM subtasks")[1]}
    assert {"reach bottle", "grasp", "lift", "move over bin", "release"} <= labels
    # the recorded object poses reach the training cache, one row per step
    for row in catalog.select_episodes(datasets=["sim-bottles"]):
        world = CacheEpisode(row["cache_uri"]).environment_state()
        assert world.shape == (row["num_steps"], 7)
    # what a pretraining run's vision stage renders placements of: the sim task its demonstrations say they ran
    from abc_core.formats import synthetic
    from tasks.train import recorded_sim_task

    assert recorded_sim_task(catalog, catalog.select_episodes(datasets=["sim-bottles"])) == "bottles:bottles=1"
    folders[0].rename(tmp_path / "moved")  # a source moved since it was ingested says nothing
    assert recorded_sim_task(catalog, catalog.select_episodes(datasets=["sim-bottles"])) is None
    synthetic.write_dataset(tmp_path / "other", episodes=1, seconds=0.5, size=(64, 48))
    prepare_data([str(tmp_path / "other")], "recorder", "other")
    assert recorded_sim_task(catalog, catalog.select_episodes()) is None  # not every episode was recorded in sim


def test_rollout_video_shows_three_views_with_the_score(tmp_path):
    path = tmp_path / "rollout.mp4"
    info = render_rollout("bottles", 2, path, "fast", image_size=48, bottles=1)
    frames = list(iter_video(path))
    assert len(frames) == info.step and frames[0].shape == (48, 144, 3)
    assert info.rubric.strict_success


def test_cli_sim_refuses_bad_options_before_any_work(workspace, tmp_path):
    runner = CliRunner()
    out = tmp_path / "demos"
    result = runner.invoke(app, ["sim", "demo-data", "--task", "bottles", "-o", "bottles=9", "--out", str(out)])
    assert result.exit_code == 2 and "bottles 9: expected 1 to 6" in result.output
    result = runner.invoke(app, ["sim", "render", "--task", "juggle"])
    assert result.exit_code == 2 and "unknown sim task 'juggle'" in result.output
    assert not out.exists()
