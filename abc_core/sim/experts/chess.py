"""The chess demonstrator: each piece is taken by the arm on its side, gripped round its stem from above, lifted,
carried over its home square and set down upright; both arms take turns. Then the operator looks at the board and
puts right a piece standing off its square (a missed grasp leaves it where it was, to be tried again)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from abc_core.sim.experts.base import Driver, Step
from abc_core.sim.experts.placing import pick_and_place
from abc_core.sim.station import SIDES
from abc_core.sim.tasks.chess import BOARD_TOP, UPRIGHT_DEG, Chess, square_centre

GRIP_Z = 0.016  # the tool point above the piece's base: the pads then hold the stem from 18 mm up to its top
OPENING = 0.8  # a 75 mm opening for the 22 mm pieces
FIXES = 4  # how many times the operator puts a piece right after placing them all


def misplaced(task: Chess, station) -> int | None:
    """A piece standing off its home square (one that fell over is left: it cannot be gripped from above)."""
    for i in range(task.pieces):
        upright = task.piece(station, i)[1][2] >= np.cos(np.radians(UPRIGHT_DEG))
        if upright and not task.on_home_square(station, i):
            return i
    return None


def demonstrate(task: Chess, driver: Driver) -> Iterator[Step]:
    station, rng, style = driver.station, driver.rng, driver.style
    order = list(range(task.pieces))
    if style.order == "random":
        rng.shuffle(order)
    for _ in range(task.pieces + FIXES):
        i = order.pop(0) if order else misplaced(task, station)
        if i is None:
            break
        side = task.arm(i)
        base, _ = task.piece(station, i)
        # closing along the files (x), so that the opening hand stays clear of the pieces beside it on the rank
        yield from pick_and_place(driver, side, f"piece{i}", base + [0, 0, GRIP_Z], np.r_[0.0, 1.0, 0.0],
                                  np.r_[square_centre(task.files[i]), BOARD_TOP], label="piece", opening=OPENING)
        yield from driver.home("return home", 1.0, (side,))
    yield from driver.move("return home", 0.3, grip=dict.fromkeys(SIDES, 1.0))
