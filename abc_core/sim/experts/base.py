"""What every scripted demonstrator shares: operator styles, and a driver that moves the tool points along
smooth Cartesian paths through mink IK the way a teleoperator's hands would.

An expert is a generator: it looks at the scene when a phase starts, then yields one (action14, subtask label)
per 30 Hz step; whoever runs it steps the station in between, so every phase sees where the objects really are."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import mink
import numpy as np

from abc_core import layout
from abc_core.sim.ik import BimanualIK
from abc_core.sim.station import CENTRE_Y, HOME, SIDES, Station

Step = tuple[np.ndarray, str]  # (action14, subtask label)
GRIP = {side: i for side, i in zip(SIDES, layout.GRIPPER_INDICES, strict=True)}
ARM = {"left": np.r_[layout.LEFT_ARM], "right": np.r_[layout.RIGHT_ARM]}
BASE = {"left": np.r_[0.0, 0.0], "right": np.r_[0.0, 2 * CENTRE_Y]}  #: each arm's base on the table (x, y)


@dataclass(frozen=True)
class Style:
    """How one simulated operator moves; the operator id goes into the data."""

    operator_id: str
    pace: float  #: multiplies every phase's duration (< 1 is faster)
    aim_noise_m: float  #: std of the error in each aimed-for position
    tremor_m: float  #: std of a slowly varying hand tremor added to every target
    order: str  #: "nearest" (plan the shortest tour) or "random"
    regrasp_p: float  #: chance that a grasp is fumbled (closed beside the object) and retried
    settle_s: float  #: hold before closing and after opening the gripper


STYLES = {
    "careful": Style("op-careful", pace=1.25, aim_noise_m=0.002, tremor_m=0.0005, order="nearest", regrasp_p=0.0,
                     settle_s=0.4),
    "fast": Style("op-fast", pace=0.7, aim_noise_m=0.004, tremor_m=0.001, order="nearest", regrasp_p=0.0,
                  settle_s=0.15),
    "sloppy": Style("op-sloppy", pace=1.0, aim_noise_m=0.006, tremor_m=0.002, order="random", regrasp_p=0.5,
                    settle_s=0.25),
}


def style(name: str) -> Style:
    if name not in STYLES:
        raise ValueError(f"unknown operator style {name!r}; available: {', '.join(STYLES)}")
    return STYLES[name]


def min_jerk(s: float) -> float:
    return s * s * s * (10 - 15 * s + 6 * s * s)


def across(axis: np.ndarray, approach: np.ndarray) -> mink.SO3:
    """A tool rotation that approaches along `approach` and closes across `axis` (a long object's direction)."""
    z = approach / np.linalg.norm(approach)
    y = np.cross(axis, z)
    y /= np.linalg.norm(y)
    return mink.SO3.from_matrix(np.c_[np.cross(y, z), y, z])


def pose(position, rotation: mink.SO3) -> mink.SE3:
    return mink.SE3.from_rotation_and_translation(rotation, np.asarray(position, dtype=np.float64))


class Driver:
    """Turns Cartesian tool-point goals into joint-target steps for both arms."""

    def __init__(self, station: Station, style: Style, rng: np.random.Generator, start: np.ndarray = HOME):
        self.station, self.style, self.rng = station, style, rng
        self.ik = BimanualIK(station.model)
        self.command = np.asarray(start, dtype=np.float64).copy()
        self._tremor = np.zeros((2, 3))

    def tool(self, side: str) -> mink.SE3:
        """Where the commanded joints put a tool point (not where the lagging arm is)."""
        return self.ik.tcp_pose(self.command, side)

    def reach_error(self, side: str, target: mink.SE3) -> float:
        """How far (m) the IK gets the tool point from `target`, starting from the commanded joints."""
        joints = self.ik.solve(self.command, {side: target})
        return float(np.linalg.norm(self.ik.tcp_pose(joints, side).translation() - target.translation()))

    def grasp_rotation(self, side: str, position: np.ndarray, axis: np.ndarray, base: np.ndarray) -> mink.SO3:
        """The steepest comfortable grasp across `axis` at `position`: like an operator tilting the hand, try
        pitches from straight down to 45° along the reach direction, closing either way round."""
        radial = np.r_[position[:2] - base[:2], 0.0]
        radial /= np.linalg.norm(radial)
        best = (np.inf, None)
        for pitch in np.radians([88, 75, 60, 45]):
            approach = np.cos(pitch) * radial + np.r_[0, 0, -np.sin(pitch)]
            for flip in (1, -1):
                rot = across(flip * axis, approach)
                error = self.reach_error(side, pose(position, rot))
                if error < 0.002:
                    return rot
                best = min(best, (error, rot), key=lambda e: e[0])
        return best[1]

    def aim(self, position) -> np.ndarray:
        return np.asarray(position, dtype=np.float64) + self.rng.normal(0, self.style.aim_noise_m, 3)

    def move(self, label: str, seconds: float, goals: dict[str, mink.SE3] | None = None,
             grip: dict[str, float] | None = None) -> Iterator[Step]:
        """Go to `goals` (side -> tool pose) along min-jerk paths while ramping the grippers to `grip`."""
        goals, grip = goals or {}, grip or {}
        steps = max(1, round(seconds * self.style.pace * layout.FPS))
        starts = {side: self.tool(side) for side in goals}
        grip_start = {side: self.command[GRIP[side]] for side in grip}
        for k in range(1, steps + 1):
            s = min_jerk(k / steps)
            targets = {}
            for i, side in enumerate(SIDES):
                if side not in goals:
                    continue
                # a tremor that wanders slowly (first-order filtered noise), as a hand does
                self._tremor[i] = 0.9 * self._tremor[i] + self.rng.normal(0, self.style.tremor_m, 3)
                a, b = starts[side], goals[side]
                position = (1 - s) * a.translation() + s * b.translation() + self._tremor[i]
                targets[side] = pose(position, a.rotation().interpolate(b.rotation(), s))
            if targets:
                self.command = self.ik.solve(self.command, targets)
            for side, value in grip.items():
                self.command[GRIP[side]] = grip_start[side] + (value - grip_start[side]) * min(1.0, 2 * k / steps)
            yield self.command.copy(), label

    def hold(self, label: str, seconds: float) -> Iterator[Step]:
        for _ in range(max(1, round(seconds * layout.FPS))):
            yield self.command.copy(), label

    def home(self, label: str, seconds: float, sides=SIDES) -> Iterator[Step]:
        """Back to the home arm joints (blended in joint space); the grippers stay as they are."""
        steps = max(1, round(seconds * self.style.pace * layout.FPS))
        start = self.command.copy()
        idx = np.concatenate([ARM[side] for side in sides])
        for k in range(1, steps + 1):
            self.command[idx] = start[idx] + (HOME[idx] - start[idx]) * min_jerk(k / steps)
            yield self.command.copy(), label
