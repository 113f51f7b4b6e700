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
