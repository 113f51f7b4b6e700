"""The pour_beads demonstrator: the arm on the cup's side grips the cup round its body from the side, the hand
leaning forward, lifts it, carries it beside the bowl and rolls the wrist, as far as the arm reaches, until the cup
lies tipped over the bowl with its rim above the bowl's middle (in steps, turning about the rim, so that nothing
spills on the way); it holds the cup there until the beads have run out, rolls it back upright, puts it down where
it stood and lets go. A grasp that did not lift the cup is tried again."""

from __future__ import annotations

from collections.abc import Iterator

import mink
import numpy as np

from abc_core import layout
from abc_core.sim.experts.base import BASE, Driver, Step, pose
from abc_core.sim.experts.mugs import hand, tool_at
from abc_core.sim.experts.placing import REACHED, STILL_S
from abc_core.sim.station import SIDES
from abc_core.sim.tasks.pour_beads import BOWL_HEIGHT, CUP_HEIGHT, PourBeads

GRIP_HEIGHT = 0.055  # the pads' centre above the cup's bottom
TILT = np.radians(25)  # the hand's downward tilt as it comes at the cup from the side
APPROACH, HOVER, LIFT = 0.07, 0.06, 0.12
POUR_ANGLES = np.radians(np.arange(120, 75, -5))  # how far the wrist may roll the cup to pour, the most first
RIM_OVER_BOWL = 0.05  # the rim's centre this far above the bowl's top while pouring
ROLL_STEPS = 6
POUR_WATCH_S = 4.0  # the longest the operator holds the cup over for the beads to run out
PUT_DOWN = 0.003  # the cup's bottom is let go of this far over the table
TRIES = 3


def rolled(rot: mink.SO3, angle: float) -> mink.SO3:
    """`rot` rolled by `angle` about its own approach axis."""
    return rot @ mink.SO3.from_rpy_radians(0.0, 0.0, angle)


def demonstrate(task: PourBeads, driver: Driver) -> Iterator[Step]:
    station, style = driver.station, driver.style
    side = task.arm
    for _ in range(TRIES):
        bottom, _ = task.cup(station)
        stood = bottom.copy()
        forward = np.r_[bottom[:2] - BASE[side], 0.0]
        forward /= np.linalg.norm(forward)
        rot = hand(forward, TILT)
        approach = rot.as_matrix()[:, 2]
        pads = driver.aim(bottom + [0, 0, GRIP_HEIGHT])
        behind = tool_at(pads, rot).translation() - APPROACH * approach
        yield from driver.move("reach cup", 1.2, {side: pose(behind + [0, 0, HOVER], rot)}, {side: 1.0})
        yield from driver.move("reach cup", 0.6, {side: pose(behind, rot)})
        # slowly in: pushed in quicker, the hand dipped to the table and dragged there, short of the cup
        yield from driver.move("grasp", 1.2, {side: tool_at(pads, rot)})
        yield from driver.hold("grasp", style.settle_s)
        yield from driver.move("grasp", 0.4, grip={side: 0.0})
        # the fingers take their time to close on the cup: lifted sooner, it is gripped off its axis and squeezes out
        # of the pads as it turns
        yield from driver.hold("grasp", max(STILL_S, style.settle_s / 2))
        yield from driver.move("lift", 0.8, {side: tool_at(pads + [0, 0, LIFT], rot)})
        if task.lowest_point(station) > LIFT / 2:
            break
        yield from driver.move("regrasp", 0.4, grip={side: 1.0})
        yield from driver.move("regrasp", 0.5, {side: pose(behind + [0, 0, HOVER], rot)})
    else:
        yield from driver.home("return home", 1.0)
        return
    # the rim's centre in the commanded hand's frame (the cup's weight bends the arm below its command), seen once
    # the hand is still
    yield from driver.hold("lift", STILL_S)
    bottom, axis = task.cup(station)
    tool = driver.tool(side)
    rim = tool.rotation().as_matrix().T @ (bottom + CUP_HEIGHT * axis - tool.translation())
    held = bottom - tool.translation()  # the cup's bottom from the commanded tool point, the hand turned `rot`
    over = driver.aim(task.bowl_centre(station) + [0, 0, BOWL_HEIGHT + RIM_OVER_BOWL])
    over[2] = task.bowl_centre(station)[2] + BOWL_HEIGHT + RIM_OVER_BOWL

    def holding_rim_at(point, angle) -> mink.SE3:
        turned = rolled(rot, angle)
        return pose(point - turned.as_matrix() @ rim, turned)

    # the wrist rolls the cup over, towards whichever side it rolls further within the arm's reach (the IK keeps to
    # the joints' limits)
    pour, sense = max(((angle, sense) for sense in (1, -1) for angle in POUR_ANGLES
                       if driver.reach_error(side, holding_rim_at(over, sense * angle)) < REACHED),
                      default=(POUR_ANGLES[-1], 1))
    # come in with the upright cup's bottom clear of the bowl's wall, then roll about the rim as it comes down
    above = [0, 0, CUP_HEIGHT]
    yield from driver.move("move cup over bowl", 1.5, {side: holding_rim_at(over + above, 0.0)})
    for k in range(1, ROLL_STEPS + 1):
        s = k / ROLL_STEPS
        yield from driver.move("pour", 0.35, {side: holding_rim_at(over + np.multiply(above, 1 - s), sense * pour * s)})
    for _ in range(round(POUR_WATCH_S * layout.FPS)):  # the operator watches the beads run out
        if task.in_cup(station) == 0:
            break
        yield from driver.hold("pour", 1 / layout.FPS)
    yield from driver.hold("pour", style.settle_s)
    for k in range(ROLL_STEPS - 1, -1, -1):
        s = k / ROLL_STEPS
        yield from driver.move("tilt back", 0.25, {side: holding_rim_at(over + np.multiply(above, 1 - s),
                                                                          sense * pour * s)})
    # put the cup down where it stood, its bottom just over the table
    down = stood + [0, 0, PUT_DOWN] - held
    yield from driver.move("put cup down", 1.4, {side: pose(down + [0, 0, 0.03], rot)})
    yield from driver.move("put cup down", 0.6, {side: pose(down, rot)})
    yield from driver.hold("put cup down", STILL_S)
    yield from driver.move("release", 0.3, grip={side: 1.0})
    yield from driver.hold("release", style.settle_s)
    back = down - APPROACH * rot.as_matrix()[:, 2]
    yield from driver.move("retreat", 0.6, {side: pose(back, rot)})
    yield from driver.move("retreat", 0.5, {side: pose(back + [0, 0, HOVER], rot)})
    yield from driver.home("return home", 1.2)
    yield from driver.move("return home", 0.3, grip=dict.fromkeys(SIDES, 1.0))
