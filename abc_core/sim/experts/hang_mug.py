"""The hang_mug demonstrator: the arm on the mug's side grips it round its body from behind, the hand leaning forward
and the handle turned away from the palm, and lifts it; it carries it to the tip of its peg on the rack, the hand
turned so that the handle's loop faces along the peg, threads the loop onto the peg, lowers the mug until the
handle's upper strut rests on it, lets go and backs off. A mug dropped on the table standing up is tried again."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from abc_core import layout
from abc_core.sim.experts.base import BASE, Driver, Step, pose
from abc_core.sim.experts.mugs import APPROACH, FORWARD, HOVER, hand, outward, tool_at
from abc_core.sim.experts.placing import STILL_S, turned
from abc_core.sim.station import TABLE_TOP
from abc_core.sim.tasks.hang_mug import HANG_S, PEG_LENGTH, HangMug, peg_direction, peg_root
from abc_core.sim.tasks.mugs import HANDLE_SPAN, HANDLE_THICK, MUG_HEIGHT

GRIP_Z = 0.045  # the pads' centre above the mug's bottom: the middle of its body
LIFT = 0.1
OUTSIDE = 0.04  # the loop is brought this far beyond the peg's tip before it is threaded on
ONTO = 0.085  # how far along the peg from its root the loop ends up
# the loop is lowered onto the peg until its upper strut is this far above it, then let go
REST_GAP = 0.002
TRIES = 3
WATCH_S = HANG_S + 3.0  # the longest the operator watches a hung mug before looking again


def demonstrate(task: HangMug, driver: Driver) -> Iterator[Step]:
    station, rng, style = driver.station, driver.rng, driver.style
    order = list(range(task.mugs))
    if style.order == "random":
        rng.shuffle(order)
    low, high = (f * MUG_HEIGHT for f in HANDLE_SPAN)
    drop = (high - low) / 2 - HANDLE_THICK - REST_GAP  # from the loop's middle on the peg to the strut on it
    for i in order:
        side = task.arm(i)
        for _ in range(TRIES):
            origin, rot = task.mug(station, i)
            if task.hanging(station, i) or rot[2, 2] < 0.9:  # hung, or fallen over (left)
                break
            forward = outward(rot[:, 0], BASE[side], origin)  # from behind the mug, towards its handle
            if rot[:, 0] @ forward < 0:
                forward = -forward
            grip = hand(forward, FORWARD)
            approach = grip.as_matrix()[:, 2]
            pads = driver.aim(origin + [0, 0, GRIP_Z])
            above = pads - APPROACH * approach
            yield from driver.move("reach mug", 1.0, {side: tool_at(above + [0, 0, HOVER], grip)}, {side: 1.0})
            yield from driver.move("reach mug", 0.5, {side: tool_at(above, grip)})
            yield from driver.move("grasp", 0.7, {side: tool_at(pads, grip)})
            yield from driver.hold("grasp", style.settle_s)
            yield from driver.move("grasp", 0.4, grip={side: 0.0})
            yield from driver.hold("grasp", style.settle_s / 2)
            yield from driver.move("lift", 0.8, {side: tool_at(pads + [0, 0, LIFT], grip)})
            yield from driver.hold("lift", STILL_S)
            if task.mug(station, i)[0][2] < TABLE_TOP + LIFT / 2:
                yield from driver.move("regrasp", 0.4, grip={side: 1.0})
                yield from driver.move("regrasp", 0.5, {side: tool_at(pads + [0, 0, LIFT], grip)})
                continue
            # where the loop sits from where the hand is told to be (the mug's weight bends the arm down by a few
            # cm), seen once the hand is still; then the hand turns about the vertical until the handle points away
            # from the robot, across the pegs (which point along y): the loop then faces along its peg
            loop = task.loop_centre(station, i) - driver.tool(side).translation()
            handle = task.mug(station, i)[1][:, 0]
            turn = -float(np.arctan2(handle[1], handle[0]))
            carry = turned(driver.tool(side).rotation(), turn)
            offset = turned(loop, turn) - driver.aim(np.zeros(3))  # the operator's aim is off by the same all along
            direction = peg_direction(side)
            entry = peg_root(side) + (PEG_LENGTH + OUTSIDE) * direction - offset
            on = peg_root(side) + ONTO * direction - offset
            yield from driver.move("move mug to rack", 1.5, {side: pose(entry + [0, 0, 0.04], carry)})
            yield from driver.move("move mug to rack", 0.6, {side: pose(entry, carry)})
            yield from driver.hold("move mug to rack", STILL_S)
            # the operator looks: the loop in line with the peg, or the hand moved by what is off
            off = peg_root(side) + (PEG_LENGTH + OUTSIDE) * direction - task.loop_centre(station, i)
            entry, on = entry + off, on + off
            yield from driver.move("move mug to rack", 0.4, {side: pose(entry, carry)})
            yield from driver.hold("move mug to rack", STILL_S)
            yield from driver.move("thread handle", 1.4, {side: pose(on, carry)})
            yield from driver.move("hang", 0.6, {side: pose(on - [0, 0, drop], carry)})
            yield from driver.hold("hang", style.settle_s)
            yield from driver.move("release", 0.3, grip={side: 1.0})
            yield from driver.hold("release", style.settle_s)
            back = on - [0, 0, drop] - 0.07 * carry.as_matrix()[:, 2]
            yield from driver.move("retreat", 0.7, {side: pose(back + [0, 0, 0.03], carry)})
            yield from driver.home("return home", 1.0, (side,))
            for _ in range(round(WATCH_S * layout.FPS)):  # the operator watches the mug stop swinging
                if task.rubric(station).items[f"mug{i} hanging"]:
                    break
                yield from driver.hold("return home", 1 / layout.FPS)
    yield from driver.home("return home", 0.5)
