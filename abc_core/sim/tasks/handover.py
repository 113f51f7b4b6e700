"""handover: hand the object over to the other arm and put it in the target zone. A baton (a capsule a hand
holds by one end) lies on one arm's side of the table, the marked zone is on the other's: +1 picked up by the first
arm, +1 held by the second arm alone (off the table, the first arm's pads clear of it), +1 placed in the zone (its
centre inside, let go of, at rest); 120 s. The seed picks the side the baton starts on."""

from __future__ import annotations

import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, at_rest, set_free_pose, touching_pads

RADIUS, HALF_LENGTH = 0.018, 0.14  #: the baton's radius and the half length of its straight part (m): long
# enough for two hands side by side
ZONE_HALF = 0.07  #: half the side of the square target zone
# the baton starts lying on its arm's side, the zone is on the other's: distances from the table's centre line
SPAWN_X, SPAWN_Y = (0.26, 0.40), (0.18, 0.30)
ZONE_X, ZONE_Y = (0.30, 0.38), (0.18, 0.24)
LIFTED = 0.03  #: how far (m) above the table the baton's lowest point must be to count as held up


class Handover(SimTask):
    name = "handover"
    prompt = "hand the baton to the other arm and put it in the square"
    time_limit_s = 120.0
    stall_s = 33.0  # 1.5 x the experts' longest wait for a gain, 21.5 s (bench.sim, 3 styles x 4 seeds)
    category = "pick-and-place"  # the paper's taxonomy files handovers under pick-and-place

    def __init__(self):
        self.first = SIDES[0]  # set by `place` from the seed
        self._picked = self._handed = False

    @property
    def second(self) -> str:
        return SIDES[1 - SIDES.index(self.first)]

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        # a baton held by one end hangs from the pinch: elliptic cones keep it from creeping round in the pads
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10
        zone = spec.worldbody.add_body(name="zone", pos=[0, 0, TABLE_TOP], mocap=True)
        drawn = dict(contype=0, conaffinity=0)
        zone.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[ZONE_HALF, ZONE_HALF, 0.0005], pos=[0, 0, 0.0005],
                      rgba=[0.95, 0.95, 0.95, 1], **drawn)
        zone.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[ZONE_HALF - 0.006, ZONE_HALF - 0.006, 0.0006],
                      pos=[0, 0, 0.0006], rgba=[0.3, 0.55, 0.35, 1], **drawn)
        baton = spec.worldbody.add_body(name="baton", pos=[0, 0, 1])
        baton.add_freejoint(name="baton")
        # condim 6: rolling friction stops a set-down baton rolling away
        surface = dict(friction=[1.2, 0.15, 0.002], condim=6)
        baton.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[RADIUS, HALF_LENGTH, 0], mass=0.05,
                       rgba=[0.9, 0.45, 0.15, 1], **surface)
        for end in (-1, 1):  # coloured ends, so that the cameras see which way it lies
            baton.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[RADIUS + 0.0005, 0.012, 0],
                           pos=[0, 0, end * (HALF_LENGTH - 0.012)], rgba=[0.2, 0.2, 0.25, 1], **drawn)

    def place(self, station: Station, rng: np.random.Generator) -> None:
        self.first = SIDES[int(rng.integers(2))]
        out = 1 if self.first == SIDES[0] else -1
        xy = [rng.uniform(*SPAWN_X), CENTRE_Y + out * rng.uniform(*SPAWN_Y)]
        yaw = np.pi / 2 + rng.uniform(-np.pi / 4, np.pi / 4)  # lying across the table: an end towards each arm
        q_side = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])  # the capsule's axis (z) onto world x
        q_yaw = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        quat = np.empty(4)
        mujoco.mju_mulQuat(quat, q_yaw, q_side)
        set_free_pose(station, "baton", [*xy, TABLE_TOP + RADIUS + 0.0005], quat)
        zone = station.model.body("zone").mocapid[0]
        station.data.mocap_pos[zone] = [rng.uniform(*ZONE_X), CENTRE_Y - out * rng.uniform(*ZONE_Y), TABLE_TOP]

    def zone_centre(self, station: Station) -> np.ndarray:
        return station.data.mocap_pos[station.model.body("zone").mocapid[0]][:2].copy()

    def baton(self, station: Station) -> tuple[np.ndarray, np.ndarray]:
        """The baton's centre and its axis."""
        body = station.data.body("baton")
        return body.xpos.copy(), body.xmat.reshape(3, 3)[:, 2].copy()

    def lowest_point(self, station: Station) -> float:
        centre, axis = self.baton(station)
        return float(centre[2] - HALF_LENGTH * abs(axis[2]) - RADIUS - TABLE_TOP)

    def held_by(self, station: Station, side: str) -> bool:
        """Up off the table in `side`'s pads, the other arm's pads clear of it."""
        other = SIDES[1 - SIDES.index(side)]
        return (self.lowest_point(station) > LIFTED and touching_pads(station, "baton", (side,))
                and not touching_pads(station, "baton", (other,)))

    def in_zone(self, station: Station) -> bool:
        centre, _ = self.baton(station)
        return (bool(np.all(np.abs(centre[:2] - self.zone_centre(station)) < ZONE_HALF))
                and self.lowest_point(station) < 0.005 and not touching_pads(station, "baton")
                and at_rest(station, "baton"))

    def observe(self, station: Station) -> None:
        self._picked = self._picked or self.held_by(station, self.first)
        self._handed = self._handed or (self._picked and self.held_by(station, self.second))

    def clear(self) -> None:
        self._picked = self._handed = False

    def rubric(self, station: Station) -> Rubric:
        return Rubric({"picked up by the first arm": int(self._picked),
                       "held by the second arm alone": int(self._handed),
                       "placed in the zone": int(self.in_zone(station))}, 3)
