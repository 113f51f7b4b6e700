"""The mugs demonstrator: each arm turns the mug on its side of the table right side up in two quarter turns, the
way an operator would with a wrist that cannot roll half a turn: grip the upside-down mug from the side, tip it
over and lay it down on its side, then grip it across its body and stand it up on its bottom.

Each quarter turn tilts the hand a quarter turn about the gripper's closing axis (horizontal, across the mug), from
leaning forward to leaning back over the mug or the other way round; both stay within the arm's reach near the
table, and the wrist camera stays clear of it. A grasp that did not lift the mug is tried again."""

from __future__ import annotations

from collections.abc import Iterator

import mink
import numpy as np

from abc_core.sim.experts.base import BASE, Driver, Step, pose
from abc_core.sim.tasks.mugs import MUG_RADIUS, Mugs

PAD_BEHIND_TCP = 0.024  # the pads' centre lies this far behind the tool point, along the approach
FORWARD, BACK = np.radians(25), np.radians(115)  # the tilts (from forward-horizontal, down) a quarter turn joins
MAX_YAW = np.radians(55)  # how far the hand turns from the direction out of the arm's base
GRIP_UPSIDE_DOWN = 0.035  # pads' centre above the table on the upside-down mug (from its rim)
# pads' centre from the bottom along the lying mug's axis, near its middle so it does not swing in the grip; a
# hand leaning back over the mug grips it nearer the rim, for its palm to pass over the handle
GRIP_LYING = {"forward": 0.055, "back": 0.066}
LIFT = 0.1
HOVER = 0.06
APPROACH = 0.08  # the last stretch before a grasp is straight along the tool's axis
FUMBLE_SHORT = 0.085  # the fingertips stop this far short of the mug's centre, in the air
TRIES = 5  # quarter turns per mug, two of them needed


def hand(forward: np.ndarray, tilt: float) -> mink.SO3:
    """Closing across `forward` (horizontal), approaching along it tilted `tilt` down; at tilt 0 this is HOME's
    orientation turned to face `forward`, and the tilt turns the hand about its closing axis."""
    a = np.cos(tilt) * forward - np.sin(tilt) * np.r_[0, 0, 1.0]
    y = np.cross([0, 0, 1.0], forward)
    return mink.SO3.from_matrix(np.c_[np.cross(y, a), y, a])


def tool_at(pads: np.ndarray, rot: mink.SO3) -> mink.SE3:
    """The tool pose that puts the pads' centre at `pads`."""
    return pose(pads + PAD_BEHIND_TCP * rot.as_matrix()[:, 2], rot)


def outward(direction: np.ndarray, base: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The horizontal line `direction` (either sense) as the sense pointing away from the arm's base, turned to
    within MAX_YAW of the straight-out direction."""
    radial = np.arctan2(*(at[:2] - base)[::-1])
    yaw = np.arctan2(direction[1], direction[0])
    off = (yaw - radial + np.pi / 2) % np.pi - np.pi / 2  # the line's angle from radial, folded into ±90°
    yaw = radial + np.clip(off, -MAX_YAW, MAX_YAW)
    return np.r_[np.cos(yaw), np.sin(yaw), 0.0]


def demonstrate(task: Mugs, driver: Driver) -> Iterator[Step]:
    station, rng, style = driver.station, driver.rng, driver.style
    order = list(range(task.mugs))
    if style.order == "random":
        rng.shuffle(order)

    def mug(i):
        body = station.data.body(f"mug{i}")
        frame = body.xmat.reshape(3, 3)
        return body.xpos.copy(), frame[:, 2].copy(), frame[:, 0].copy()  # bottom, axis, handle

    def quarter_turn(i, side, pads, forward, tilts, place_z, label) -> Iterator[Step]:
        """Grip with the pads' centre at `pads`, lift, turn the hand from tilts[0] to tilts[1], set down with the
        pads' centre at `place_z`, let go and back off."""
        start, end = hand(forward, tilts[0]), hand(forward, tilts[1])
        pads = driver.aim(pads)
        approach = start.as_matrix()[:, 2]
        if rng.random() < style.regrasp_p:  # a fumble: close short of the mug, notice, open and go again
            off = pads - FUMBLE_SHORT * approach
            yield from driver.move("reach mug", 1.2, {side: tool_at(off - APPROACH * approach, start)}, {side: 1.0})
            yield from driver.move("grasp", 0.6, {side: tool_at(off, start)})
            yield from driver.move("grasp", 0.4, grip={side: 0.0})
            yield from driver.move("regrasp", 0.5, {side: tool_at(off - APPROACH * approach, start)}, {side: 1.0})
        above = pads - APPROACH * approach
        # come down onto the line of approach from above: the hand may be turning over from the other side
        yield from driver.move("reach mug", 0.9, {side: tool_at(above + np.r_[0, 0, HOVER], start)}, {side: 1.0})
        yield from driver.move("reach mug", 0.5, {side: tool_at(above, start)})
        yield from driver.move("grasp", 0.7, {side: tool_at(pads, start)})
        yield from driver.hold("grasp", style.settle_s)
        yield from driver.move("grasp", 0.4, grip={side: 0.0})
        yield from driver.hold("grasp", style.settle_s / 2)
        lifted = pads + np.r_[0, 0, LIFT]
        yield from driver.move("lift", 0.8, {side: tool_at(lifted, start)})
        if task.lowest_point(station, i) < 0.2 * LIFT or not task.touching_pads(station, i, (side,)):
            yield from driver.move("regrasp", 0.4, grip={side: 1.0})
            return
        yield from driver.move(label, 1.5, {side: tool_at(lifted, end)})
        yield from driver.move("place", 0.9, {side: tool_at(np.r_[lifted[:2], place_z], end)})
        yield from driver.move("release", 0.3, grip={side: 1.0})
        yield from driver.hold("release", style.settle_s + 0.2)
        back = tool_at(np.r_[lifted[:2], place_z], end).translation() - APPROACH * end.as_matrix()[:, 2]
        yield from driver.move("retreat", 0.6, {side: pose(back + np.r_[0, 0, 0.05], end)})

    for i in order:
        side = task.arm(i)
        for _ in range(TRIES):
            bottom, axis, handle = mug(i)
            if task.upright(station, i) and task.lowest_point(station, i) < 0.01:
                break
            if axis[2] < -0.7:  # upside down: tip it over towards its handle, so that the handle ends up on top
                forward = outward(handle, BASE[side], bottom)
                sense = 1 if handle @ forward > 0 else -1
                pads = np.r_[bottom[:2], GRIP_UPSIDE_DOWN]
                tilts = (BACK, FORWARD) if sense > 0 else (FORWARD, BACK)
                yield from quarter_turn(i, side, pads, forward, tilts, MUG_RADIUS + 0.004, "tip over")
            else:  # lying: grip it across its body and stand it on its bottom
                forward = outward(axis, BASE[side], bottom)
                sense = 1 if axis @ forward > 0 else -1
                tilts = (BACK, FORWARD) if sense > 0 else (FORWARD, BACK)
                grip = GRIP_LYING["back" if sense > 0 else "forward"]
                pads = bottom + grip * axis
                yield from quarter_turn(i, side, pads, forward, tilts, grip + 0.004, "flip")
        yield from driver.home("return home", 1.2, (side,))
    yield from driver.home("return home", 0.5)
