"""The bottles demonstrator: each arm takes the bottles on its side of the bin, picks them from above across
their axis, lifts them over the bin and lets go; a missed grasp or a bottle that bounced out is tried again.

Taking over from a policy (DAgger), it first carries on to the bin a bottle the policy holds up: reaching for it
afresh would open the hand and drop it. (Rising clear first from a hand the policy left down beside a bottle was
tried too, 15 placements: the bottle slid more before the expert's grasp, up to 1.2 cm against 0.8, so the reach
goes straight from where the hand is.)"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from abc_core.sim.experts.base import BASE, GRIP, Driver, Step, pose
from abc_core.sim.station import CENTRE_Y, SIDES
from abc_core.sim.tasks.base import touching_pads
from abc_core.sim.tasks.bottles import BIN_CENTRE, BIN_HEIGHT, BOTTLE_RADIUS, Bottles

GRASP_Z = 0.006  # tool point above the table when closing on a lying bottle (the pads reach 8-52 mm above it)
CARRY_Z = BIN_HEIGHT + 0.16
TRIES = 3
APPROACH = 0.09  # the last stretch before a grasp is straight along the tool's axis
LIFTED = 2 * BOTTLE_RADIUS + 0.03  # a bottle this high off the table (m) has been picked up


def side_of(y: float) -> str:
    return "left" if y > CENTRE_Y else "right"


def into_bin(driver: Driver, side: str, rot) -> Iterator[Step]:
    """Carry what `side` holds over the bin, let go and back off."""
    drop = driver.aim([BIN_CENTRE[0], BIN_CENTRE[1] + (0.05 if side == "left" else -0.05), CARRY_Z])
    yield from driver.move("move over bin", 1.2, {side: pose(drop, rot)})
    yield from driver.move("release", 0.3, grip={side: 1.0})
    yield from driver.hold("release", driver.style.settle_s + 0.3)
    yield from driver.move("retreat", 0.6, {side: pose([0.3, BASE[side][1], 0.25], rot)})


def finish_picks(task: Bottles, driver: Driver) -> Iterator[Step]:
    """Carry on to the bin each bottle that a closed hand holds up off the table."""
    station = driver.station
    for side in SIDES:
        held = [i for i in range(task.bottles) if not task.in_bin(station, i)
                and station.data.body(f"bottle{i}").xpos[2] > LIFTED and touching_pads(station, f"bottle{i}", (side,))]
        if held and driver.command[GRIP[side]] < 0.5:
            tool = driver.tool(side)
            # the driver starts from the hand's measured opening, which barely squeezes: close it again
            yield from driver.move("lift", 0.5, {side: pose([*tool.translation()[:2], 0.18], tool.rotation())},
                                   {side: 0.0})
            yield from into_bin(driver, side, tool.rotation())


def demonstrate(task: Bottles, driver: Driver) -> Iterator[Step]:
    station, rng, style = driver.station, driver.rng, driver.style
    tries = dict.fromkeys(range(task.bottles), 0)

    def bottle(i):
        body = station.data.body(f"bottle{i}")
        return body.xpos.copy(), body.xmat.reshape(3, 3)[:, 2].copy()

    def pending():
        return [i for i in tries if tries[i] < TRIES and not task.in_bin(station, i)]

    yield from finish_picks(task, driver)
    while todo := pending():
        if style.order == "random":
            i = int(rng.choice(todo))
        else:  # nearest to either tool point
            tools = {side: driver.tool(side).translation() for side in SIDES}
            i = min(todo, key=lambda j: np.linalg.norm(bottle(j)[0][:2] - tools[side_of(bottle(j)[0][1])][:2]))
        tries[i] += 1
        position, axis = bottle(i)
        side = side_of(position[1])
        aim = driver.aim([*position[:2], GRASP_Z])
        rot = driver.grasp_rotation(side, aim, axis, BASE[side])
        approach = rot.as_matrix()[:, 2]
        if rng.random() < style.regrasp_p:  # a fumble: close beside the bottle, notice, open and go again
            off = aim + rot.as_matrix()[:, 1] * rng.choice([-1, 1]) * 0.035
            yield from driver.move("reach bottle", 1.2, {side: pose(off - APPROACH * approach, rot)}, {side: 1.0})
            yield from driver.move("grasp", 0.7, {side: pose(off, rot)})
            yield from driver.move("grasp", 0.4, grip={side: 0.0})
            yield from driver.move("regrasp", 0.5, {side: pose(off - APPROACH * approach, rot)}, {side: 1.0})
        yield from driver.move("reach bottle", 1.2, {side: pose(aim - APPROACH * approach, rot)}, {side: 1.0})
        yield from driver.move("grasp", 0.7, {side: pose(aim, rot)})
        yield from driver.hold("grasp", style.settle_s)
        yield from driver.move("grasp", 0.4, grip={side: 0.0})
        yield from driver.hold("grasp", style.settle_s / 2)
        yield from driver.move("lift", 0.8, {side: pose([*aim[:2], 0.18], rot)})
        if bottle(i)[0][2] < LIFTED:  # it stayed on the table: open and try again
            yield from driver.move("regrasp", 0.4, grip={side: 1.0})
            continue
        yield from into_bin(driver, side, rot)
    yield from driver.home("return home", 1.2)
