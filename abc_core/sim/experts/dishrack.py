"""The dishrack demonstrator: each arm loads the plate on its side, one arm after the other. As a person lifts a
plate off a table, it slides the lower finger under the near rim with the hand tilted, tips the plate up on its
far edge, pinches the rim and keeps tipping until the plate stands on edge with the hand pointing down; then it
lifts it a little, turns it square to the slot, slides it in from the slot's open end, sets it on the rails and
lets go. A plate that was not lifted is tried again."""

from __future__ import annotations

from collections.abc import Iterator

import mink
import numpy as np

from abc_core import layout
from abc_core.sim.experts.base import BASE, Driver, Step, min_jerk, pose
from abc_core.sim.station import CENTRE_Y
from abc_core.sim.tasks.dishrack import (
    FOOT_HEIGHT,
    FOOT_RADIUS,
    LIFTED,
    LIP_HEIGHT,
    PLATE_HALF_THICKNESS,
    PLATE_RADIUS,
    PLATE_REST_Z,
    PLATES,
    RACK_HALF,
    UNDER_HEIGHT,
    Dishrack,
)

TILT = np.radians(30)  # the hand's downward tilt when sliding under the rim (shallower is out of reach near the base)
TIP_END = np.radians(88)  # the hand's tilt when the plate stands on edge (straight down is a wrist singularity)
INSIDE = 0.037  # how far inside the rim the tool point goes: the lower finger gets under it within ±12 mm
BELOW = 0.002  # the tool point starts this far below the rim's mid-plane, so the lower finger passes under it
GRIP_OPEN = 0.79  # a 74 mm opening for the 30 mm rim: the tilted pads clear the lip above and the table below
BACK_OFF = 0.06  # the last stretch before the grasp is along the tool's axis
LIFT = 0.06  # how far the plate standing on edge is lifted before it is carried
CARRY_PITCH = np.radians(60)  # the hand pitched along +x while carrying: a plate held upright this way is in reach
CARRY_BOTTOM = 0.05  # the plate's lowest point above the table while it slides into the slot (clears the rails)
# how much of the hand's error a guided move corrects each step, at most how much, and for how long after
GUIDE_GAIN, GUIDE_MAX, SETTLE_STEPS = 0.3, 0.02, 10
SWING_S = 0.4  # even a fast operator lets a plate hanging from a pinch stop swinging before aiming it
TRIES = 3


def tilted(tilt: float, approach: np.ndarray) -> mink.SO3:
    """Tool pointing along the horizontal `approach` tipped `tilt` downwards, closing in the vertical plane
    through it."""
    z = np.r_[np.cos(tilt) * approach[:2], -np.sin(tilt)]
    y = np.r_[np.sin(tilt) * approach[:2], np.cos(tilt)]
    return mink.SO3.from_matrix(np.c_[np.cross(y, z), y, z])


def carrying(flip: float, pitch: float = CARRY_PITCH) -> mink.SO3:
    """Hand pitched along +x, closing along ±y: the held plate stands in the x-z plane."""
    z = np.r_[np.cos(pitch), 0, -np.sin(pitch)]
    y = np.r_[0, flip, 0]
    return mink.SO3.from_matrix(np.c_[np.cross(y, z), y, z])


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    return mink.SO3.exp(axis / np.linalg.norm(axis) * angle).as_matrix()


class Tipping:
    """How a plate tips up about its far side: first about its foot's far edge, then, once its far rim reaches
    the table, about that rim. `carry(target, angle)` moves a pose held to the plate along."""

    def __init__(self, centre: np.ndarray, normal: np.ndarray, approach: np.ndarray):
        far = approach - approach @ normal * normal
        far /= np.linalg.norm(far)
        foot = centre + FOOT_RADIUS * far - (PLATE_HALF_THICKNESS + FOOT_HEIGHT) * normal
        rim = centre + PLATE_RADIUS * far - (PLATE_HALF_THICKNESS + UNDER_HEIGHT) * normal
        self.axis = np.cross([0, 0, 1.0], approach)  # turning about it lifts the near rim
        if rim[2] <= foot[2]:  # already on its rim
            self.first, self.switch, self.second = rim, 0.0, rim
            return
        angles = np.radians(np.arange(0, 90, 0.25))
        heights = np.array([(rotation(self.axis, a) @ (rim - foot))[2] for a in angles])
        self.switch = float(angles[np.argmax(heights <= 0)])
        self.first, self.second = foot, foot + rotation(self.axis, self.switch) @ (rim - foot)

    def carry(self, target: mink.SE3, angle: float) -> mink.SE3:
        r = rotation(self.axis, min(angle, self.switch))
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
    order = list(range(PLATES))
    if style.order == "random":
        rng.shuffle(order)

    def tip_path(label: str, seconds: float, end: float, goal_at, side: str) -> Iterator[Step]:
        """Tip the plate by `end` (rad) step by step; `goal_at(angle)` is where the tool rides on the rim."""
        steps = max(1, round(seconds * style.pace * layout.FPS))
        for k in range(1, steps + 1):
            s = k / steps
            yield from driver.move(label, step_s, {side: goal_at(end * (3 * s * s - 2 * s * s * s))})

    def guided(label: str, seconds: float, side: str, goal: mink.SE3, plate: int | None = None) -> Iterator[Step]:
        """A slow move watching the hand (or the held `plate`), as an operator corrects by eye: near the table
        the arm's wrist lags and dips below a commanded path, and a hanging plate drifts off the hand's line, so
        each step aims off by part of the error seen so far."""
        steps = max(1, round(seconds * style.pace * layout.FPS))

        def seen() -> np.ndarray:
            return station.site_pose(f"tcp_{side}")[0] if plate is None else task.plate(station, plate)[0]

        start, correction = driver.tool(side).translation(), np.zeros(3)
        offset = seen() - start  # the watched point from the commanded tool point
        for k in range(1, steps + SETTLE_STEPS + 1):
            s = min_jerk(min(1.0, k / steps))
            on_path = (1 - s) * start + s * goal.translation()
            yield from driver.move(label, step_s, {side: pose(on_path + correction, goal.rotation())})
            correction += GUIDE_GAIN * (on_path + offset - seen())
            correction *= min(1.0, GUIDE_MAX / (np.linalg.norm(correction) + 1e-9))  # no wind-up when blocked

    def reach_error(side: str, goal: mink.SE3) -> float:
        """How close IK gets from the commanded joints, given a few tries (a big turn of the wrist is far)."""
        joints = driver.command
        for _ in range(4):
            joints = driver.ik.solve(joints, {side: goal})
        return float(np.linalg.norm(driver.ik.tcp_pose(joints, side).translation() - goal.translation()))

    def held(side: str, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The plate's centre in the (real) tool frame, and that frame's rotation."""
        tcp, rot = station.site_pose(f"tcp_{side}")
        return rot.T @ (task.plate(station, i)[0] - tcp), rot

    def place_plate(side: str, centre: np.ndarray, rot: mink.SO3, i: int) -> mink.SE3:
        """The tool pose that puts the held plate's centre at `centre` with the hand turned to `rot`."""
        offset, _ = held(side, i)
        return pose(centre - rot.as_matrix() @ offset, rot)

    def nudge_plate(side: str, centre: np.ndarray, i: int) -> mink.SE3:
        """The hand, keeping its turn, shifted by what still parts the plate from `centre` (seen, not planned)."""
        tool = driver.tool(side)
        return pose(tool.translation() + centre - task.plate(station, i)[0], tool.rotation())

    for i in order:
        side = side_of(task.plate(station, i)[0][1])
        for _ in range(TRIES):
            centre, normal = task.plate(station, i)
            if normal[2] < 0.9 or task.in_rack(station, i):
                break  # standing in the rack, or knocked over beyond what this strategy picks up
            aim = driver.aim(centre)
            aim[2] = centre[2]  # the operator feels the table: only the horizontal aim is off
            approach = np.r_[aim[:2] - BASE[side][:2], 0]
            approach /= np.linalg.norm(approach)
            # the tool point under the rim's mid-plane, INSIDE the near rim
            grip = aim - (PLATE_RADIUS - INSIDE) * approach + [0, 0, (LIP_HEIGHT - UNDER_HEIGHT) / 2]
            hand = tilted(TILT, approach)
            start = pose(grip - [0, 0, BELOW], hand)
            back = pose(start.translation() - BACK_OFF * hand.as_matrix()[:, 2], hand)
            near = pose(start.translation() - 0.02 * hand.as_matrix()[:, 2], hand)
            if rng.random() < style.regrasp_p:  # a fumble: the finger stops short of the rim, close, notice
                short = -0.04 * approach
                yield from driver.move("reach plate", 1.4, {side: pose(back.translation() + short, hand)},
                                       {side: GRIP_OPEN})
                yield from driver.move("grasp", 1.0, {side: pose(start.translation() + short, hand)})
                yield from driver.move("grasp", 0.4, grip={side: 0.0})
                yield from driver.move("regrasp", 0.6, {side: back}, {side: GRIP_OPEN})
            yield from driver.move("reach plate", 1.4, {side: back}, {side: GRIP_OPEN})
            yield from driver.hold("reach plate", style.settle_s)
            yield from guided("grasp", 1.2, side, near)
            yield from guided("grasp", 1.2, side, start)
            yield from driver.hold("grasp", style.settle_s)
            # the lower finger lifts the rim while the hand keeps its tilt, rising to the rim's mid-plane
            tipping = Tipping(*task.plate(station, i), approach)
            yield from tip_path("grasp", 1.4, TILT, lambda a, t=tipping, g=grip, h=hand: pose(
                t.carry(pose(g - [0, 0, BELOW * (1 - a / TILT)], h), a).translation(), h), side)
            yield from driver.move("grasp", 0.4, grip={side: 0.0})
            yield from driver.hold("grasp", style.settle_s / 2)
            # pinched: the hand now turns with the plate until it stands on its edge, then lifts it
            tipping, pinch = Tipping(*task.plate(station, i), approach), driver.tool(side)
            yield from tip_path("lift", 2.2, TIP_END - TILT, lambda a, t=tipping, p=pinch: t.carry(p, a), side)
            tool = driver.tool(side)
            yield from driver.move("lift", 0.8, {side: pose(tool.translation() + [0, 0, LIFT], tool.rotation())})
            yield from driver.hold("lift", style.settle_s / 2)
            if task.plate(station, i)[0][2] < PLATE_REST_Z + LIFTED or "pad" not in task.touching(station, i):
                yield from driver.move("regrasp", 0.4, grip={side: GRIP_OPEN})  # not held: let go, go again
                tool = driver.tool(side)
                yield from driver.move("regrasp", 0.6, {side: pose(tool.translation() + [0, 0, 0.05], tool.rotation())})
                continue
            # turn the plate square to the slot (hand pitched along +x, closing along y, whichever way is in reach)
            slot = task.slot_centre(station, side)
            flip = min((1.0, -1.0), key=lambda f: reach_error(side, pose(slot, carrying(f))))
            rot, tool = carrying(flip), driver.tool(side)
            yield from driver.move("move over rack", 1.6, {side: pose(tool.translation(), carrying(flip, TIP_END))})
            # the foot stands out of one face, the lip out of the other: centre what the plate spans in the slot
            face = np.sign(task.plate(station, i)[1][1])
            slot[1] = driver.aim(slot)[1] + face * (FOOT_HEIGHT - LIP_HEIGHT) / 2
            lowest = slot[2] - PLATE_RADIUS
            entry = np.r_[slot[0] - RACK_HALF[0] - PLATE_RADIUS - 0.03, slot[1], slot[2] + CARRY_BOTTOM - lowest]
            # back off in x first, then across: a straight line would sweep the plate over the rack's corner
            aside = np.r_[entry[0], task.plate(station, i)[0][1], entry[2]]
            yield from driver.move("move over rack", 1.6, {side: place_plate(side, aside, rot, i)})
            yield from driver.move("move over rack", 1.6, {side: place_plate(side, entry, rot, i)})
            yield from driver.hold("move over rack", max(SWING_S, style.settle_s))
            for target, seconds in ((entry, 0.6), (np.r_[slot[:2], entry[2]], 2.0), (slot + [0, 0, 0.004], 1.0)):
                # look where the plate hangs now (it swings in the pinch as the hand turns) before each stretch
                yield from guided("insert", seconds, side, nudge_plate(side, target, i), i)
                yield from driver.hold("insert", max(SWING_S, style.settle_s) / 2)
            yield from driver.move("release", 0.4, grip={side: GRIP_OPEN})
            yield from driver.hold("release", style.settle_s + 0.2)
            tool = driver.tool(side)
            away = tool.translation() - 0.05 * tool.rotation().as_matrix()[:, 2] + [0, 0, 0.04]
            yield from driver.move("release", 0.6, {side: pose(away, tool.rotation())})
            break
        yield from driver.home("return home", 1.2, sides=(side,))
    yield from driver.home("return home", 0.6)
