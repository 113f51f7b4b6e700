"""spell: spell the word with the letter blocks. Letter blocks (the word's letters and two distractors) lie about
the table; a mat in front of the robot has one slot per letter, read from left to right as the robot sees it. +1 per
letter block let go of in its slot, +1 the word complete and aligned (every letter upright and square to the mat);
180 s. Variant `word=` (2 to 5 letters a-z, default abc)."""

from __future__ import annotations

import string
from functools import cache

import cv2
import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, at_rest, set_free_pose, spaced_spot, touching_pads

BLOCK = 0.03  #: side of a letter block (m)
SLOT = 0.05  #: distance between slot centres along the mat
MAT_X = 0.40  #: the slots' centre line
DISTRACTORS = 2
GLYPH = (7, 9)  # the letter's pixel grid (columns, rows) on a block's top face
# blocks start on either side of the mat, within their arm's reach, at most this far turned from square
SPAWN_X = (0.25, 0.48)
SPAWN_Y = (0.16, 0.34)  # distance from the table's centre line
SPAWN_YAW = np.radians(40)
SPACING = 0.075  # blocks start far enough apart for a hand to come down between them
ALIGNED_DEG = 12.0  # the largest turn from square of a block in an aligned word
ROW_SPREAD = 0.4 * BLOCK  # an aligned word's blocks are in a row: their centres this close across the mat
UPRIGHT_DEG, RESTING = 10.0, 0.004
COLOURS = ([0.95, 0.75, 0.3, 1], [0.5, 0.75, 0.95, 1], [0.6, 0.85, 0.5, 1], [0.95, 0.6, 0.6, 1], [0.8, 0.7, 0.95, 1],
           [0.95, 0.9, 0.55, 1], [0.6, 0.9, 0.85, 1])


@cache
def glyph(letter: str) -> np.ndarray:
    """The capital letter as a boolean pixel grid (rows from the top of the letter)."""
    img = np.zeros((120, 120), np.uint8)
    cv2.putText(img, letter.upper(), (20, 100), cv2.FONT_HERSHEY_SIMPLEX, 3.0, 255, 9)
    ys, xs = np.nonzero(img)
    img = img[ys.min(): ys.max() + 1, xs.min(): xs.max() + 1]
    return cv2.resize(img, GLYPH, interpolation=cv2.INTER_AREA) > 100


def rectangles(pixels: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the set pixels with (row, column, rows, columns) rectangles: runs in each row, stacked where the
    rows below repeat them."""
    runs = []
    for r, row in enumerate(pixels):
        c = 0
        while c < len(row):
            if row[c]:
                end = c
                while end < len(row) and row[end]:
                    end += 1
                runs.append([r, c, 1, end - c])
                c = end
            else:
                c += 1
    merged: list[list[int]] = []
    for run in runs:
        above = next((m for m in merged if m[0] + m[2] == run[0] and m[1] == run[1] and m[3] == run[3]), None)
        if above:
            above[2] += 1
        else:
            merged.append(run)
    return [tuple(m) for m in merged]


class Spell(SimTask):
    name = "spell"
    time_limit_s = 180.0
    stall_s = 45.0  # 1.5 x the experts' longest wait for a gain, 29.9 s (bench.sim, 3 styles x 4 seeds)
    category = "sorting"  # blocks picked by their letter and put in order

    def __init__(self, word: str = "abc"):
        word = str(word).lower()
        if not (2 <= len(word) <= 5 and all(ch in string.ascii_lowercase for ch in word)):
            raise ValueError(f"word {word!r}: expected 2 to 5 letters a-z")
        self.word = word
        self.prompt = f'spell "{word}" with the letter blocks'
        self.letters = word + "".join([ch for ch in string.ascii_lowercase if ch not in word][:DISTRACTORS])

    def slot_centre(self, k: int) -> np.ndarray:
        """Slot k of the mat (k = 0 is the word's first letter, on the robot's left)."""
        return np.array([MAT_X, CENTRE_Y + ((len(self.word) - 1) / 2 - k) * SLOT])

    def arm(self, i: int) -> str:
        """The arm on whose side block i starts: a letter's by its slot (the middle one the left arm's), a
        distractor's by turns."""
        if i < len(self.word):
            return SIDES[0] if self.slot_centre(i)[1] >= CENTRE_Y - 1e-9 else SIDES[1]
        return SIDES[i % 2]

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC  # a pinched block does not creep down through the pads
        spec.option.impratio = 10
        box = mujoco.mjtGeom.mjGEOM_BOX
        drawn = dict(contype=0, conaffinity=0)
        mat = spec.worldbody.add_body(name="mat", pos=[MAT_X, CENTRE_Y, TABLE_TOP])
        mat.add_geom(type=box, size=[0.035, len(self.word) * SLOT / 2 + 0.01, 0.0005], pos=[0, 0, 0.0005],
                     rgba=[0.2, 0.25, 0.35, 1], **drawn)
        for k in range(len(self.word)):
            y = self.slot_centre(k)[1] - CENTRE_Y
            mat.add_geom(type=box, size=[BLOCK / 2 + 0.003, BLOCK / 2 + 0.003, 0.0006], pos=[0, y, 0.0006],
                         rgba=[0.85, 0.85, 0.8, 1], **drawn)
        cols, rows = GLYPH
        pixel = 0.8 * BLOCK / rows  # the letter fills 80 % of the face's height
        for i, letter in enumerate(self.letters):
            body = spec.worldbody.add_body(name=f"block{i}", pos=[0, 0, 1])
            body.add_freejoint(name=f"block{i}")
            body.add_geom(type=box, size=[BLOCK / 2] * 3, mass=0.03, rgba=COLOURS[i % len(COLOURS)],
                          friction=[1.0, 0.02, 0.002], condim=6)
            # the letter on the top face, reading with its top towards +x (away from the robot)
            for r, c, h, w in rectangles(glyph(letter)):
                x = (rows / 2 - r - h / 2) * pixel
                y = (cols / 2 - c - w / 2) * pixel
                body.add_geom(type=box, size=[h * pixel / 2, w * pixel / 2, 0.0004], pos=[x, y, BLOCK / 2 + 0.0004],
                              rgba=[0.1, 0.1, 0.12, 1], **drawn)

    def place(self, station: Station, rng: np.random.Generator) -> None:
        placed: list[np.ndarray] = []
        for i in range(len(self.letters)):
            xy = spaced_spot(rng, self.arm(i), SPAWN_X, SPAWN_Y, placed, SPACING, f"block {i}")
            placed.append(xy)
            yaw = rng.uniform(-SPAWN_YAW, SPAWN_YAW)
            set_free_pose(station, f"block{i}", [*xy, TABLE_TOP + BLOCK / 2 + 0.0005],
                          [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])

    def block(self, station: Station, i: int) -> tuple[np.ndarray, np.ndarray]:
        """A block's centre and its frame (columns: the letter's up, its left, the face normal)."""
        body = station.data.body(f"block{i}")
        return body.xpos.copy(), body.xmat.reshape(3, 3).copy()

    def yaw(self, station: Station, i: int) -> float:
        """How far block i is turned about the vertical from square (letter reading up the table)."""
        up = self.block(station, i)[1][:, 0]
        return float(np.arctan2(up[1], up[0]))

    def resting(self, station: Station, i: int) -> bool:
        centre, frame = self.block(station, i)
        return (frame[2, 2] >= np.cos(np.radians(UPRIGHT_DEG)) and abs(centre[2] - BLOCK / 2 - TABLE_TOP) < RESTING
                and at_rest(station, f"block{i}") and not touching_pads(station, f"block{i}"))

    def in_slot(self, station: Station, i: int, k: int) -> bool:
        """Block i lies face up in slot k, let go of, its centre within the slot's square."""
        centre = self.block(station, i)[0]
        return bool(np.all(np.abs(centre[:2] - self.slot_centre(k)) < SLOT / 2 - 0.005)) and self.resting(station, i)

    def rubric(self, station: Station) -> Rubric:
        items, chosen = {}, []
        for k, letter in enumerate(self.word):
            # any block with the slot's letter counts (a word may repeat a letter)
            found = [i for i, ch in enumerate(self.letters) if ch == letter and self.in_slot(station, i, k)]
            items[f"{letter.upper()} in place {k + 1}"] = int(bool(found))
            chosen += found[:1]
        rows = [self.block(station, i)[0][0] for i in chosen]
        aligned = (len(chosen) == len(self.word) and max(rows) - min(rows) < ROW_SPREAD
                   and all(abs(np.degrees(self.yaw(station, i))) < ALIGNED_DEG for i in chosen))
        items["word complete and aligned"] = int(aligned)
        return Rubric(items, len(self.word) + 1)
