"""The dishrack demonstrator: each arm loads the plate on its side, one arm after the other. Like a person lifting
a plate off a table, it slides the lower finger under the near rim with the hand tilted, tips the plate up on its
far edge, pinches the rim, keeps tipping it about that edge until it stands on edge with the hand pointing down,
lifts it, turns it square to the slot, lowers it in and lets go. A plate that was not lifted is tried again."""

from __future__ import annotations

from collections.abc import Iterator

import mink
import numpy as np

from abc_core import layout
from abc_core.sim.experts.base import Driver, Step, pose
from abc_core.sim.station import CENTRE_Y
from abc_core.sim.tasks.dishrack import (
    FOOT_HEIGHT,
    FOOT_RADIUS,
    LIP_HEIGHT,
    PLATE_HALF_THICKNESS,
    PLATE_RADIUS,
    PLATES,
    Dishrack,
)

APPROACH = np.r_[1.0, 0.0, 0.0]  # both arms reach out along +x and take the plate's near rim
TILT = np.radians(25)  # the hand's downward tilt when sliding under the rim (shallower is out of reach near the base)
TIP_END = np.radians(88)  # the hand's tilt when the plate stands on edge (straight down is a wrist singularity)
INSIDE = 0.033  # how far inside the rim the tool point goes: the lower finger gets under it within ±15 mm
BELOW = 0.005  # the tool point starts this far below the rim's mid-plane, so the lower finger passes under it
GRIP_OPEN = 0.55  # a 52 mm opening for the 16 mm rim: the tilted pads clear the lip and the table
BACK_OFF = 0.06  # the last stretch before the grasp is along the tool's axis
CARRY_Z = 0.15  # plate centre above the slot's when moving over the rack (its edge clears the tines)
TRIES = 3


def tilted(tilt: float, approach: np.ndarray = APPROACH) -> mink.SO3:
    """Tool pointing along `approach` tipped `tilt` downwards, closing in the vertical plane through it."""
    z = np.r_[np.cos(tilt) * approach[:2], -np.sin(tilt)]
    y = np.r_[np.sin(tilt) * approach[:2], np.cos(tilt)]
    return mink.SO3.from_matrix(np.c_[np.cross(y, z), y, z])


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    return mink.SO3.exp(axis / np.linalg.norm(axis) * angle).as_matrix()


class Tipping:
    """How a plate tips up about its far side: first about its foot's far edge, then, once its far rim reaches
    the table, about that rim. `carry(target, angle)` moves a pose held to the plate along."""

    def __init__(self, centre: np.ndarray, normal: np.ndarray, axis: np.ndarray):
        far = APPROACH - APPROACH @ normal * normal
        far /= np.linalg.norm(far)
        foot = centre + FOOT_RADIUS * far - (PLATE_HALF_THICKNESS + FOOT_HEIGHT) * normal
        rim = centre + PLATE_RADIUS * far - PLATE_HALF_THICKNESS * normal
        self.axis = axis
        if rim[2] <= foot[2]:  # already on its rim
            self.first, self.switch, self.second = rim, 0.0, rim
            return
        angles = np.radians(np.arange(0, 90, 0.25))
        heights = [foot[2] + (rotation(axis, a) @ (rim - foot))[2] for a in angles]
        self.switch = float(angles[np.argmax(np.array(heights) <= foot[2])])
        self.first, self.second = foot, foot + rotation(axis, self.switch) @ (rim - foot)

    def carry(self, target: mink.SE3, angle: float) -> mink.SE3:
        first = min(angle, self.switch)
        r = rotation(self.axis, first)
        p = self.first + r @ (target.translation() - self.first)
        if angle > self.switch:
            r2 = rotation(self.axis, angle - self.switch)
            p, r = self.second + r2 @ (p - self.second), r2 @ r
        return pose(p, mink.SO3.from_matrix(r @ target.rotation().as_matrix()))


def side_of(y: float) -> str:
    return "left" if y > CENTRE_Y else "right"


def demonstrate(task: Dishrack, driver: Driver) -> Iterator[Step]:
    station, rng, style = driver.station, driver.rng, driver.style
    step_s = 1 / (layout.FPS * style.pace)  # one control step of driver.move
    axis = np.cross([0, 0, 1], APPROACH)  # tipping about it lifts the near rim
    order = list(range(PLATES))
    if style.order == "random":
        rng.shuffle(order)

    def tip_path(label: str, seconds: float, start: float, end: float, goal_at, side: str) -> Iterator[Step]:
        """Tip the plate from `start` to `end` (rad); `goal_at(angle)` is where the tool point rides on the rim."""
        steps = max(1, round(seconds * style.pace * layout.FPS))
        for k in range(1, steps + 1):
            s = 3 * (k / steps) ** 2 - 2 * (k / steps) ** 3
            yield from driver.move(label, step_s, {side: goal_at(start + s * (end - start))})

    for i in order:
        side = side_of(task.plate(station, i)[0][1])
        for _ in range(TRIES):
            centre, normal = task.plate(station, i)
            if normal[2] < 0.9 or task.in_rack(station, i):
                break  # standing in the rack, or knocked over beyond what this strategy picks up
            aim = driver.aim(centre)
            aim[2] = centre[2]  # the operator feels the table: only the horizontal aim is off
            # the rim's mid-plane at the grip, and the point the plate tips about first (the foot's far edge)
            grip = aim - (PLATE_RADIUS - INSIDE) * APPROACH + [0, 0, LIP_HEIGHT / 2]
            hand = tilted(TILT)
            start = pose(grip - [0, 0, BELOW], hand)
            back = pose(start.translation() - BACK_OFF * hand.as_matrix()[:, 2], hand)
            if rng.random() < style.regrasp_p:  # a fumble: the finger stops short of the rim, close, notice
                short = -0.04 * APPROACH
                yield from driver.move("reach plate", 1.4, {side: pose(back.translation() + short, hand)},
                                       {side: GRIP_OPEN})
                yield from driver.move("grasp", 1.0, {side: pose(start.translation() + short, hand)})
                yield from driver.move("grasp", 0.4, grip={side: 0.0})
                yield from driver.move("regrasp", 0.6, {side: back}, {side: GRIP_OPEN})
            yield from driver.move("reach plate", 1.4, {side: back}, {side: GRIP_OPEN})
            yield from driver.hold("reach plate", style.settle_s)
            yield from driver.move("grasp", 1.2, {side: start})
            yield from driver.hold("grasp", style.settle_s)
            # the lower finger lifts the rim while the hand keeps its tilt, rising to the rim's mid-plane
            tipping = Tipping(*task.plate(station, i), axis)
            yield from tip_path("grasp", 1.0, 0.0, TILT, lambda a, t=tipping, g=grip, h=hand: pose(
                t.carry(pose(g - [0, 0, BELOW * (1 - a / TILT)], h), a).translation(), h), side)
            yield from driver.move("grasp", 0.4, grip={side: 0.0})
            yield from driver.hold("grasp", style.settle_s / 2)
            # pinched: the hand now turns with the plate until it stands on its edge
            tipping, held = Tipping(*task.plate(station, i), axis), driver.tool(side)
            yield from tip_path("lift", 1.6, 0.0, TIP_END - TILT, lambda a, t=tipping, h=held: t.carry(h, a), side)
            tool = driver.tool(side)
            yield from driver.move("lift", 0.8, {side: pose(tool.translation() + [0, 0, 0.12], tool.rotation())})
            centre, normal = task.plate(station, i)
            if centre[2] < task.slot_centre(station, side)[2] + 0.05:  # it slipped out: open and try again
                yield from driver.move("regrasp", 0.4, grip={side: GRIP_OPEN})
                tool = driver.tool(side)
                yield from driver.move("regrasp", 0.6, {side: pose(tool.translation() + [0, 0, 0.05], tool.rotation())})
                continue
            # square the plate to the slot (face normal along x) by turning the hand about the vertical
            tcp, _ = station.site_pose(f"tcp_{side}")
            turn = -np.arctan2(normal[1], normal[0]) if normal[0] > 0 else np.pi - np.arctan2(normal[1], normal[0])
            turn = (turn + np.pi) % (2 * np.pi) - np.pi
            spin = rotation(np.r_[0, 0, 1.0], turn)
            hang = spin @ (centre - tcp)
            rot = mink.SO3.from_matrix(spin @ driver.tool(side).rotation().as_matrix())
            slot = driver.aim(task.slot_centre(station, side))
            yield from driver.move("move over rack", 1.6, {side: pose(slot + [0, 0, CARRY_Z] - hang, rot)})
            yield from driver.hold("move over rack", style.settle_s / 2)
            yield from driver.move("insert", 1.2, {side: pose(slot + [0, 0, 0.006] - hang, rot)})
            yield from driver.move("release", 0.4, grip={side: 1.0})
            yield from driver.hold("release", style.settle_s + 0.2)
            tool = driver.tool(side)
            yield from driver.move("release", 0.6, {side: pose(tool.translation() + [0, 0, 0.08], tool.rotation())})
            break
        yield from driver.home("return home", 1.2, sides=(side,))
    yield from driver.home("return home", 0.6)
