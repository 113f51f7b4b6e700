"""The spell demonstrator: each letter of the word is taken by the arm on its slot's side (the distractors are
left alone), gripped across two faces from above, turned square as it is carried, and set down in its slot; the
arms take turns in the word's order (a random order for a sloppy operator). Then the operator looks at the word
and puts right what is not: a letter missing from its slot, out of the row or turned."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from abc_core.sim.experts.base import Driver, Step
from abc_core.sim.experts.placing import pick_and_place
from abc_core.sim.station import SIDES, TABLE_TOP
from abc_core.sim.tasks.spell import ALIGNED_DEG, BLOCK, ROW_SPREAD, Spell

GRIP_Z = 0.010  # the tool point above the table: the pads then hold the block from 12 mm up to its top
OPENING = 0.7  # a 66 mm opening for the 30 mm blocks
FIXES = 4  # how many times the operator puts a letter right after placing them all


def misplaced(task: Spell, station) -> int | None:
    """The letter an operator would put right first: one not in its slot, else the one furthest out of the row
    or turned furthest from square, if the word is not yet aligned."""
    for k in range(len(task.word)):
        if not task.in_slot(station, k, k):
            return k
    if task.rubric(station).strict_success:
        return None
    rows = np.array([task.block(station, k)[0][0] for k in range(len(task.word))])
    off = np.abs(rows - np.median(rows)) / ROW_SPREAD
    turn = np.abs(np.degrees([task.yaw(station, k) for k in range(len(task.word))])) / ALIGNED_DEG
    return int(np.argmax(np.maximum(off, turn)))


def demonstrate(task: Spell, driver: Driver) -> Iterator[Step]:
    station, rng, style = driver.station, driver.rng, driver.style
    order = list(range(len(task.word)))
    if style.order == "random":
        rng.shuffle(order)
    # each letter once, in order; then whatever is out of place or out of line again, as a person checking the
    # word would
    for _ in range(len(order) + FIXES):
        k = order.pop(0) if order else misplaced(task, station)
        if k is None:
            break
        side = task.arm(k)
        slot = np.r_[task.slot_centre(k), TABLE_TOP + BLOCK / 2]
        centre, frame = task.block(station, k)
        # close across the faces the letter's left and right sides are on, then turn the letter square
        yield from pick_and_place(driver, side, f"block{k}", np.r_[centre[:2], TABLE_TOP + GRIP_Z],
                                  frame[:, 0] * [1, 1, 0], slot, yaw=-task.yaw(station, k), label="block",
                                  opening=OPENING)
        yield from driver.home("return home", 1.0, (side,))
    yield from driver.move("return home", 0.3, grip=dict.fromkeys(SIDES, 1.0))
