"""The one place that knows the ABC data layout: the 14-D joint vector, camera roles and the 30 Hz clock."""

from __future__ import annotations

import numpy as np

SIDES = ("left", "right")  #: the arms, in the order the vectors list them
#: Per arm: 6 revolute joints (rad) then the gripper, normalized to [0, 1]. Left arm first.
ARM_JOINTS = 6
JOINT_NAMES: tuple[str, ...] = tuple(
    [f"left_joint{i}" for i in range(1, 7)]
    + ["left_gripper"]
    + [f"right_joint{i}" for i in range(1, 7)]
    + ["right_gripper"]
)
DIM = len(JOINT_NAMES)  # 14
GRIPPER_INDICES = (6, 13)
LEFT_ARM = slice(0, 6)
RIGHT_ARM = slice(7, 13)

#: Camera roles in the order they are stacked in the training cache, with the cache's camera names
#: (the names of the ABC release topics without the slash).
CAMERA_ROLES: tuple[str, ...] = ("top", "left", "right")
CACHE_CAMERA_NAMES = {"top": "top-camera", "left": "left-wrist-camera", "right": "right-wrist-camera"}

FPS = 30
TICK_NS = 33_333_333  # ABC's tick_ns: step k is at t0_ns + k·TICK_NS
ALIGNMENT = "fixed_clock_30hz_causal"

#: Cache image geometry: each camera letterboxed into a square, stacked vertically.
IMAGE_SIZE = 224
GOP = 30
MP4_TIME_BASE = 15360
PTS_PER_FRAME = MP4_TIME_BASE // FPS  # 512

#: ABC chunks: 30 future absolute joint targets per sample.
CHUNK = 30


def tick_times_ns(start_ns: int, end_ns: int) -> np.ndarray:
    """The causal 30 Hz clock: one tick after `start_ns`, up to and including `end_ns`."""
    if end_ns <= start_ns:
        return np.zeros(0, dtype=np.int64)
    n = int((end_ns - start_ns) // TICK_NS)
    return start_ns + TICK_NS * np.arange(1, n + 1, dtype=np.int64)


#: The environment state a simulated episode may record (privileged, for training targets only): per free object,
#: its position and unit quaternion (w, x, y, z).
OBJECT_POSE = 7
#: What a policy's environment-state readout regresses (PolicyConfig.environment_target): "pose", the state as
#: recorded; "position", each object's position; "position_axis", its position and its own z axis as the outer
#: product z zᵀ (upper triangle, 6 numbers), the same for a capsule, cylinder or plate turned end over end or
#: spun about that axis, which look alike, where their quaternions differ.
ENVIRONMENT_TARGETS = ("pose", "position", "position_axis")
#: when that target is taken: "step", each sample's own step; "start", its episode's first step (where the objects
#: start), which a runner estimates once, from an episode's first observation, and holds
ENVIRONMENT_AT = ("step", "start")


def check_environment_target(target: str) -> None:
    """An error unless `target` is one of ENVIRONMENT_TARGETS."""
    if target not in ENVIRONMENT_TARGETS:
        raise ValueError(f"environment_target {target!r}: expected one of {', '.join(ENVIRONMENT_TARGETS)}")


def check_environment_at(at: str) -> None:
    """An error unless `at` is one of ENVIRONMENT_AT."""
    if at not in ENVIRONMENT_AT:
        raise ValueError(f"environment_at {at!r}: expected one of {', '.join(ENVIRONMENT_AT)}")


def environment_target(state: np.ndarray, target: str) -> np.ndarray:
    """(T, E) recorded environment states -> (T, width) of `target` (one of ENVIRONMENT_TARGETS)."""
    check_environment_target(target)
    if target == "pose":
        return state
    if state.shape[1] % OBJECT_POSE:
        raise ValueError(f"environment state {state.shape[1]} wide: the {target!r} target needs {OBJECT_POSE} "
                         "numbers (position, quaternion) per object")
    from scipy.spatial.transform import Rotation

    poses = state.reshape(len(state), -1, OBJECT_POSE)
    if target == "position":
        return poses[..., :3].reshape(len(state), -1)
    axis = Rotation.from_quat(poses[..., 3:].reshape(-1, 4), scalar_first=True).as_matrix()[:, :, 2]
    rows, cols = np.triu_indices(3)
    outer = (axis[:, rows] * axis[:, cols]).reshape(*poses.shape[:2], len(rows))
    return np.concatenate([poses[..., :3], outer], -1).reshape(len(state), -1)
