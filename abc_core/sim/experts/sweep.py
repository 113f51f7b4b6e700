"""The sweep demonstrator: each arm sweeps the scraps on its half of the table, one stroke per scrap: the closed
hand, pointing down with the broad face of its pads forward, comes down just behind the scrap and pushes it
straight into the marked area, then lifts clear. The operator looks again and sweeps whatever missed the area
(a scrap knocked aside, or one pushed past another)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from abc_core.sim.experts.base import BASE, Driver, Step, pose
from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP
from abc_core.sim.tasks.sweep import AREA_CENTRE, AREA_HALF, SCRAP_HALF, Sweep

SWEEP_Z = -0.004  # the tool point (the fingertips, which do not touch) aimed below the table top: the pads
# (from 2 mm above the tool point) press on the table, as a hand sweeping presses down, and a tremor cannot lift them
# over a scrap
BEHIND = 0.04  # the stroke starts this far behind the scrap's centre
FACE = 0.008  # from the tool point to the pads' front face, along the stroke
HOVER = 0.06
INSIDE_Y = AREA_HALF[1] - 0.04  # a stroke ends at most this far from the area's centre line
FIXES = 4  # strokes the operator adds for scraps that missed


def side_of(y: float) -> str:
    return SIDES[0] if y > CENTRE_Y else SIDES[1]


def stroke(driver: Driver, side: str, start: np.ndarray, end: np.ndarray) -> Iterator[Step]:
    """One sweep from `start` to `end` (tool points on the table), the pads' broad face leading."""
    # closing along the stroke, so that the two pads side by side present their 24 mm width
    direction = (end - start) / np.linalg.norm(end - start)
    rot = driver.grasp_rotation(side, start, np.cross([0, 0, 1.0], direction), BASE[side])
    start, end = driver.aim(start), driver.aim(end)
    start[2] = end[2] = TABLE_TOP + SWEEP_Z
    yield from driver.move("reach scrap", 1.1, {side: pose(start + [0, 0, HOVER], rot)}, {side: 0.0})
    yield from driver.move("lower", 0.6, {side: pose(start, rot)})
    yield from driver.move("sweep", 1.0 + 6.0 * np.linalg.norm(end - start), {side: pose(end, rot)})
    yield from driver.move("retreat", 0.5, {side: pose(end + [0, 0, HOVER], rot)})


def demonstrate(task: Sweep, driver: Driver) -> Iterator[Step]:
    station, rng, style = driver.station, driver.rng, driver.style
    order = list(range(task.scraps))
    if style.order == "random":
        rng.shuffle(order)
    else:  # nearest the robot first: a stroke then never pushes one scrap over another still waiting
        order.sort(key=lambda i: task.scrap(station, i)[0])
    fixes = 0
    while order or fixes < FIXES:
        if not order:
            order = [i for i in range(task.scraps) if not task.in_area(station, i)]
            fixes += 1
            if not order:
                break
        i = order.pop(0)
        if task.in_area(station, i):
            continue
        x, y, _ = task.scrap(station, i)
        side = side_of(y)
        target_y = CENTRE_Y + np.clip(y - CENTRE_Y, -INSIDE_Y, INSIDE_Y)
        start = np.r_[x - BEHIND, y, 0.0]
        end = np.r_[AREA_CENTRE[0] - SCRAP_HALF[0] - FACE, target_y, 0.0]
        if end[0] - start[0] < 0.02:  # already past the area's near edge: sweep it back from beyond
            start, end = np.r_[x + BEHIND, y, 0.0], np.r_[AREA_CENTRE[0] + SCRAP_HALF[0] + FACE, target_y, 0.0]
        yield from stroke(driver, side, start, end)
        yield from driver.home("return home", 0.8, (side,))
    yield from driver.home("return home", 0.5)
    yield from driver.move("return home", 0.3, grip=dict.fromkeys(SIDES, 1.0))
