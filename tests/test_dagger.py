"""DAgger building blocks: the passive-leader mapping through mink IK, the intervention state machine and the
prefix handoff back to the policy."""

import mink
import numpy as np
import pytest
import torch

from abc_core.dagger.intervention import InterventionStateMachine, Mode
from abc_core.dagger.leader import LeaderMapping
from abc_core.sim.ik import BimanualIK
from abc_core.sim.station import Station

STARTS = [np.r_[0.0, 0.6, 0.6, 0.0, 0.0, 0.0, 1.0, 0.0, 0.6, 0.6, 0.0, 0.0, 0.0, 1.0],
          np.r_[0.3, 0.9, 0.8, -0.2, 0.2, 0.1, 0.5, -0.2, 0.7, 0.5, 0.3, -0.1, 0.0, 0.0],
          np.r_[-0.4, 0.5, 1.0, 0.2, -0.3, 0.0, 1.0, 0.4, 1.0, 1.1, -0.2, 0.2, 0.3, 1.0]]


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
