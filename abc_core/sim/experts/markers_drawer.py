"""The markers_drawer demonstrator: the left arm takes the drawer's handle from the front (the hand level, the pads
closing on the bar from above and below) and pulls the drawer out; each marker is then picked up from above by the
arm on its side, turned to lie across the drawer and set down in the drawer's open part, on that arm's half; the
operator looks and picks up again a marker that missed; last, the left arm takes the handle again and pushes the
drawer shut."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from abc_core.sim.experts.base import BASE, Driver, Step, across, pose
from abc_core.sim.experts.placing import HOVER, LIFT, REACHED, pick, place, turned
from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP
from abc_core.sim.tasks.markers_drawer import CLOSED, DRAWER_HALF, MARKER_HALF, PANEL, MarkersDrawer

OPENER = SIDES[0]  # the arm that works the drawer
PULL = 0.15  # how far the hand pulls the drawer out (its travel is 16 cm)
PAST_SHUT = 0.012  # the hand pushes this far past shut (the arm lags its command by up to 1 cm)
TRIES = 3  # pulls or pushes, when the hand slipped on the handle
HANDLE_OPENING = 0.4  # 38 mm between the pads for the 14 mm bar: the lower finger clears the table
PAST_BAR = 0.02  # the tool point goes this far past the bar's middle: the pads' middle on the bar
BACK = 0.07  # the hand comes at the handle, and backs off from it, from this far in front
GRASP_Z = 0.004  # the tool point above the table when closing on a lying marker
SLOT_Y = 0.08  # each arm's markers lie this far from the drawer's middle, on its side
SLOT_X = (0.03, 0.07)  # the rows of markers, this far behind the inside of the drawer's front
CARRY = HOVER + LIFT / 2  # a marker goes over its place this high (as `place` carries it), lifted there first
FIXES = 2  # how many times the operator picks up a marker that missed


def handle_rotation():
    """The hand level, pointing at the chest, the fingers above and below the bar."""
    return across(np.r_[0.0, 1.0, 0.0], np.r_[1.0, 0.0, 0.0])


def work_handle(driver: Driver, task: MarkersDrawer, travel: float, label: str) -> Iterator[Step]:
    """Grip the drawer's handle, move it by `travel` (negative: out of the chest) along x, let go and back off."""
    station, style = driver.station, driver.style
    rot = handle_rotation()
    grip = driver.aim(task.handle(station) + [PAST_BAR, 0, 0])
    yield from driver.move("reach handle", 1.3, {OPENER: pose(grip - [BACK, 0, 0], rot)}, {OPENER: HANDLE_OPENING})
    yield from driver.move("grasp handle", 0.7, {OPENER: pose(grip, rot)})
    yield from driver.hold("grasp handle", style.settle_s)
    yield from driver.move("grasp handle", 0.4, grip={OPENER: 0.0})
    yield from driver.hold("grasp handle", style.settle_s / 2)
    moved = grip + [travel, 0, 0]
    yield from driver.move(label, 1.0 + 8 * abs(travel), {OPENER: pose(moved, rot)})
    yield from driver.move("release handle", 0.3, grip={OPENER: HANDLE_OPENING})
    yield from driver.hold("release handle", style.settle_s / 2)
    yield from driver.move("retreat", 0.6, {OPENER: pose(moved - [BACK, 0, 0], rot)})
    yield from driver.home("return home", 1.0, (OPENER,))


def slot(task: MarkersDrawer, station, i: int, side: str) -> np.ndarray:
    """Where marker i is set down (its centre): on `side`'s half of the drawer, in the row after those before."""
    row = sum(task.arm(k) == side for k in range(i)) % len(SLOT_X)
    floor = station.data.body(f"{task.drawer}_drawer").xpos  # the middle of the inside of its floor
    front = floor[0] - DRAWER_HALF[0] + PANEL
    return np.r_[front + SLOT_X[row], CENTRE_Y + (SLOT_Y if side == SIDES[0] else -SLOT_Y), floor[2] + MARKER_HALF]


def across_drawer_yaw(axis: np.ndarray) -> float:
    """The turn about the vertical (at most a quarter turn either way) that lays `axis` across the drawer (along y)."""
    yaw = np.pi / 2 - np.arctan2(axis[1], axis[0])
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)


def carry_hand(driver: Driver, side: str, rot, place_at: np.ndarray, yaw: float):
    """The hands for carrying a marker gripped with the hand turned `rot` (near straight down, as on the table) and
    setting it down turned by `yaw` at `place_at`: raised over where it was picked up, then over its place and at it.
    Straight down is out of reach over the higher drawers, so the hand tips forward along the reach to the place, as
    little as reaches there, the marker rolling about its length in the pads. Returns (raised, over the place)."""
    radial = np.r_[place_at[:2] - BASE[side], 0.0]
    radial /= np.linalg.norm(radial)
    grasped = rot.as_matrix()
    closing = turned(grasped[:, 1], yaw)  # the fingers' closing axis, kept on the same side
    length = np.cross(closing, turned(grasped[:, 2], yaw))  # along the marker at the place
    best = (np.inf, None)
    for pitch in np.radians([88, 80, 75, 70, 60]):
        approach = np.cos(pitch) * radial + np.r_[0, 0, -np.sin(pitch)]
        at_place = across(length, approach)
        if at_place.as_matrix()[:, 1] @ closing < 0:
            at_place = across(-length, approach)
        raised = turned(at_place, -yaw)
        start = np.r_[driver.tool(side).translation()[:2], place_at[2] + CARRY]
        error = max(driver.reach_error(side, pose(p, r)) for p, r in
                    ((start, raised), (place_at + [0, 0, CARRY], at_place), (place_at, at_place)))
        if error < REACHED:
            return raised, at_place
        best = min(best, (error, (raised, at_place)), key=lambda e: e[0])
    return best[1]


def demonstrate(task: MarkersDrawer, driver: Driver) -> Iterator[Step]:
    station, rng, style = driver.station, driver.rng, driver.style
    for _ in range(TRIES):  # the hand slipped off the handle: pull again for what is missing
        if task.opening(station) >= PULL - 0.03:
            break
        yield from work_handle(driver, task, task.opening(station) - PULL, "pull drawer open")
    order = list(range(task.markers))
    if style.order == "random":
        rng.shuffle(order)
    for _ in range(task.markers + FIXES):
        if not order:  # a marker that missed, lying on the table within reach
            order = [i for i in range(task.markers) if not task.in_drawer(station, i)
                     and task.marker(station, i)[0][2] < TABLE_TOP + 2 * MARKER_HALF][:1]
            if not order:
                break
        i = order.pop(0)
        centre, axis = task.marker(station, i)
        side = SIDES[0] if centre[1] > CENTRE_Y else SIDES[1]
        axis = axis * [1, 1, 0] / np.linalg.norm(axis[:2])
        grasp = np.r_[centre[:2], TABLE_TOP + GRASP_Z]
        place_at, yaw = slot(task, station, i, side), across_drawer_yaw(axis)
        rot = driver.grasp_rotation(side, grasp, axis, BASE[side])
        if (yield from pick(driver, side, f"marker{i}", grasp, rot, label="marker", opening=0.7)):
            # straight up first: carried on a slant, the marker would catch the drawn-out drawer's front
            raised, at_place = carry_hand(driver, side, rot, place_at, yaw)
            up = np.r_[driver.tool(side).translation()[:2], place_at[2] + CARRY]
            yield from driver.move("lift", 0.8, {side: pose(up, raised)})
            yield from place(driver, side, f"marker{i}", place_at, raised, at_place, label="marker")
        yield from driver.home("return home", 1.0, (side,))
    for _ in range(TRIES):
        if task.opening(station) <= CLOSED / 2:
            break
        yield from work_handle(driver, task, task.opening(station) + PAST_SHUT, "push drawer shut")
    yield from driver.home("return home", 0.5)
    yield from driver.move("return home", 0.3, grip=dict.fromkeys(SIDES, 1.0))

