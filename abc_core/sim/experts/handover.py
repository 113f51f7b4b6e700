"""The handover demonstrator: the arm on the baton's side picks it up by its near end from above, lifts it to the
middle of the table and turns it (as far as the wrist reaches) to point across at the other arm; the other arm
grips the far end from above (the hands 20 cm apart: nearer, the wrist cameras collide), the first lets go and
backs off, and the second carries the baton over the zone, sets it down and lets go. A baton dropped on
the way is picked up again by the first arm."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from abc_core.sim.experts.base import BASE, Driver, Step, pose
from abc_core.sim.experts.placing import APPROACH, REACHED, STILL_S, pick, place, turned
from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP
from abc_core.sim.tasks.handover import RADIUS, Handover

GRIP_FROM_CENTRE = 0.10  # each hand grips this far from the baton's centre, towards its own end
GRASP_Z = 0.006  # tool point above the table when closing on the lying baton
DEPTH = 0.02  # the second hand's tool point goes this far past the baton's axis: the pads' middle on it
HANDOVER = np.r_[0.36, CENTRE_Y, 0.16]  # where the first arm holds the baton's centre for the second
TRIES = 3


def towards(side: str) -> np.ndarray:
    """The horizontal direction across the table towards `side`'s base."""
    return np.r_[0, 1.0 if side == SIDES[0] else -1.0, 0]


def demonstrate(task: Handover, driver: Driver) -> Iterator[Step]:
    station, style = driver.station, driver.style
    first, second = task.first, task.second
    for _ in range(TRIES):
        if task.in_zone(station):
            break
        centre, axis = task.baton(station)
        axis = axis * [1, 1, 0] / np.linalg.norm(axis[:2])
        end = axis if axis @ towards(first) > 0 else -axis  # along the baton towards the first arm
        grip = np.r_[(centre + GRIP_FROM_CENTRE * end)[:2], TABLE_TOP + GRASP_Z]
        rot = driver.grasp_rotation(first, grip, axis, BASE[first])
        if not (yield from pick(driver, first, "baton", grip, rot, label="baton")):
            continue
        # to the middle of the table, turned (as far as the wrist reaches) to point the free end at the second arm,
        # so that the hands come at it from either side
        yield from driver.hold("lift", STILL_S)
        centre, axis = task.baton(station)
        held = centre - station.site_pose(f"tcp_{first}")[0]
        free = -axis if axis @ towards(first) > 0 else axis
        yaw = np.arctan2(towards(second)[1], 0.0) - np.arctan2(free[1], free[0])
        yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
        for share in (1.0, 0.5, 0.0):
            lifted = turned(rot, share * yaw)
            goal = pose(HANDOVER - turned(held, share * yaw), lifted)
            if driver.reach_error(first, goal) < REACHED:
                break
        yield from driver.move("move to handover", 1.6, {first: goal})
        yield from driver.hold("move to handover", STILL_S)
        # the second arm comes down onto the free end
        centre, axis = task.baton(station)
        far = centre + GRIP_FROM_CENTRE * (axis if axis @ towards(second) > 0 else -axis)
        take = driver.grasp_rotation(second, far, axis * [1, 1, 0], BASE[second])
        approach = take.as_matrix()[:, 2]
        aim = driver.aim(far) + DEPTH * approach
        yield from driver.move("reach for handover", 1.3, {second: pose(aim - APPROACH * approach, take)},
                               {second: 1.0})
        yield from driver.move("reach for handover", 0.7, {second: pose(aim, take)})
        yield from driver.hold("reach for handover", style.settle_s)
        yield from driver.move("take over", 0.4, grip={second: 0.0})
        yield from driver.hold("take over", style.settle_s / 2)
        yield from driver.move("hand over", 0.4, grip={first: 1.0})
        back = driver.tool(first).translation() - APPROACH * lifted.as_matrix()[:, 2]
        yield from driver.move("hand over", 0.6, {first: pose(back + [0, 0, 0.04], lifted)})
        yield from driver.home("return home", 1.0, (first,))
        if not task.held_by(station, second):
            continue  # dropped: the first arm picks it up again
        zone = np.r_[task.zone_centre(station), TABLE_TOP + RADIUS]
        yield from place(driver, second, "baton", zone, take, label="baton")
        yield from driver.home("return home", 1.0, (second,))
    yield from driver.home("return home", 0.5)
    yield from driver.move("return home", 0.3, grip=dict.fromkeys(SIDES, 1.0))
