"""The passive-leader mapping (the ABC paper's intervention method, no motors in the leader arms): when an
intervention starts, take the forward kinematics of leader and follower; at every step, apply the leader tool's
motion since then to the follower's start pose — its translation in the world frame, its rotation about the tool
point — and solve the follower's joints with mink IK. Grippers follow the leader's directly. In simulation,
`SimulatedLeader` moves the leader arms as a human would, by the tool motion an expert wants."""

from __future__ import annotations

import mink
import numpy as np

from abc_core import layout
from abc_core.sim.ik import BimanualIK
from abc_core.sim.station import SIDES

GRIPPERS = list(layout.GRIPPER_INDICES)


def carry_motion(start: mink.SE3, now: mink.SE3, base: mink.SE3) -> mink.SE3:
    """`base` moved as a tool moved from `start` to `now`: the translation in the world frame, the rotation about
    the tool point."""
    rotation = now.rotation() @ start.rotation().inverse() @ base.rotation()
    translation = base.translation() + now.translation() - start.translation()
    return mink.SE3.from_rotation_and_translation(rotation, translation)


class LeaderMapping:
    def __init__(self, ik: BimanualIK, leader_ik: BimanualIK | None = None):
        """`ik`: the follower's kinematics; `leader_ik`: the leader's (the same arms by default)."""
        self.ik, self.leader_ik = ik, leader_ik or ik
        self._leader_start: dict[str, mink.SE3] = {}
        self._follower_start: dict[str, mink.SE3] = {}
        self._joints: np.ndarray | None = None

    def start(self, leader14: np.ndarray, follower14: np.ndarray) -> None:
        """The intervention begins: remember both arms' tool poses."""
        leader, follower = np.asarray(leader14, float), np.asarray(follower14, float)
        self._leader_start = {s: self.leader_ik.tcp_pose(leader, s) for s in SIDES}
        self._follower_start = {s: self.ik.tcp_pose(follower, s) for s in SIDES}
        self._joints = follower.copy()

    def follower_pose(self, leader14: np.ndarray, side: str) -> mink.SE3:
        now = self.leader_ik.tcp_pose(np.asarray(leader14, float), side)
        return carry_motion(self._leader_start[side], now, self._follower_start[side])

    def step(self, leader14: np.ndarray) -> np.ndarray:
        """The follower's 14-D joint targets for the leader's current joints."""
        if self._joints is None:
            raise RuntimeError("LeaderMapping.step before start: no intervention is running")
        targets = {side: self.follower_pose(leader14, side) for side in SIDES}
        self._joints = self.ik.solve(self._joints, targets)  # warm-started from the last solution
        out = self._joints.copy()
        out[GRIPPERS] = np.asarray(leader14, float)[GRIPPERS]
        return out

    def stop(self) -> None:
        self._joints = None


class SimulatedLeader:
    """The leader arms as a human moves them: grabbed in the follower's pose (the operator matches it by eye
    first, so every later motion stays in reach), then moved by the tool motion the human wants the follower
    to make (the expert's commands), solved through the leader's own IK."""

    def __init__(self, ik: BimanualIK):
        self.ik = ik

    def grab(self, follower14: np.ndarray) -> np.ndarray:
        self._joints = np.asarray(follower14, float).copy()
        self._leader0 = {s: self.ik.tcp_pose(self._joints, s) for s in SIDES}
        self._follower0 = {s: self.ik.tcp_pose(follower14, s) for s in SIDES}
        return self._joints.copy()

    def move(self, wanted14: np.ndarray) -> np.ndarray:
        # the leader moves the way the expert wants the follower's tool to move
        targets = {s: carry_motion(self._follower0[s], self.ik.tcp_pose(wanted14, s), self._leader0[s])
                   for s in SIDES}
        self._joints = self.ik.solve(self._joints, targets)
        self._joints[list(layout.GRIPPER_INDICES)] = wanted14[list(layout.GRIPPER_INDICES)]
        return self._joints.copy()
