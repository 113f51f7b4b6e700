"""pour_beads: pour the beads from the cup into the bowl. A cup of twelve 16 mm beads stands on one arm's side of
the table (the seed picks which), a bowl near the middle: +1 cup grasped (lifted off the table in that arm's pads),
+1 half the beads in the bowl, +1 nine in ten of them in the bowl (out of the cup), +1 the cup set down upright
(standing on the table beside the bowl, let go of, at rest); 120 s."""

from __future__ import annotations

import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, at_rest, ring, set_free_pose, touching_pads

BEADS = 12
BEAD_RADIUS = 0.008
CUP_RADIUS, CUP_HEIGHT, CUP_WALL = 0.03, 0.075, 0.004  # outside radius; the open pads are 94 mm apart
BOWL_RADIUS, BOWL_HEIGHT, BOWL_WALL = 0.075, 0.035, 0.005
BOWL_X = (0.40, 0.46)
BOWL_Y = 0.03  # the bowl's largest distance from the table's centre line
CUP_X = (0.28, 0.36)
CUP_Y = (0.18, 0.26)  # the cup's distance from the table's centre line
LIFTED = 0.03
UPRIGHT_DEG, RESTING = 15.0, 0.005


class PourBeads(SimTask):
    name = "pour_beads"
    prompt = "pour the beads from the cup into the bowl"
    time_limit_s = 120.0
    stall_s = 9.0  # 1.5 x the experts' longest wait for a gain, 5.5 s (bench.sim, 3 styles x 4 seeds)
    category = "tool-use"  # the cup is the tool that carries and pours

    def __init__(self):
        self.arm = SIDES[0]  # set by `place` from the seed
        self._grasped = False

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        # a cup of beads rolled over in a side grip turns in the pads with pyramidal friction cones; elliptic cones
        # with a high impratio hold it (as for dishrack's plates)
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10
        cylinder = mujoco.mjtGeom.mjGEOM_CYLINDER
        # a contact takes the larger condim of its two geoms and the larger of each friction coefficient: condim 1
        # here leaves the beads frictionless against the cup and the bowl, while the pads still hold the cup with
        # their own condim and these coefficients (a rubbery cup's torsional friction keeps it from pivoting in
        # the pads as it rolls back upright)
        surface = dict(condim=1, friction=[1.0, 0.1, 0.002])
        cup = spec.worldbody.add_body(name="cup", pos=[0, 0, 1])
        cup.add_freejoint(name="cup")
        rgba = [0.85, 0.85, 0.9, 1]
        cup.add_geom(type=cylinder, size=[CUP_RADIUS - 0.001, 0.003, 0], pos=[0, 0, 0.003], mass=0.03, rgba=rgba,
                     **surface)
        # the wall starts above the table: the cup stands on its bottom alone (16 wall boxes on the table would
        # add 60 contacts)
        ring(cup, CUP_RADIUS, CUP_HEIGHT - 0.002, CUP_WALL, 0.002, rgba, mass=0.06, **surface)
        bowl = spec.worldbody.add_body(name="bowl", pos=[0, 0, TABLE_TOP], mocap=True)
        blue = [0.3, 0.45, 0.75, 1]
        bowl.add_geom(type=cylinder, size=[BOWL_RADIUS, 0.002, 0], pos=[0, 0, 0.002], rgba=blue, **surface)
        ring(bowl, BOWL_RADIUS, BOWL_HEIGHT, BOWL_WALL, 0.0, blue, **surface)
        colours = ([0.9, 0.3, 0.3, 1], [0.95, 0.8, 0.2, 1], [0.3, 0.75, 0.4, 1])
        for i in range(BEADS):
            # the beads' contacts are most of the scene's constraints and their joints most of its degrees of
            # freedom: frictionless (condim 1), a sphere's spin plays no part, so three slides move it (3 dofs, not 6)
            bead = spec.worldbody.add_body(name=f"bead{i}", pos=[0, 0, 0])
            for axis, name in zip(np.eye(3), "xyz", strict=True):
                bead.add_joint(name=f"bead{i}_{name}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis)
            bead.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[BEAD_RADIUS, 0, 0], mass=0.002,
                          rgba=colours[i % 3], condim=1)

    def place(self, station: Station, rng: np.random.Generator) -> None:
        self.arm = SIDES[int(rng.integers(2))]
        out = 1 if self.arm == SIDES[0] else -1
        bowl = station.model.body("bowl").mocapid[0]
        station.data.mocap_pos[bowl] = [rng.uniform(*BOWL_X), CENTRE_Y + out * rng.uniform(0, BOWL_Y), TABLE_TOP]
        cup = np.array([rng.uniform(*CUP_X), CENTRE_Y + out * rng.uniform(*CUP_Y)])
        set_free_pose(station, "cup", [*cup, TABLE_TOP + 0.0005])
        # the beads stacked in the cup in rings, each layer turned a little
        inner = CUP_RADIUS - CUP_WALL - BEAD_RADIUS - 0.001
        for i in range(BEADS):
            layer, k = divmod(i, 7)
            if k == 0:
                offset = np.zeros(2)
            else:
                a = 2 * np.pi * k / 6 + layer * 0.5 + rng.uniform(-0.1, 0.1)
                offset = inner * np.array([np.cos(a), np.sin(a)])
            z = TABLE_TOP + 0.006 + BEAD_RADIUS + layer * 2.05 * BEAD_RADIUS + 0.001
            self.set_bead(station, i, [*(cup + offset), z])

    @staticmethod
    def set_bead(station: Station, i: int, position) -> None:
        adr = station.model.joint(f"bead{i}_x").qposadr[0]  # the three slides are consecutive
        station.data.qpos[adr: adr + 3] = position
        station.data.qvel[station.model.joint(f"bead{i}_x").dofadr[0]:][:3] = 0

    def cup(self, station: Station) -> tuple[np.ndarray, np.ndarray]:
        """The centre of the cup's bottom and its axis (towards its opening)."""
        body = station.data.body("cup")
        return body.xpos.copy(), body.xmat.reshape(3, 3)[:, 2].copy()

    def bowl_centre(self, station: Station) -> np.ndarray:
        return station.data.mocap_pos[station.model.body("bowl").mocapid[0]].copy()

    def in_bowl(self, station: Station) -> int:
        """How many beads lie in the bowl (not still in the cup, should the cup stand in the bowl)."""
        centre = self.bowl_centre(station)
        count = 0
        for i in range(BEADS):
            p = station.data.body(f"bead{i}").xpos
            count += (np.linalg.norm(p[:2] - centre[:2]) < BOWL_RADIUS - BOWL_WALL
                      and p[2] < TABLE_TOP + BOWL_HEIGHT and not self.bead_in_cup(station, i))
        return count

    def bead_in_cup(self, station: Station, i: int) -> bool:
        """Whether bead i is inside the cup (within its wall, between its bottom and its rim)."""
        body = station.data.body("cup")
        local = body.xmat.reshape(3, 3).T @ (station.data.body(f"bead{i}").xpos - body.xpos)
        return bool(np.linalg.norm(local[:2]) < CUP_RADIUS - CUP_WALL and 0 < local[2] < CUP_HEIGHT)

    def in_cup(self, station: Station) -> int:
        return sum(self.bead_in_cup(station, i) for i in range(BEADS))

    def lowest_point(self, station: Station) -> float:
        bottom, axis = self.cup(station)
        spread = CUP_RADIUS * np.sqrt(max(0.0, 1 - axis[2] ** 2))
        return float(min(bottom[2], bottom[2] + CUP_HEIGHT * axis[2]) - spread - TABLE_TOP)

    def set_down(self, station: Station) -> bool:
        _, axis = self.cup(station)
        beside_bowl = np.linalg.norm(self.cup(station)[0][:2] - self.bowl_centre(station)[:2]) > BOWL_RADIUS
        return (axis[2] >= np.cos(np.radians(UPRIGHT_DEG)) and self.lowest_point(station) < RESTING and beside_bowl
                and not touching_pads(station, "cup") and at_rest(station, "cup"))

    def observe(self, station: Station) -> None:
        if not self._grasped:
            self._grasped = self.lowest_point(station) > LIFTED and touching_pads(station, "cup", (self.arm,))

    def clear(self) -> None:
        self._grasped = False

    def rubric(self, station: Station) -> Rubric:
        beads = self.in_bowl(station)
        # setting the cup down counts once it has been picked up: a cup never moved is not a cup set down
        return Rubric({"cup grasped": int(self._grasped), "half the beads in the bowl": int(beads >= BEADS / 2),
                       "nine in ten beads in the bowl": int(beads >= 0.9 * BEADS),
                       "cup set down upright": int(self._grasped and self.set_down(station))}, 4)
