"""DAgger building blocks: the passive-leader mapping through mink IK, the intervention state machine and the
prefix handoff back to the policy."""

import json
from pathlib import Path

import mink
import numpy as np
import pytest
import torch
from test_sim_ik import STARTS

from abc_core.dagger.intervention import InterventionStateMachine, Mode
from abc_core.dagger.leader import LeaderMapping
from abc_core.sim.ik import BimanualIK
from abc_core.sim.station import Station


@pytest.fixture(scope="module")
def station():
    return Station()


def moved_leader(ik, leader, side, translation=(0, 0, 0), turn=None):
    """Leader joints whose tool point has moved by `translation` (world) and turned by `turn` about itself."""
    pose = ik.tcp_pose(leader, side)
    rotation = pose.rotation() if turn is None else turn @ pose.rotation()
    goal = mink.SE3.from_rotation_and_translation(rotation, pose.translation() + np.asarray(translation))
    return ik.solve(leader, {side: goal})


@pytest.mark.parametrize("start", range(3), ids=["home", "reach", "twisted"])
def test_a_5cm_leader_delta_in_x_moves_the_follower_5cm_in_x(station, start):
    ik = BimanualIK(station.model)
    follower, leader = STARTS[start], STARTS[(start + 1) % 3]  # the two arms start in different poses
    mapping = LeaderMapping(ik)
    mapping.start(leader, follower)
    before = ik.tcp_pose(follower, "left").translation()
    joints = mapping.step(moved_leader(ik, leader, "left", (0.05, 0, 0)))
    station.set_joints(joints)  # checked in the simulator's own kinematics
    assert np.linalg.norm(station.site_pose("tcp_left")[0] - (before + [0.05, 0, 0])) < 0.002
    right = ik.tcp_pose(follower, "right").translation()
    assert np.linalg.norm(station.site_pose("tcp_right")[0] - right) < 0.002  # the other leader did not move


def test_a_leader_rotation_rotates_the_follower_likewise(station):
    ik = BimanualIK(station.model)
    follower, leader = STARTS[0], STARTS[1]
    mapping = LeaderMapping(ik)
    mapping.start(leader, follower)
    turn = mink.SO3.from_z_radians(0.25)
    joints = mapping.step(moved_leader(ik, leader, "right", turn=turn))
    station.set_joints(joints)
    want = turn @ ik.tcp_pose(follower, "right").rotation()
    _, got = station.site_pose("tcp_right")
    assert np.linalg.norm((want.inverse() @ mink.SO3.from_matrix(got)).log()) < 0.02
    assert np.linalg.norm(station.site_pose("tcp_right")[0] - ik.tcp_pose(follower, "right").translation()) < 0.003
    assert joints[6] == leader[6] and joints[13] == leader[13]  # grippers follow the leader's
    with pytest.raises(RuntimeError, match="before start"):
        LeaderMapping(ik).step(leader)


def test_state_machine_toggles_and_hands_the_last_actions_back():
    sm = InterventionStateMachine(prefix=2)
    flags = [sm.executed(np.full(14, i)) for i in range(3)]
    sm.press()
    assert sm.mode is Mode.TELEOP
    flags += [sm.executed(np.full(14, 10 + i)) for i in range(4)]
    back = sm.press()
    flags += [sm.executed(np.full(14, 20))]
    assert flags == [False] * 3 + [True] * 4 + [False]
    assert back.to is Mode.POLICY and back.step == 7
    assert back.prefix.shape == (2, 14) and back.prefix[:, 0].tolist() == [12, 13]  # the last two teleop actions
    assert [t.to for t in sm.transitions] == [Mode.TELEOP, Mode.POLICY]


def test_the_policy_continues_from_the_handed_back_prefix(monkeypatch):
    from test_models import micro_policy

    from abc_core.data.norm import NormStats, Stats
    from abc_core.eval.runner import ChunkingPolicy

    policy = micro_policy()
    unit = Stats(np.zeros(14), np.ones(14) - 1e-6, np.zeros(14), np.zeros(14))
    runner = ChunkingPolicy(policy, NormStats(unit, unit), "task", prefix=1, horizon=4)
    seen = []
    original = policy.sample
    monkeypatch.setattr(policy, "sample", lambda cond, prefix=None, **kw: seen.append(prefix) or original(
        cond, prefix, **kw))
    obs = {"images": {r: np.zeros((32, 32, 3), np.uint8) for r in ("top", "left", "right")}, "state": np.zeros(14)}
    runner.act(obs)
    last_teleop = np.full((1, 14), 0.3)
    runner.handoff(last_teleop)
    action = runner.act(obs)
    assert torch.allclose(seen[-1][0], torch.full((1, 14), 0.3), atol=1e-5)  # the new chunk starts from it
    assert not np.allclose(action, 0.3)  # and it is not sent again: the policy's next action follows it


def test_the_round_mixture_is_80_10_10_within_2_percent(tmp_path):
    from test_train import make_cache

    from abc_core.dagger.mixture import round_parts, runs
    from abc_core.data.dataset import DataConfig
    from abc_core.data.norm import NormStats
    from abc_core.train.loop import BatchStream, datasets

    assert runs(np.array([0, 1, 1, 0, 1], bool), True) == [(1, 3), (4, 5)]
    refs, norm = make_cache(tmp_path)
    flags = {r.episode_id: np.arange(r.num_steps) % 7 < 2 for r in refs[1:]}  # a few steps in every 7 teleop
    parts, weights = round_parts(refs[:1], refs[1:], flags)
    assert weights == {"previous": 0.8, "interventions": 0.1, "rest": 0.1}
    data, sizes, w = datasets(parts, NormStats.load(norm), DataConfig(image_size=32), weights)
    stream = iter(BatchStream(sizes, w, 100, 0, seed=3, rank=0, world=1))
    picks = np.array([index for _ in range(100) for _, index in next(stream)])  # 10,000 samples
    bounds = np.cumsum([0, *sizes])
    names = sorted({p.part for p in parts})  # datasets() orders the parts by name
    shares = {n: np.mean((picks >= bounds[i]) & (picks < bounds[i + 1])) for i, n in enumerate(names)}
    assert all(abs(shares[n] - weights[n]) < 0.02 for n in names), shares
    teleop = [p for p in parts if p.part == "interventions"]
    assert all(flags[p.episode_id][p.start:p.stop].all() for p in teleop)  # windows cover exactly the flagged steps
    assert sum(p.steps for p in parts if p.part != "previous") == sum(len(f) for f in flags.values())
    from dataclasses import replace

    kept = [replace(refs[1], stop=10), replace(refs[1], start=15)]  # the catalog's windows after a 10:15 cut
    clipped, _ = round_parts([], kept, flags)
    assert sum(p.steps for p in clipped) == refs[1].num_steps - 5
    assert all(p.stop <= 10 or p.start >= 15 for p in clipped)
    # an intervention the operator marked as discarded (and the steps around it) is drawn by neither part
    first = refs[1].episode_id
    dropped, _ = round_parts([], refs[1:2], flags, discarded={first: [[0, 9]]})
    assert sum(p.steps for p in dropped) == refs[1].num_steps - 9 and all(p.start >= 9 for p in dropped)


@pytest.mark.usefixtures("prefect_harness")
def test_one_tiny_round_updates_the_catalog_and_trains_a_child(workspace, tmp_path):
    from dataclasses import replace

    from test_train import job

    from abc_core.data.dataset import EpisodeRef
    from abc_core.formats import synthetic
    from abc_core.sim import DAGGER_BLOCK, DAGGER_SEED, EVAL_SEED
    from abc_core.train import TrainJob, train
    from catalog import Catalog
    from flows.dagger_round import dagger_round
    from flows.prepare_data import prepare_data

    synthetic.write_dataset(tmp_path / "demo", episodes=3, seconds=1.0, size=(64, 48))
    prepare_data([str(tmp_path / "demo")], "recorder", "demo", val_fraction=0.0, image_size=64)
    catalog = Catalog(workspace.catalog_path)
    refs = [EpisodeRef(**r) for r in catalog.select_episodes(datasets=["demo"])]
    base = job(tmp_path, (refs, workspace.norm_stats_path("demo")), "base", steps=2, eval_every=2, checkpoint_every=2)
    train(replace(base, val_episodes=refs[:1]), progress=False, recorder=catalog)

    tiny = {"steps": 2, "batch_size": 4, "warmup_steps": 1}
    row = dagger_round("base/step_0000002", episodes=2, train=tiny, eval_trials=1, eval_seconds=1.0, stall_s=1.0,
                       image_size=64)
    assert row["round"] == 1 and row["parent_checkpoint"] == "base/step_0000002"
    assert row["episodes"] == 2 and 0 < row["intervention_ratio"] <= 1
    child = catalog.checkpoint(row["new_checkpoint"])
    assert child["parent"] == "base/step_0000002" and child["path"]
    stored = catalog.rows("SELECT * FROM dagger_rounds")[0]
    assert stored["new_checkpoint"] == row["new_checkpoint"] and stored["sim_before"] is not None
    assert stored["sim_after"] is not None
    episodes = catalog.rows("SELECT status FROM episodes WHERE dataset = ?", [row["dataset"]])
    assert [e["status"] for e in episodes] == ["indexed", "indexed"]
    assert json.loads(stored["mixture"]) == {"previous": 0.8, "interventions": 0.1, "rest": 0.1}
    # by default the earlier data is the parent's own training set
    def trained_on(run_id):
        return TrainJob.load(Path(catalog.run(run_id)["run_dir"]) / "job.json")

    earlier = {(e.episode_id, e.start, e.stop) for e in trained_on(row["round_id"]).train_episodes
               if e.part == "previous"}
    assert earlier == {(e.episode_id, e.start, e.stop) for e in trained_on("base").train_episodes}
    again = dagger_round("base/step_0000002", episodes=2, train=tiny, eval_trials=1, eval_seconds=1.0, stall_s=1.0,
                         image_size=64)
    assert again["round_id"] == row["round_id"]  # a rerun resumes the same round
    assert catalog.rows("SELECT count(*) AS n FROM dagger_rounds")[0]["n"] == 1

    # seeds: round r's rollouts take the r-th DAgger block, both evaluations the held-out range
    second = dagger_round(episodes=1, train=tiny, eval_trials=1, eval_seconds=1.0, stall_s=1.0,
                          image_size=64)  # from the last round's checkpoint
    assert second["round"] == 2 and second["parent_checkpoint"] == row["new_checkpoint"]
    # its earlier data is what round 1 trained on, drawn as round 1 drew it: round 1's own interventions keep
    # their upweighting inside the 80 %
    mixture = json.loads(catalog.rows("SELECT mixture FROM dagger_rounds WHERE round = 2")[0]["mixture"])
    assert mixture == pytest.approx({"previous/previous": 0.64, "previous/interventions": 0.08,
                                     "previous/rest": 0.08, "interventions": 0.1, "rest": 0.1})
    assert json.loads(stored["mixture"]) == trained_on(row["round_id"]).mixture
    recorded = catalog.rows("SELECT dataset, episode_id FROM episodes WHERE dataset LIKE 'dagger-%' ORDER BY ALL")
    assert [(r["dataset"], r["episode_id"]) for r in recorded] == [
        (row["dataset"], f"{row['round_id']}-seed{DAGGER_SEED:05d}"),
        (row["dataset"], f"{row['round_id']}-seed{DAGGER_SEED + 1:05d}"),
        (second["dataset"], f"{second['round_id']}-seed{DAGGER_SEED + DAGGER_BLOCK:05d}")]
    assert {t["seed"] for t in catalog.rows("SELECT seed FROM trials")} == {EVAL_SEED}


class Scripted:
    """A policy that plays a script (a generator of the Driver's steps, given the driver, bottle0's x and y, its
    side and a downward grasp rotation across it), then holds still."""

    prefix = 1

    def __init__(self, env, script):
        self.env, self.script = env, script

    def reset(self) -> None:
        from abc_core.sim.experts.base import BASE, Driver, style
        from abc_core.sim.experts.bottles import side_of

        driver = Driver(self.env.station, style("careful"), np.random.default_rng(0))
        body = self.env.station.data.body("bottle0")
        x, y, _ = body.xpos
        side = side_of(y)
        down = driver.grasp_rotation(side, np.array([x, y, 0.01]), body.xmat.reshape(3, 3)[:, 2], BASE[side])

        def play():
            yield from self.script(driver, x, y, side, down)
            while True:
                yield from driver.hold("still", 1.0)

        self.steps = play()

    def act(self, observation: dict) -> np.ndarray:
        return next(self.steps)[0]

    def handoff(self, executed) -> None:
        pass


def sweep(driver, x, y, side, down):
    """Sweep the closed gripper along the table through the bottle."""
    from abc_core.sim.experts.base import pose

    yield from driver.move("over", 1.0, {side: pose([x - 0.1, y, 0.1], down)}, {side: 0.0})
    yield from driver.move("down", 0.5, {side: pose([x - 0.1, y, 0.01], down)})
    yield from driver.move("push", 1.5, {side: pose([x + 0.1, y, 0.01], down)})


def close_beside(driver, x, y, side, down):
    """Close the hand on the table 6 cm beside the bottle, then lift it."""
    from abc_core.sim.experts.base import pose
    from abc_core.sim.experts.bottles import GRASP_Z

    yield from driver.move("reach", 1.2, {side: pose([x, y + 0.06, 0.1], down)}, {side: 1.0})
    yield from driver.move("down", 0.7, {side: pose([x, y + 0.06, GRASP_Z], down)})
    yield from driver.move("close", 0.6, grip={side: 0.0})
    yield from driver.move("up", 0.8, {side: pose([x, y + 0.06, 0.2], down)})


def pick_up(driver, x, y, side, down):
    """Pick the bottle up and hold it over the table."""
    from abc_core.sim.experts.base import pose
    from abc_core.sim.experts.bottles import GRASP_Z

    yield from driver.move("reach", 1.2, {side: pose([x, y, 0.1], down)}, {side: 1.0})
    yield from driver.move("down", 0.7, {side: pose([x, y, GRASP_Z], down)})
    yield from driver.move("close", 0.6, grip={side: 0.0})
    yield from driver.move("up", 0.8, {side: pose([x, y, 0.2], down)})


def test_the_expert_takes_over_as_soon_as_the_policy_pushes_the_bottle(tmp_path):
    """The push trigger: the expert takes over within a step of the bottle having slid push_m along the table,
    seconds before the stall trigger would, so the segment starts about where the bottle lay; it then succeeds."""
    from abc_core import layout
    from abc_core.dagger.sim import TeleopTrigger, dagger_rollout
    from abc_core.eval.sim import make_env

    env = make_env("bottles", 0, "fast", 64, bottles=1)
    trigger = TeleopTrigger(stall_s=6.0, push_m=0.015, miss_s=0)  # its hand is shut from the start
    try:
        stats = dagger_rollout(env, Scripted(env, sweep), 0, tmp_path, "pushed", trigger=trigger)
    finally:
        env.close()
    flags = np.load(stats.folder / "interventions.npy")
    world = np.load(stats.folder / "environment_state.npy")[:, :3]
    slid = np.linalg.norm(world[:, :2] - world[0, :2], axis=1)
    push_m = trigger.push_m
    pushed_at, took_over = int(np.argmax(slid > push_m)), int(np.argmax(flags))
    assert slid.max() > push_m and flags.any()
    assert pushed_at <= took_over <= pushed_at + 2 < trigger.stall_s * layout.FPS
    assert slid[took_over] < 2 * push_m  # the push had not gone far
    assert stats.interventions == 1 and stats.strict_success


class Watched:
    """The scripted expert itself as the policy, in one operator style."""

    prefix = 1

    def __init__(self, env, style_name: str, seed: int):
        from abc_core.eval.sim import ExpertPolicy

        self.expert = ExpertPolicy(env, style_name, seed)
        self.reset, self.act = self.expert.reset, self.expert.act

    def handoff(self, executed) -> None:
        pass


@pytest.mark.parametrize("style_name", ["careful", "sloppy"])
def test_the_expert_never_takes_over_from_a_policy_that_does_as_it_does(tmp_path, style_name):
    """The stall trigger waits longer than the task's experts do between two gains (the careful style takes about 7
    s to its first bottle, the sloppy one longer when it fumbles), so a policy as good as they are is left alone;
    nor does the missed-grasp trigger take a fumble that opens again at once for a miss."""
    from abc_core.dagger.sim import TeleopTrigger, dagger_rollout
    from abc_core.eval.sim import make_env

    seed = 4  # the sloppy operator fumbles this grasp once
    env = make_env("bottles", seed, "fast", 32, bottles=1)
    try:
        stats = dagger_rollout(env, Watched(env, style_name, seed), seed, tmp_path, style_name,
                               trigger=TeleopTrigger(miss_s=1.0))
    finally:
        env.close()
    assert stats.strict_success and stats.interventions == 0


def test_taking_over_from_a_hand_that_holds_the_bottle_up_the_expert_carries_it_to_the_bin(tmp_path):
    """The expert finishes a pick the policy made: it carries the bottle on, instead of opening the hand to reach
    for it again (which drops it back onto the table)."""
    from abc_core.dagger.sim import TeleopTrigger, dagger_rollout
    from abc_core.eval.sim import make_env
    from abc_core.sim.experts.bottles import LIFTED
    from abc_core.sim.tasks.bottles import BIN_CENTRE, BIN_INNER

    env = make_env("bottles", 0, "fast", 32, bottles=1)
    try:
        stats = dagger_rollout(env, Scripted(env, pick_up), 0, tmp_path, "held", trigger=TeleopTrigger(stall_s=5.0))
    finally:
        env.close()
    flags = np.load(stats.folder / "interventions.npy")
    bottle = np.load(stats.folder / "environment_state.npy")[:, :3]
    took_over = int(np.argmax(flags))
    assert stats.interventions == 1 and stats.strict_success
    assert bottle[took_over, 2] > LIFTED  # the policy held it up
    after = bottle[took_over:]
    over_bin = np.all(np.abs(after[:, :2] - BIN_CENTRE[:2]) < BIN_INNER, axis=1)
    assert np.all((after[:, 2] > LIFTED) | over_bin)  # never back on the table


def test_the_expert_takes_over_a_second_after_the_policy_closes_a_hand_on_nothing(tmp_path):
    """The missed-grasp trigger: a hand the policy shut that still holds nothing 1 s later hands control to the
    expert then, long before the 12 s stall would; the expert then gets the bottle in."""
    from abc_core import layout
    from abc_core.dagger.sim import TeleopTrigger, dagger_rollout
    from abc_core.eval.sim import make_env

    env = make_env("bottles", 0, "fast", 32, bottles=1)
    try:
        stats = dagger_rollout(env, Scripted(env, close_beside), 0, tmp_path, "missed",
                               trigger=TeleopTrigger(miss_s=1.0))
    finally:
        env.close()
    flags = np.load(stats.folder / "interventions.npy")
    grip = np.load(stats.folder / "actions.npy")[:, list(layout.GRIPPER_INDICES)].min(axis=1)
    shut, took_over = int(np.argmax(grip < 0.2)), int(np.argmax(flags))
    assert stats.interventions == 1 and stats.strict_success
    assert shut + layout.FPS <= took_over <= shut + layout.FPS + 1
