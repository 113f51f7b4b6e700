"""hang_mug: hang the mug on the mug rack. A rack (an upright post with a peg towards each arm, tipped up at the
tip) stands in the middle of the table; a mug stands upright on an arm's side, its handle turned away from the
robot. Per mug +1 grasped (lifted off the table in that arm's pads), +1 the handle over a peg (the peg passes
through the handle's loop), +1 hanging after release (on the rack alone: off the table, no pad touching it, at
rest, for 2 s); 120 s. Variant `mugs=` (1 or 2, default 1: the left arm's)."""

from __future__ import annotations

import mujoco
import numpy as np

from abc_core import layout
from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, at_rest, set_free_pose, touching_pads
from abc_core.sim.tasks.mugs import HANDLE_SPAN, HANDLE_THICK, MUG_HEIGHT, MUG_RADIUS, add_mug

HANDLE_REACH = 0.036  #: a big-handled mug: the loop is 28 mm wide inside
POST = (0.50, CENTRE_Y)  #: where the rack's post stands
POST_RADIUS, POST_HEIGHT = 0.012, 0.26
PEG_HEIGHT = 0.19  #: where the pegs leave the post
PEG_RADIUS, PEG_LENGTH = 0.005, 0.15
PEG_TILT = np.radians(15)  #: the pegs rise this much towards their tips, so a mug's handle slides to the post
LIFTED = 0.03  # the mug's bottom above the table when it counts as grasped (m)
HANG_S = 2.0  #: how long a mug must hang still
# mugs stand on their arm's side, in front of the rack, handles turned away from the robot within 45°
SPAWN_X = (0.28, 0.36)
SPAWN_Y = (0.12, 0.2)  # distance from the table's centre line
HANDLE_YAW = np.radians(45)


def peg_direction(side: str) -> np.ndarray:
    """Unit vector from a peg's root out to its tip: towards `side`'s arm, tipped up."""
    out = 1.0 if side == SIDES[0] else -1.0
    return np.r_[0.0, out * np.cos(PEG_TILT), np.sin(PEG_TILT)]


def peg_root(side: str) -> np.ndarray:
    return np.r_[POST[0], POST[1], TABLE_TOP + PEG_HEIGHT] + POST_RADIUS * peg_direction(side) * [1, 1, 0]


class HangMug(SimTask):
    name = "hang_mug"
    prompt = "hang the mug on the mug rack"
    time_limit_s = 120.0
    stall_s = 26.0  # 1.5 x the experts' longest wait for a gain, 16.7 s (bench.sim, 3 styles x 4 seeds)
    category = "insertion-ejection"  # a peg through a handle: put into a tight fit

    def __init__(self, mugs: int = 1):
        if not 1 <= mugs <= 2:
            raise ValueError(f"mugs {mugs}: expected 1 or 2 (one per arm)")
        self.mugs = mugs
        if mugs == 2:
            self.prompt = "hang the mugs on the mug rack"
        self.grasped = [False] * mugs
        self.hanging_steps = [0] * mugs

    @staticmethod
    def arm(i: int) -> str:
        return SIDES[i]

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        capsule, cylinder = mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER
        # a mug held round its body pivots and slips out of the pads on a brisk carry with pyramidal friction cones
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10
        wood, metal = [0.5, 0.35, 0.22, 1], [0.75, 0.75, 0.78, 1]
        rack = spec.worldbody.add_body(name="rack", pos=[*POST, TABLE_TOP])
        rack.add_geom(type=cylinder, size=[0.07, 0.006, 0], pos=[0, 0, 0.006], rgba=wood)  # the foot
        rack.add_geom(type=cylinder, size=[POST_RADIUS, POST_HEIGHT / 2, 0], pos=[0, 0, POST_HEIGHT / 2], rgba=wood)
        for side in SIDES:
            root = peg_root(side) - [*POST, TABLE_TOP]
            rack.add_geom(name=f"peg_{side}", type=capsule, size=[PEG_RADIUS, 0], rgba=metal,
                          fromto=[*root, *(root + PEG_LENGTH * peg_direction(side))], friction=[0.6, 0.02, 0.002])
        colours = ([0.85, 0.3, 0.25, 1], [0.25, 0.45, 0.8, 1])
        for i in range(self.mugs):
            add_mug(spec, f"mug{i}", colours[i], HANDLE_REACH)

    def place(self, station: Station, rng: np.random.Generator) -> None:
        for i in range(self.mugs):
            out = 1 if self.arm(i) == SIDES[0] else -1
            xy = np.array([rng.uniform(*SPAWN_X), CENTRE_Y + out * rng.uniform(*SPAWN_Y)])
            yaw = rng.uniform(-HANDLE_YAW, HANDLE_YAW)
            set_free_pose(station, f"mug{i}", [*xy, TABLE_TOP + 0.0005], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])

    def mug(self, station: Station, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Mug i's origin (the centre of its bottom) and its rotation matrix."""
        body = station.data.body(f"mug{i}")
        return body.xpos.copy(), body.xmat.reshape(3, 3).copy()

    def loop_centre(self, station: Station, i: int) -> np.ndarray:
        """World position of the middle of the opening inside mug i's handle."""
        origin, rot = self.mug(station, i)
        return origin + rot @ np.r_[MUG_RADIUS + (HANDLE_REACH - 2 * HANDLE_THICK) / 2, 0,
                                    sum(HANDLE_SPAN) / 2 * MUG_HEIGHT]

    def on_peg(self, station: Station, i: int) -> bool:
        """Whether a peg passes through mug i's handle: the peg's axis crosses the plane of the handle inside the
        loop (between the wall and the grip, between the struts)."""
        origin, rot = self.mug(station, i)
        low, high = (f * MUG_HEIGHT for f in HANDLE_SPAN)
        for side in SIDES:
            root, direction = rot.T @ (peg_root(side) - origin), rot.T @ peg_direction(side)
            if abs(direction[1]) < 0.3:  # the peg lies along the handle's plane, not through it
                continue
            t = -root[1] / direction[1]
            if not 0 <= t <= PEG_LENGTH:
                continue
            x, _, z = root + t * direction
            if (MUG_RADIUS < x < MUG_RADIUS + HANDLE_REACH - 2 * HANDLE_THICK
                    and low + HANDLE_THICK < z < high - HANDLE_THICK):
                return True
        return False

    def hanging(self, station: Station, i: int) -> bool:
        """On the rack alone: the handle over a peg, the mug clear of the table and of every pad, at rest."""
        return (at_rest(station, f"mug{i}") and self.on_peg(station, i) and not touching_pads(station, f"mug{i}")
                and not self.touching_table(station, i))

    def touching_table(self, station: Station, i: int) -> bool:
        model, data = station.model, station.data
        mug, table = model.body(f"mug{i}").id, 0  # the table is part of the world body
        return any({model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]} == {mug, table}
                   for c in data.contact[: data.ncon])

    def observe(self, station: Station) -> None:
        for i in range(self.mugs):
            if not self.grasped[i]:
                self.grasped[i] = (self.mug(station, i)[0][2] >= TABLE_TOP + LIFTED
                                   and touching_pads(station, f"mug{i}", (self.arm(i),)))
            self.hanging_steps[i] = self.hanging_steps[i] + 1 if self.hanging(station, i) else 0

    def clear(self) -> None:
        self.grasped = [False] * self.mugs
        self.hanging_steps = [0] * self.mugs

    def rubric(self, station: Station) -> Rubric:
        items = {}
        for i in range(self.mugs):
            items[f"mug{i} grasped"] = int(self.grasped[i])
            items[f"mug{i} handle over a peg"] = int(self.on_peg(station, i))
            items[f"mug{i} hanging"] = int(self.hanging_steps[i] >= HANG_S * layout.FPS)
        return Rubric(items, 3 * self.mugs)
