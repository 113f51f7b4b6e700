"""mugs: turn the mugs right side up. Each mug starts upside down on its arm's side of the table; per mug +1
grasped (lifted off the table in that arm's pads), +1 flipped (its axis pointed up after the grasp), +1 placed
upright (standing on the table, let go, at rest); 120 s."""

from __future__ import annotations

import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, at_rest, ring, set_free_pose, touching_pads

MUG_RADIUS, MUG_HEIGHT = 0.035, 0.09  # outside of the cup; the open gripper's pads are 94 mm apart
WALL, BASE = 0.005, 0.006  # thickness of the cup's wall and of its bottom
HANDLE_REACH = 0.022  # how far the handle stands out of the wall
HANDLE_SPAN = (0.25, 0.75)  # the handle's ends, as fractions of the height from the bottom
HANDLE_THICK = 0.004  # half the thickness of the handle's struts and grip
# one mug per arm, clear of the table's middle and within a comfortable reach of that arm's base
SPAWN_X = (0.26, 0.38)
SPAWN_Y = ((CENTRE_Y + 0.20, CENTRE_Y + 0.34), (CENTRE_Y - 0.34, CENTRE_Y - 0.20))
LIFTED = 0.03  # the lowest point of a grasped mug above the table (m)
FLIPPED_DEG, UPRIGHT_DEG = 30.0, 15.0
RESTING = 0.005  # the lowest point of a placed mug at most this far above the table (m)


def add_mug(spec: mujoco.MjSpec, name: str, rgba, handle_reach: float = HANDLE_REACH) -> None:
    """A mug with a free joint: a bottom, a ring of wall segments and a handle of two struts and an upright grip
    (all collidable: a peg through the handle holds it). Body frame: origin at the centre of the bottom, z along the
    axis towards the opening, the handle on +x."""
    box, cylinder = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER
    # condim 6: torsional and rolling friction keep a mug from spinning or rolling away after a nudge
    surface = dict(friction=[1.0, 0.02, 0.002], condim=6)
    body = spec.worldbody.add_body(name=name, pos=[0, 0, 1])
    body.add_freejoint(name=name)
    body.add_geom(name=f"{name}_bottom", type=cylinder, size=[MUG_RADIUS - 0.001, BASE / 2, 0],
                  pos=[0, 0, BASE / 2], mass=0.05, rgba=rgba, **surface)
    ring(body, MUG_RADIUS, MUG_HEIGHT, WALL, 0.0, rgba, mass=16 * 0.008, **surface)  # 8 g a segment
    low, high = (f * MUG_HEIGHT for f in HANDLE_SPAN)
    for z in (low, high):  # two struts out of the wall and an upright grip between them
        body.add_geom(type=box, size=[handle_reach / 2, HANDLE_THICK, HANDLE_THICK], mass=0.004, rgba=rgba,
                      pos=[MUG_RADIUS + handle_reach / 2 - 0.001, 0, z], **surface)
    body.add_geom(type=box, size=[HANDLE_THICK, HANDLE_THICK, (high - low) / 2 + HANDLE_THICK], mass=0.006,
                  rgba=rgba, pos=[MUG_RADIUS + handle_reach - HANDLE_THICK, 0, (low + high) / 2], **surface)


class Mugs(SimTask):
    name = "mugs"
    prompt = "turn the mugs right side up"
    time_limit_s = 120.0
    stall_s = 43.0  # 1.5 x the experts' longest wait for a gain, 28.3 s (bench.sim, 3 styles x 4 seeds)
    category = "pick-and-place"

    def __init__(self, mugs: int = 2):
        if not 1 <= mugs <= 2:
            raise ValueError(f"mugs {mugs}: expected 1 or 2 (one per arm)")
        self.mugs = mugs
        self.grasped = [False] * mugs
        self.flipped = [False] * mugs

    @staticmethod
    def arm(i: int) -> str:
        """The arm whose side of the table mug `i` starts on (mug0 left, mug1 right)."""
        return SIDES[i]

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        colours = ([0.85, 0.3, 0.25, 1], [0.25, 0.45, 0.8, 1])
        for i in range(self.mugs):
            add_mug(spec, f"mug{i}", colours[i % 2])

    def place(self, station: Station, rng: np.random.Generator) -> None:
        for i in range(self.mugs):
            xy = np.array([rng.uniform(*SPAWN_X), rng.uniform(*SPAWN_Y[i])])
            yaw = rng.uniform(-np.pi, np.pi)  # where the handle points
            # upside down: half a turn about the body's x axis (the handle stays horizontal), then the yaw
            quat = np.empty(4)
            mujoco.mju_mulQuat(quat, [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], [0, 1, 0, 0])
            set_free_pose(station, f"mug{i}", [*xy, TABLE_TOP + MUG_HEIGHT + 0.0005], quat)

    def axis(self, station: Station, i: int) -> np.ndarray:
        """Unit vector from the mug's bottom towards its opening."""
        return station.data.body(f"mug{i}").xmat.reshape(3, 3)[:, 2].copy()

    def lowest_point(self, station: Station, i: int) -> float:
        """Height above the table of the cup's lowest point (the handle ignored)."""
        bottom, axis = station.data.body(f"mug{i}").xpos, self.axis(station, i)
        spread = MUG_RADIUS * np.sqrt(max(0.0, 1 - axis[2] ** 2))
        return float(min(bottom[2], bottom[2] + MUG_HEIGHT * axis[2]) - spread - TABLE_TOP)

    def touching_pads(self, station: Station, i: int, sides=SIDES) -> bool:
        """Whether any grip pad of `sides` is in contact with mug `i`."""
        return touching_pads(station, f"mug{i}", sides)

    def upright(self, station: Station, i: int, within_deg: float = UPRIGHT_DEG) -> bool:
        return self.axis(station, i)[2] >= np.cos(np.radians(within_deg))

    def placed_upright(self, station: Station, i: int) -> bool:
        return (self.upright(station, i) and self.lowest_point(station, i) < RESTING and at_rest(station, f"mug{i}")
                and not self.touching_pads(station, i))

    def observe(self, station: Station) -> None:
        for i in range(self.mugs):
            if not self.grasped[i]:
                self.grasped[i] = (self.lowest_point(station, i) >= LIFTED
                                   and self.touching_pads(station, i, (self.arm(i),)))
            if self.grasped[i] and not self.flipped[i]:
                self.flipped[i] = self.upright(station, i, FLIPPED_DEG)

    def clear(self) -> None:
        self.grasped = [False] * self.mugs
        self.flipped = [False] * self.mugs

    def rubric(self, station: Station) -> Rubric:
        items = {}
        for i in range(self.mugs):
            items[f"mug{i} grasped"] = int(self.grasped[i])
            items[f"mug{i} flipped"] = int(self.flipped[i])
            items[f"mug{i} placed upright"] = int(self.placed_upright(station, i))
        return Rubric(items, 3 * self.mugs)
