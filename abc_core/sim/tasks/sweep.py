"""sweep: sweep the paper scraps into the marked area. Light flat scraps lie scattered in front of the robot, a
marked area lies beyond them; +1 per scrap lying inside the area (its centre in it, on the table); 120 s. Variant
`scraps=` (1 to 8, default 4); the scraps alternate between the arms' halves of the table."""

from __future__ import annotations

import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, set_free_pose, spaced_spot

SCRAP_HALF = (0.016, 0.012, 0.003)  #: half extents of a scrap (m): folded paper, 6 mm thick
AREA_CENTRE = (0.55, CENTRE_Y)
AREA_HALF = (0.05, 0.16)  #: half extents of the marked area
# scraps start in front of the area, each on its arm's half of the table, clear of the table's middle
SPAWN_X = (0.27, 0.42)
SPAWN_Y = (0.04, 0.16)  # distance from the table's centre line
SPACING = 0.045


class Sweep(SimTask):
    name = "sweep"
    prompt = "sweep the paper scraps into the marked area"
    time_limit_s = 120.0
    stall_s = 36.0  # 1.5 x the experts' longest wait for a gain, 23.5 s (bench.sim, 3 styles x 4 seeds)
    category = "tool-use"  # the hand's edge is the broom

    def __init__(self, scraps: int = 4):
        if not 1 <= scraps <= 8:
            raise ValueError(f"scraps {scraps}: expected 1 to 8")
        self.scraps = scraps

    def arm(self, i: int) -> str:
        return SIDES[i % 2]

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        area = spec.worldbody.add_body(name="area", pos=[*AREA_CENTRE, TABLE_TOP])
        drawn = dict(contype=0, conaffinity=0)
        box = mujoco.mjtGeom.mjGEOM_BOX
        area.add_geom(type=box, size=[AREA_HALF[0], AREA_HALF[1], 0.0004], pos=[0, 0, 0.0004],
                      rgba=[0.95, 0.95, 0.95, 1], **drawn)
        area.add_geom(type=box, size=[AREA_HALF[0] - 0.005, AREA_HALF[1] - 0.005, 0.0005], pos=[0, 0, 0.0005],
                      rgba=[0.35, 0.6, 0.4, 1], **drawn)
        colours = ([0.95, 0.95, 0.9, 1], [0.95, 0.9, 0.6, 1], [0.75, 0.85, 0.95, 1], [0.95, 0.75, 0.8, 1])
        for i in range(self.scraps):
            body = spec.worldbody.add_body(name=f"scrap{i}", pos=[0, 0, 1])
            body.add_freejoint(name=f"scrap{i}")
            # paper slides on a table: low sliding friction, no rolling
            body.add_geom(type=box, size=SCRAP_HALF, mass=0.003, rgba=colours[i % len(colours)],
                          friction=[0.4, 0.005, 0.0005], condim=3)

    def place(self, station: Station, rng: np.random.Generator) -> None:
        placed: list[np.ndarray] = []
        for i in range(self.scraps):
            xy = spaced_spot(rng, self.arm(i), SPAWN_X, SPAWN_Y, placed, SPACING, f"scrap {i}")
            placed.append(xy)
            yaw = rng.uniform(-np.pi, np.pi)
            set_free_pose(station, f"scrap{i}", [*xy, TABLE_TOP + SCRAP_HALF[2] + 0.0005],
                          [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])

    def scrap(self, station: Station, i: int) -> np.ndarray:
        return station.data.body(f"scrap{i}").xpos.copy()

    def in_area(self, station: Station, i: int) -> bool:
        x, y, z = self.scrap(station, i)
        return (abs(x - AREA_CENTRE[0]) < AREA_HALF[0] and abs(y - AREA_CENTRE[1]) < AREA_HALF[1]
                and z < TABLE_TOP + 3 * SCRAP_HALF[2])

    def rubric(self, station: Station) -> Rubric:
        return Rubric({f"scrap{i} in the area": int(self.in_area(station, i)) for i in range(self.scraps)},
                      self.scraps)
