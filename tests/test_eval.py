"""Evaluation: the chunking runner, reference policies in real sim trials, a trained checkpoint through the sim-eval
flow and the sweep that only fills in what is missing."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from abc_core.eval.runner import ChunkingPolicy
from abc_core.eval.sim import ExpertPolicy, IdlePolicy, SimRobot, rubric_template, run_trial
from abc_core.sim.demos import run_expert
from abc_core.sim.env import make_env
from abc_core.sim.tasks import parse_task
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.bottles import BIN_CENTRE
from abc_core.video.decode import count_video_frames
from catalog import Catalog


def test_the_expert_as_a_policy_scores_as_the_expert_does(tmp_path):
    env = make_env("bottles", render=False, bottles=1)
    expected = [step[3] for step in run_expert(env, "fast", 4)][-1].rubric
    video = tmp_path / "expert.mp4"
    result = run_trial("bottles", 4, lambda e: ExpertPolicy(e, "fast", 4), video=video, image_size=32,
                       task_options={"bottles": 1})
    assert result.items == expected.items and result.strict_success
    assert count_video_frames(video) == result.steps  # one frame per step, stopped at strict success
    assert result.duration_s < result.time_limit_s
    assert result.timings.render > 0 and result.timings.physics > 0 and result.timings.policy > 0


def test_a_do_nothing_policy_scores_zero():
    result = run_trial("mugs", 0, lambda e: IdlePolicy(), image_size=32, max_seconds=2.0)
    assert result.score == 0 and result.max_score == 6 and result.steps == 60 and not result.strict_success


class Juggler(IdlePolicy):
    """Holds still while it drops one of two bottles into the bin by hand, then takes it back out."""

    def __init__(self, env):
        self.env, self.steps = env, 0

    def act(self, observation: dict) -> np.ndarray:
        self.steps += 1
        if self.steps in (3, 50):  # into the bin, then back on the table once it has landed and scored
            spot = [*BIN_CENTRE, 0.2] if self.steps == 3 else [0.3, BIN_CENTRE[1] + 0.25, 0.05]
            set_free_pose(self.env.station, "bottle0", spot)
        return super().act(observation)


def test_a_trial_records_its_best_progress_beside_its_last():
    result = run_trial("bottles", 0, Juggler, image_size=32, task_options={"bottles": 2}, max_seconds=3.0)
    assert result.progress == 0.0 and result.max_progress == 0.5 and not result.strict_success


def test_a_trial_renders_only_the_steps_whose_images_a_policy_reads(monkeypatch):
    env = make_env("bottles", 3, image_size=32, bottles=1)
    renders = []
    original = env.station.render
    monkeypatch.setattr(env.station, "render", lambda: renders.append(env.steps) or original())
    robot = SimRobot(env)
    robot.start(3)
    renders.clear()  # the reset's own observation
    for step in range(12):
        observation = robot.get_observation()
        if step % 4 == 0:  # a policy that replans every 4 steps sees what an eager render shows
            assert np.array_equal(observation["images"]["top"], original()["top"])
        robot.send_action(env.station.state())
    assert renders == [0, 4, 8]
    with pytest.raises(RuntimeError, match="moved on"):
        observation["images"]["top"]  # step 11's images, read after step 12 began
    robot.get_observation()["images"]["top"]
    assert renders[-1] == 12


def test_task_specs_and_rubric_templates():
    assert parse_task("bottles:bottles=1") == ("bottles", {"bottles": 1})
    assert list(rubric_template("bottles", bottles=2)) == ["bottle0 in bin", "bottle1 in bin"]
    with pytest.raises(ValueError, match="key=value"):
        parse_task("bottles:one")


def test_chunking_pins_the_executed_prefix_into_the_next_chunk(monkeypatch):
    from test_models import micro_policy

    from abc_core.data.norm import NormStats, Stats

    policy = micro_policy()
    identity = Stats(np.zeros(14), np.ones(14) - 1e-6, np.zeros(14), np.zeros(14))
    runner = ChunkingPolicy(policy, NormStats(identity, identity), "task", prefix=1, horizon=5)
    chunks, prefixes = [], []
    original = policy.sample

    def spy(cond, prefix=None, **kw):
        out = original(cond, prefix, **kw)
        chunks.append(out[0].clone())
        prefixes.append(None if prefix is None else prefix[0].clone())
        return out

    monkeypatch.setattr(policy, "sample", spy)
    obs = {"images": {r: np.zeros((32, 32, 3), np.uint8) for r in ("top", "left", "right")}, "state": np.zeros(14)}
    actions = [runner.act(obs) for _ in range(20)]
    assert runner.chunks == 5  # at steps 0, 4, 9, 14, 19: a new chunk when one action is left
    assert prefixes[0] is None and all(p.shape == (1, 14) for p in prefixes[1:])
    assert torch.allclose(prefixes[1][0], chunks[0][4])  # the 5th action of chunk 1 is pinned into chunk 2
    assert np.allclose(actions[4], chunks[0][4].numpy(), atol=1e-5)  # and it is what was executed
    assert np.allclose(actions[5], chunks[1][1].numpy(), atol=1e-5)  # then chunk 2 continues after it


@pytest.fixture
def trained_checkpoint(workspace, tmp_path):
    """A micro policy trained a few steps on real cache episodes, registered in the workspace's catalog."""
    from test_train import job, make_cache

    from abc_core.train import train
    from catalog import Catalog

    spec = job(tmp_path, make_cache(tmp_path), "tiny-run", steps=2, eval_every=2, checkpoint_every=2)
    train(spec, progress=False, recorder=Catalog(workspace.catalog_path))
    return "tiny-run/step_0000002"


@pytest.mark.usefixtures("prefect_harness")
def test_sim_eval_then_the_sweep_fills_in_only_what_is_missing_and_other_settings_rerun(workspace, trained_checkpoint):
    from abc_core.sim import EVAL_SEED
    from flows.sim_eval import sim_eval, sim_eval_sweep

    out = sim_eval([trained_checkpoint], ["bottles:bottles=1"], trials=2, videos=1, max_seconds=1.0, workers=2)
    assert out["trials_run"] == 2
    catalog = Catalog(workspace.catalog_path)
    trials = catalog.rows("SELECT * FROM trials ORDER BY seed")
    assert [(t["seed"], t["mode"], t["status"], t["max_score"]) for t in trials] == [
        (EVAL_SEED, "sim", "scored", 1), (EVAL_SEED + 1, "sim", "scored", 1)]  # by default, the held-out seeds
    assert trials[0]["video"] and count_video_frames(trials[0]["video"]) == 30 and trials[1]["video"] is None
    assert json.loads(trials[0]["config"])["prefix"] == 1
    items = catalog.rows("SELECT item, points, max_points FROM scores WHERE trial_id = ?", [trials[0]["trial_id"]])
    assert items == [{"item": "bottle0 in bin", "points": trials[0]["score"], "max_points": 1}]
    assert all(t["max_progress"] >= t["progress"] for t in trials)
    summary = json.loads(Path(out["summaries"][0]).read_text())  # ABC's evaluation summary, beside the videos
    assert Path(out["summaries"][0]).parent == workspace.evals_dir / trained_checkpoint / "bottles_bottles=1"
    assert summary == {"checkpoint_id": trained_checkpoint, "task": "bottles:bottles=1", "trials": 2,
                       "success_rate": sum(t["strict_success"] for t in trials) / 2,
                       "num_success": sum(t["strict_success"] for t in trials),
                       "mean_reward": sum(t["score"] for t in trials) / 2,
                       "mean_progress": sum(t["progress"] for t in trials) / 2,
                       "mean_max_progress": sum(t["max_progress"] for t in trials) / 2}

    assert sim_eval_sweep(["bottles:bottles=1"], trials=2, max_seconds=1.0)["trials_run"] == 0  # nothing missing
    again = sim_eval_sweep(["bottles:bottles=1"], trials=3, max_seconds=1.0)
    assert again["trials_run"] == 1 and again["results"][0]["seed"] == EVAL_SEED + 2
    scores = catalog.rows("SELECT * FROM checkpoint_scores")
    assert scores[0]["trials"] == 3 and scores[0]["mode"] == "sim"

    longer = sim_eval([trained_checkpoint], ["bottles:bottles=1"], trials=2, videos=0, max_seconds=1.5)
    assert longer["trials_run"] == 2  # scored under another cap: run again, and replaced
    caps = catalog.rows("SELECT seed, CAST(json_extract(config, '$.max_seconds') AS DOUBLE) AS cap FROM trials "
                        "ORDER BY seed")
    assert [c["cap"] for c in caps] == [1.5, 1.5, 1.0]
    assert catalog.rows("SELECT trials FROM checkpoint_scores") == [{"trials": 3}]
