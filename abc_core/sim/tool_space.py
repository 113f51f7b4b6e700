"""The tool-point action space: a policy's actions as where each gripper's tool point should be, not as joint angles.

Per arm, ten numbers: the tool point's position (3, m, world frame), its rotation's first two columns (6, the
continuous 6-D representation) and the gripper (1). Forward kinematics of the station model turns recorded joint
vectors into this space for training (the cache stays ABC's joint layout); inverse kinematics (mink, as the
scripted experts reach) turns a policy's tool-point targets back into joint targets at run time. A grasp is then a
near-linear function of where the object is, where in joint space it is the arm's inverse kinematics (what it
changes in the learning benchmark: README, learning).

The policy's state is the joints with the tool pose appended (34 numbers), so it knows both where the arm is and
where its tool point is. The widths and names are plain declarations (the models and the data read them); MuJoCo
and mink are imported only when a ToolSpace is built."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from abc_core import layout
from abc_core.layout import SIDES

#: how a policy's actions are expressed: "joint", ABC's 14-D joint targets; "tool", tool-point poses (this module)
ACTION_SPACES = ("joint", "tool")
ARM_DIM = 10  #: per arm: position 3, rotation's first two columns 6, gripper 1
DIM = 2 * ARM_DIM
STATE_DIM = layout.DIM + DIM  #: the joints, then their tool pose


def dimension_names(space: str) -> tuple[str, ...]:
    """The names of an action space's dimensions, in order."""
    if space == "joint":
        return layout.JOINT_NAMES
    per_arm = ("x", "y", "z", "r11", "r21", "r31", "r12", "r22", "r32", "gripper")
    return tuple(f"{side}_tool_{n}" if n != "gripper" else f"{side}_gripper" for side in SIDES for n in per_arm)


def widths(space: str) -> tuple[int, int]:
    """(state, action) widths of a policy in `space`."""
    if space not in ACTION_SPACES:
        raise ValueError(f"action space {space!r}: expected one of {', '.join(ACTION_SPACES)}")
    return (layout.DIM, layout.DIM) if space == "joint" else (STATE_DIM, DIM)


def rotation(six: np.ndarray) -> np.ndarray:
    """The rotation matrix nearest a 6-D representation (its first two columns, Gram-Schmidt)."""
    a, b = six[:3], six[3:]
    x = a / max(np.linalg.norm(a), 1e-9)
    y = b - x * (x @ b)
    y /= max(np.linalg.norm(y), 1e-9)
    return np.c_[x, y, np.cross(x, y)]


class ToolSpace:
    """Joint vectors to tool-point poses and back, through the station model's kinematics (the arms alone)."""

    def __init__(self):
        import mujoco

        from abc_core.sim.ik import TCP, BimanualIK
        from abc_core.sim.station import StationConfig, build_spec

        self.model = build_spec(StationConfig()).compile()
        self.data = mujoco.MjData(self.model)
        self.ik = BimanualIK(self.model)
        self._arm_qpos = [self.model.joint(f"{s}_joint{i + 1}").qposadr[0] for s in SIDES for i in range(6)]
        self._sites = [self.model.site(TCP[s]).id for s in SIDES]

    def poses(self, joints: np.ndarray) -> np.ndarray:
        """(T, 20) tool-space vectors of (T, 14) joint vectors."""
        import mujoco

        joints = np.atleast_2d(np.asarray(joints, dtype=np.float64))
        out = np.empty((len(joints), DIM))
        grippers = list(layout.GRIPPER_INDICES)
        for t, q in enumerate(joints):
            self.data.qpos[self._arm_qpos] = np.r_[q[layout.LEFT_ARM], q[layout.RIGHT_ARM]]
            mujoco.mj_kinematics(self.model, self.data)
            for i, site in enumerate(self._sites):
                r = self.data.site_xmat[site].reshape(3, 3)
                out[t, i * ARM_DIM: (i + 1) * ARM_DIM] = np.r_[self.data.site_xpos[site], r[:, 0], r[:, 1],
                                                               q[grippers[i]]]
        return out

    def states_actions(self, sa: np.ndarray) -> np.ndarray:
        """A (T, 28) ABC states_actions array in this space: (T, 34 + 20), the state's joints and tool pose, then
        the action's tool pose."""
        states, actions = sa[:, : layout.DIM], sa[:, layout.DIM:]
        return np.concatenate([states, self.poses(states), self.poses(actions)], axis=1)

    def state(self, observed: np.ndarray) -> np.ndarray:
        """(34 + extra,) the policy's state for an observed one: the (14,) joints, their tool pose, then whatever
        followed the joints (a privileged policy's object poses)."""
        joints = np.asarray(observed, np.float64)[: layout.DIM]
        return np.r_[joints, self.poses(joints)[0], observed[layout.DIM:]]

    def joints(self, tool: np.ndarray, start14: np.ndarray) -> np.ndarray:
        """(14,) joint targets that put the tool points where `tool` (20,) says, solved from `start14` (the last
        command), grippers taken from `tool`."""
        import mink

        targets = {}
        for i, side in enumerate(SIDES):
            arm = tool[i * ARM_DIM: (i + 1) * ARM_DIM]
            targets[side] = mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rotation(arm[3:9])), arm[:3])
        out = self.ik.solve(start14, targets)
        out[list(layout.GRIPPER_INDICES)] = tool[[ARM_DIM - 1, DIM - 1]]
        return out


@lru_cache(maxsize=1)
def tool_space() -> ToolSpace:
    """This process's ToolSpace (its model compiled once; not to be shared between threads)."""
    return ToolSpace()


def in_space(sa: np.ndarray, space: str) -> np.ndarray:
    """A (T, 28) ABC states_actions array as a policy in `space` reads it: (T, state width + action width)."""
    widths(space)
    return sa if space == "joint" else tool_space().states_actions(sa)
