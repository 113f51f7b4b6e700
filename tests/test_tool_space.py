"""The tool-point action space: forward kinematics of recorded joints for training, inverse kinematics of a policy's
tool-point targets when it runs, and a policy trained in it through the pipeline's own loop, runner and server."""

import json
from dataclasses import replace

import numpy as np
import pytest
from test_train import MICRO, cache, job  # noqa: F401 - cache is a fixture

from abc_core import layout
from abc_core.data.dataset import ChunkDataset, DataConfig
from abc_core.data.norm import NormStats, compute_norm_stats
from abc_core.eval.runner import ChunkingPolicy, to_joints
from abc_core.models.policy import preset
from abc_core.sim.ik import BimanualIK
from abc_core.sim.station import HOME
from abc_core.sim.tool_space import ARM_DIM, DIM, STATE_DIM, ToolSpace, dimension_names, rotation
from abc_core.video.cache import CacheEpisode

#: an arm pose away from home (shoulder turned, elbow bent, wrist rolled), both arms
REACH = np.r_[0.3, 1.0, 0.9, -0.2, 0.3, 0.5, 0.4, -0.3, 1.0, 0.9, 0.2, -0.3, -0.5, 0.7]


@pytest.fixture(scope="module")
def space():
    return ToolSpace()


def test_forward_kinematics_is_the_tool_points_pose(space):
    pose = space.poses(np.stack([HOME, REACH]))
    ik = BimanualIK(space.model)
    for row, joints in zip(pose, (HOME, REACH), strict=True):
        for i, side in enumerate(("left", "right")):
            arm = row[i * ARM_DIM: (i + 1) * ARM_DIM]
            frame = ik.tcp_pose(joints, side)
            assert np.allclose(arm[:3], frame.translation(), atol=1e-9)
            assert np.allclose(rotation(arm[3:9]), frame.rotation().as_matrix(), atol=1e-9)
            assert arm[9] == joints[layout.GRIPPER_INDICES[i]]
    assert len(dimension_names("tool")) == DIM and dimension_names("tool")[ARM_DIM - 1] == "left_gripper"


def test_inverse_kinematics_reaches_a_tool_pose_from_a_start_nearby(space):
    target = space.poses(REACH)[0]
    start = REACH + np.r_[0.05 * np.ones(6), 0, -0.05 * np.ones(6), 0]  # a few degrees off on every joint
    joints = space.joints(target, start)
    reached = space.poses(joints)[0]
    for i in range(2):
        arm, want = reached[i * ARM_DIM: (i + 1) * ARM_DIM], target[i * ARM_DIM: (i + 1) * ARM_DIM]
        assert np.linalg.norm(arm[:3] - want[:3]) < 1e-3  # within a millimetre
        assert np.abs(rotation(arm[3:9]) - rotation(want[3:9])).max() < 1e-2
    assert joints[list(layout.GRIPPER_INDICES)].tolist() == [REACH[6], REACH[13]]  # the grippers as asked
    # a chunk is solved step by step, each from the step before
    path = space.poses(np.linspace(HOME, REACH, 5))
    chunk = to_joints("tool", path, HOME)
    assert chunk.shape == (5, layout.DIM)
    assert np.abs(space.poses(chunk)[:, :3] - path[:, :3]).max() < 1e-3
    assert np.array_equal(to_joints("joint", REACH[None], HOME), REACH[None])  # joint space: as they are


def test_a_tool_space_dataset_gives_the_tool_pose_of_the_cached_joints(cache, space):  # noqa: F811
    refs, _ = cache
    norm = compute_norm_stats((CacheEpisode(r.cache_uri).states_actions() for r in refs), space="tool")
    assert len(norm.state.mean) == STATE_DIM and len(norm.actions.mean) == DIM
    data = ChunkDataset(refs, norm, DataConfig(image_size=32, action_space="tool"))
    sample = data[3]
    sa = CacheEpisode(refs[0].cache_uri).states_actions()
    assert sample["state"].shape == (STATE_DIM,) and sample["actions"].shape == (layout.CHUNK, DIM)
    state = norm.state.unnormalize(sample["state"].double().numpy())
    assert np.allclose(state[: layout.DIM], sa[3, : layout.DIM], atol=1e-5)  # the joints stay in the state
    assert np.allclose(state[layout.DIM:], space.poses(sa[3, : layout.DIM])[0], atol=1e-5)
    actions = norm.actions.unnormalize(sample["actions"].double().numpy())
    assert np.allclose(actions[:5], space.poses(sa[3:8, layout.DIM:]), atol=1e-5)


def test_the_action_space_sets_the_policys_widths():
    tool = preset("tiny")  # the tiny recipe's
    assert (tool.state_dim, tool.action_dim) == (STATE_DIM, DIM)
    joint = preset("tiny", action_space="joint")
    assert (joint.state_dim, joint.action_dim) == (layout.DIM, layout.DIM)
    assert (preset("S").state_dim, preset("S").action_dim) == (layout.DIM, layout.DIM)  # ABC's
    with pytest.raises(ValueError, match="action space tool: actions are 20 wide"):
        replace(MICRO, action_space="tool")
    with pytest.raises(ValueError, match="action space 'cartesian'"):
        replace(MICRO, action_space="cartesian")


def test_a_policy_trained_in_tool_space_runs_and_serves_joint_targets(tmp_path, cache, space):  # noqa: F811
    from abc_core.robot.policy_server import ServedPolicy
    from abc_core.train import train
    from abc_core.train.checkpoint import load_checkpoint

    refs, _ = cache
    norm = compute_norm_stats((CacheEpisode(r.cache_uri).states_actions() for r in refs), space="tool")
    norm_path = tmp_path / "tool_norm_stats.json"
    norm_path.write_text(json.dumps(norm.to_json()))
    policy = replace(MICRO, action_space="tool", state_dim=STATE_DIM, action_dim=DIM)
    spec = replace(job(tmp_path, cache, "tool", steps=2, eval_every=2, checkpoint_every=2), policy=policy,
                   norm_stats=str(norm_path))
    summary = train(spec, progress=False)
    assert np.isfinite(summary["metrics"]["val_action_error"])
    loaded = load_checkpoint(tmp_path / "tool" / "checkpoints" / "step_0000002")
    assert loaded.policy.config.action_space == "tool" and len(NormStats.load(norm_path).actions.mean) == DIM

    runner = ChunkingPolicy(loaded.policy, loaded.norm, "task", prefix=1, horizon=4)
    observation = {"images": {r: np.zeros((32, 32, 3), np.uint8) for r in layout.CAMERA_ROLES}, "state": REACH}
    queued = []
    original = runner._replan

    def spy(obs):
        original(obs)
        queued.append(loaded.norm.actions.unnormalize(np.stack(runner._queue).astype(np.float64)))

    runner._replan = spy
    actions = [runner.act(observation) for _ in range(3)]
    # joint targets, each the inverse kinematics of the chunk's tool pose from the command before (the first from
    # the observed joints), the grippers as asked
    command = REACH
    for sent, tool in zip(actions, queued[0][:3], strict=True):
        command = space.joints(tool, command)
        assert sent.shape == (layout.DIM,) and np.allclose(sent, command)
        assert np.allclose(sent[list(layout.GRIPPER_INDICES)], tool[[ARM_DIM - 1, DIM - 1]])

    served = ServedPolicy(tmp_path / "tool" / "checkpoints" / "step_0000002")
    answer = served.infer({"images": observation["images"], "state": REACH.tolist(), "prompt": "task"})
    assert answer["actions"].shape == (layout.CHUNK, layout.DIM)  # joint targets, whatever the policy's space
    assert served.metadata()["action_space"] == "tool" and served.metadata()["action_dim"] == layout.DIM


def test_a_tool_space_state_keeps_what_follows_the_joints():
    # a privileged policy appends object poses after the joints: they stay after the tool pose
    observed = np.r_[REACH, 0.3, -0.1, 1.0, 0.0]
    state = ToolSpace().state(observed)
    assert state.shape == (STATE_DIM + 4,) and np.array_equal(state[-4:], observed[layout.DIM:])
