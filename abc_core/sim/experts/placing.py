"""Picking an object from above and setting it down at a place, as the chess, spell and handover demonstrators do:
reach over the object, come down along the tool's axis, close, lift straight up; then, having seen where the object
sits between the pads, carry it over its place (turned about the vertical if asked), lower it until it nearly
touches, let go and back off upwards."""

from __future__ import annotations

from collections.abc import Iterator

import mink
import numpy as np

from abc_core.sim.experts.base import BASE, Driver, Step, pose
from abc_core.sim.tasks.base import touching_pads

APPROACH = 0.07  # the last stretch before a grasp is straight along the tool's axis
LIFT = 0.09  # how high the object is lifted before it is carried
HOVER = 0.05  # the object's height over its place before the last, slow descent
DROP = 0.003  # the object is let go of this far above where it rests
FUMBLE_SHORT = 0.06  # a fumbled grasp closes this far short of the object, in the air
STILL_S = 0.3  # how long the arm takes to stop after a move (its servos lag the command by up to 1 cm)
REACHED = 0.003  # a pose the IK gets the tool point within this distance (m) of is within reach
RELEASE_GRIP = 0.55  # the opening when letting go (52 mm): clear of the object, not reaching far round it


def turned(rotation, yaw: float):
    """A rotation (mink.SO3) or a direction (3-vector) turned by `yaw` about the world's vertical."""
    turn = mink.SO3.from_rpy_radians(0.0, 0.0, yaw)
    return turn @ rotation if isinstance(rotation, mink.SO3) else turn.as_matrix() @ rotation


def pick_and_place(driver: Driver, side: str, body: str, grasp_at: np.ndarray, across: np.ndarray,
                   place_at: np.ndarray, yaw: float = 0.0, label: str = "object", opening: float = 1.0
                   ) -> Iterator[Step]:
    """Grasp `body` with the tool point at `grasp_at`, closing across the horizontal `across`; put the body's
    origin at `place_at` (world), turned by `yaw` about the vertical. The hand opens to `opening` (1 = fully, 94 mm
    between the pads) to come down round the object, no wider than it must among its neighbours. A grasp that did
    not lift the object lets go of it where it is and ends there."""
    origin = driver.station.data.body(body).xpos.copy()
    # the hand's turn is chosen for the place, where precision counts, and kept for the grasp if it reaches there
    # too (the tool point over the place is where it was over the object, give or take the grip)
    carry_rot = driver.grasp_rotation(side, place_at + (grasp_at - origin), turned(across, yaw), BASE[side])
    rot = turned(carry_rot, -yaw)
    if driver.reach_error(side, pose(grasp_at, rot)) > REACHED:
        rot = driver.grasp_rotation(side, grasp_at, across, BASE[side])
    if (yield from pick(driver, side, body, grasp_at, rot, label, opening)):
        yield from place(driver, side, body, place_at, rot, turned(rot, yaw), label)


def pick(driver: Driver, side: str, body: str, grasp_at: np.ndarray, rot: mink.SO3, label: str = "object",
         opening: float = 1.0) -> Iterator[Step]:
    """Come down along the tool's axis (turned `rot`) onto `grasp_at` (aimed at, with the operator's error), close
    and lift straight up; returns whether `body` came up in the pads (if not, it is let go of where it is)."""
    station, rng, style = driver.station, driver.rng, driver.style
    aim = driver.aim(grasp_at)
    approach = rot.as_matrix()[:, 2]
    if rng.random() < style.regrasp_p:  # a fumble: misjudge the depth, close above the object, open, go again
        off = aim - FUMBLE_SHORT * approach
        yield from driver.move(f"reach {label}", 1.1, {side: pose(off - APPROACH * approach, rot)},
                               {side: opening})
        yield from driver.move("grasp", 0.6, {side: pose(off, rot)})
        yield from driver.move("grasp", 0.4, grip={side: 0.0})
        yield from driver.move("regrasp", 0.5, {side: pose(off - APPROACH * approach, rot)}, {side: opening})
    yield from driver.move(f"reach {label}", 1.1, {side: pose(aim - APPROACH * approach, rot)}, {side: opening})
    yield from driver.move("grasp", 0.6, {side: pose(aim, rot)})
    yield from driver.hold("grasp", style.settle_s)
    yield from driver.move("grasp", 0.4, grip={side: 0.0})
    yield from driver.hold("grasp", style.settle_s / 2)
    start_z = station.data.body(body).xpos[2]
    yield from driver.move("lift", 0.7, {side: pose(aim + [0, 0, LIFT], rot)})
    if station.data.body(body).xpos[2] > start_z + LIFT / 2 and touching_pads(station, body, (side,)):
        return True
    yield from driver.move("regrasp", 0.4, grip={side: opening})
    yield from driver.move("regrasp", 0.4, {side: pose(aim + [0, 0, LIFT], rot)})
    return False


def place(driver: Driver, side: str, body: str, place_at: np.ndarray, rot: mink.SO3, carry: mink.SO3 | None = None,
          label: str = "object") -> Iterator[Step]:
    """Carry `body`, held in `side`'s pads with the hand turned `rot`, until its origin is at `place_at`, the hand
    turned to `carry` (by default `rot`) on the way; let go and back off straight up."""
    station, style = driver.station, driver.style
    carry = carry or rot
    # where the object hangs from the tool point, seen once the hand is still; turning the hand turns it too
    yield from driver.hold("lift", STILL_S)
    held = station.data.body(body).xpos - station.site_pose(f"tcp_{side}")[0]
    offset = carry.as_matrix() @ rot.as_matrix().T @ held
    target = driver.aim(place_at) - offset
    target[2] = place_at[2] - offset[2]  # heights from the place itself: aim noise only across the table
    yield from driver.move(f"move {label} over place", 1.3, {side: pose(target + [0, 0, HOVER + LIFT / 2], carry)})
    yield from driver.move("place", 0.8, {side: pose(target + [0, 0, HOVER], carry)})
    yield from driver.move("place", 0.8, {side: pose(target + [0, 0, DROP], carry)})
    yield from driver.hold("place", max(STILL_S, style.settle_s / 2))
    yield from driver.move("release", 0.3, grip={side: RELEASE_GRIP})
    yield from driver.hold("release", style.settle_s)
    yield from driver.move("retreat", 0.6, {side: pose(target + [0, 0, HOVER], carry)})  # straight up
