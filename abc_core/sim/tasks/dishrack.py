"""dishrack: load the two plates into the dish rack. Per plate +1 picked up, +1 in the rack, +1 standing on edge
in a slot (max 6); 180 s."""

from __future__ import annotations

import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, at_rest, set_free_pose

PLATES = 2
# A plate (0.15 kg): a thin disc with a raised lip round its edge, standing on a foot so that a finger fits under
# the rim. The rim is 30 mm thick where it is pinched: the one gripper servo squeezes each pad with only about
# 100 N/m x half the width, so a thinner rim lets the plate slide out.
PLATE_RADIUS, PLATE_HALF_THICKNESS = 0.085, 0.004
LIP_HEIGHT, UNDER_HEIGHT, LIP_WIDTH, LIP_SEGMENTS = 0.018, 0.004, 0.014, 16  # the rim above and below the disc
FOOT_RADIUS, FOOT_HEIGHT = 0.035, 0.034
PLATE_REST_Z = TABLE_TOP + FOOT_HEIGHT + PLATE_HALF_THICKNESS  # the disc's centre when lying flat
# The rack: a base with three rows of tines along x; a plate stands between two rows (its face normal along y),
# its edge cradled by two rails across the slots so it cannot roll. The slots are open at their ends.
RACK_CENTRE = (0.45, CENTRE_Y)
RACK_HALF = (0.1, 0.1, 0.005)
RACK_TOP = TABLE_TOP + 2 * RACK_HALF[2]
TINE_ROWS_Y = (-0.09, 0.0, 0.09)
TINES_X = (-0.09, -0.045, 0.0, 0.045, 0.09)
TINE_RADIUS, TINE_HEIGHT = 0.004, 0.1
SLOTS_Y = (0.045, -0.045)  # slot centres from the rack's centre: the left arm's slot, the right arm's
SLOT_HALF_WIDTH = 0.045 - TINE_RADIUS  # clear half width between two tine rows
RAIL_RADIUS, RAILS_X = 0.006, (-0.04, 0.04)
# plates start flat on each arm's side, close enough to its base to be tipped up on edge: polar ranges about the
# base (distance, bearing towards the centre line)
SPAWN_DISTANCE = (0.33, 0.365)
SPAWN_BEARING = (np.radians(3), np.radians(15))
BASES_Y = (0.0, 2 * CENTRE_Y)
RACK_JITTER = (0.015, 0.01)
LIFTED = 0.03  #: how far (m) above its resting height a plate counts as picked up
# A plate let go of in its slot does not stay vertical: it falls against a row of tines, and how far depends on
# where across the slot its rim ends up (lip, foot or rim against the tines: 20-39 degrees were seen), which is
# the solver's business. The steepest lean the slot itself allows is its diagonal: rim against one row of tines,
# face on the top of the other. A plate leaning further is lying on the tines, not standing in its slot.
LEAN_LIMIT_DEG = float(np.degrees(np.arctan2(2 * SLOT_HALF_WIDTH, TINE_HEIGHT - 2 * RAIL_RADIUS)))  # 43 degrees
ALONG_SLOT_DEG = 30.0  #: largest angle between a placed plate's face and the slot's length (x)
AT_REST = (0.05, 0.5)  #: largest linear (m/s) and angular (rad/s) speed of a placed plate


class Dishrack(SimTask):
    name = "dishrack"
    prompt = "put the plates in the dish rack"
    time_limit_s = 180.0
    stall_s = 117.0  # 1.5 x the experts' longest wait for a gain, 77.8 s (bench.sim, 3 styles x 4 seeds)
    category = "insertion-ejection"  # plates go into the rack's slots

    def __init__(self):
        self._picked = [False] * PLATES

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        # A plate hangs from a pinch of its rim (about 1.5 N per pad): with the default pyramidal friction cones it
        # creeps out; elliptic cones with a high impratio hold it, as MuJoCo recommends for grasping.
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10
        box, cyl, capsule = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE
        # mocap, so that each reset can move the (immovable) rack a little
        rack = spec.worldbody.add_body(name="rack", pos=[*RACK_CENTRE, TABLE_TOP], mocap=True)
        wire = [0.75, 0.77, 0.8, 1]
        rack.add_geom(type=box, size=RACK_HALF, pos=[0, 0, RACK_HALF[2]], rgba=[0.3, 0.32, 0.35, 1])
        for x in RAILS_X:
            rack.add_geom(type=cyl, size=[RAIL_RADIUS, RACK_HALF[1], 0], pos=[x, 0, RACK_TOP + RAIL_RADIUS],
                          quat=[np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0], rgba=wire)
        for y in TINE_ROWS_Y:
            for x in TINES_X:
                half = (TINE_HEIGHT - TINE_RADIUS) / 2
                rack.add_geom(type=capsule, size=[TINE_RADIUS, half, 0], pos=[x, y, RACK_TOP + half], rgba=wire)
        for i in range(PLATES):
            plate = spec.worldbody.add_body(name=f"plate{i}", pos=[0, 0, 1])
            plate.add_freejoint(name=f"plate{i}")
            look = dict(rgba=[0.95, 0.95, 0.9, 1] if i == 0 else [0.7, 0.85, 0.95, 1], friction=[1.0, 0.05, 0.001],
                        condim=4)
            plate.add_geom(type=cyl, size=[PLATE_RADIUS, PLATE_HALF_THICKNESS, 0], mass=0.09, **look)
            plate.add_geom(type=cyl, size=[FOOT_RADIUS, FOOT_HEIGHT / 2, 0], mass=0.02,
                           pos=[0, 0, -PLATE_HALF_THICKNESS - FOOT_HEIGHT / 2], **look)
            # the rim as box segments above and below the disc: box-box contacts give the pads several points
            ring = PLATE_RADIUS - LIP_WIDTH / 2
            for k in range(LIP_SEGMENTS):
                a = 2 * np.pi * k / LIP_SEGMENTS
                for height, z, mass in ((LIP_HEIGHT, PLATE_HALF_THICKNESS + LIP_HEIGHT / 2, 0.03),
                                        (UNDER_HEIGHT, -PLATE_HALF_THICKNESS - UNDER_HEIGHT / 2, 0.01)):
                    plate.add_geom(type=box, size=[LIP_WIDTH / 2, 1.04 * np.pi * ring / LIP_SEGMENTS, height / 2],
                                   pos=[ring * np.cos(a), ring * np.sin(a), z],
                                   quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], mass=mass / LIP_SEGMENTS, **look)

    def place(self, station: Station, rng: np.random.Generator) -> None:
        rack = station.model.body("rack").mocapid[0]
        station.data.mocap_pos[rack] = [*(np.array(RACK_CENTRE) + rng.uniform(-1, 1, 2) * RACK_JITTER), TABLE_TOP]
        for i in range(PLATES):
            distance, bearing = rng.uniform(*SPAWN_DISTANCE), rng.uniform(*SPAWN_BEARING)
            towards_centre = -1 if i == 0 else 1  # plate0 on the left arm's side
            xy = [distance * np.cos(bearing), BASES_Y[i] + towards_centre * distance * np.sin(bearing)]
            yaw = rng.uniform(0, 2 * np.pi)  # the lip is round: only what the cameras see changes
            set_free_pose(station, f"plate{i}", [*xy, PLATE_REST_Z + 0.001], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])

    def clear(self) -> None:
        self._picked = [False] * PLATES

    # --- what the rubric and the expert look at -------------------------------------------------------------------

    def rack_centre(self, station: Station) -> np.ndarray:
        return station.data.mocap_pos[station.model.body("rack").mocapid[0]].copy()

    def slot_centre(self, station: Station, side: str) -> np.ndarray:
        """Where a plate's centre sits when it stands in `side`'s slot."""
        x, y, _ = self.rack_centre(station) + [0, SLOTS_Y[SIDES.index(side)], 0]
        return np.r_[x, y, RACK_TOP + RAIL_RADIUS + np.sqrt((PLATE_RADIUS + RAIL_RADIUS) ** 2 - RAILS_X[1] ** 2)]

    def plate(self, station: Station, i: int) -> tuple[np.ndarray, np.ndarray]:
        """A plate's centre and face normal (towards its lip)."""
        body = station.data.body(f"plate{i}")
        return body.xpos.copy(), body.xmat.reshape(3, 3)[:, 2].copy()

    def lowest_rim_point(self, station: Station, i: int) -> float:
        """Height of the lowest point of a plate's edge circle."""
        (_, _, z), normal = self.plate(station, i)
        return z - PLATE_RADIUS * np.sqrt(max(0.0, 1 - normal[2] ** 2))

    def touching(self, station: Station, i: int) -> set[str]:
        """What plate i touches: 'pad', 'table', 'rack' or another body's name."""
        model, data = station.model, station.data
        plate = model.body(f"plate{i}").id
        pads = {model.geom(f"{side}_{tip}_pad").id for side in SIDES for tip in ("tip_left", "tip_right")}
        rack, table = model.body("rack").id, model.geom("table").id
        found = set()
        for contact in data.contact[: data.ncon]:
            for mine, other in ((contact.geom1, contact.geom2), (contact.geom2, contact.geom1)):
                if model.geom_bodyid[mine] != plate:
                    continue
                if other in pads:
                    found.add("pad")
                elif other == table:
                    found.add("table")
                elif model.geom_bodyid[other] == rack:
                    found.add("rack")
                else:
                    found.add(model.body(model.geom_bodyid[other]).name)
        return found

    def in_rack(self, station: Station, i: int) -> bool:
        """Let go of over the rack with its edge down among the tines (a quarter of their height below their tops;
        a plate lying on top of them, either way up, has its edge at their tops: on the rack, not in it)."""
        (x, y, _), _ = self.plate(station, i)
        rx, ry, _ = self.rack_centre(station)
        over = abs(x - rx) < RACK_HALF[0] and abs(y - ry) < RACK_HALF[1]
        down = RACK_TOP < self.lowest_rim_point(station, i) < RACK_TOP + 0.75 * TINE_HEIGHT
        touching = self.touching(station, i)
        return over and down and "rack" in touching and "pad" not in touching

    def placed(self, station: Station, i: int) -> bool:
        """Standing on edge in a slot, at rest: over a slot, its face along the slot, leaning no further than the
        slot lets it."""
        if not self.in_rack(station, i):
            return False
        (_, y, _), normal = self.plate(station, i)
        ry = self.rack_centre(station)[1]
        in_slot = any(abs(y - ry - sy) < SLOT_HALF_WIDTH for sy in SLOTS_Y)
        along = abs(normal[0]) < np.sin(np.radians(ALONG_SLOT_DEG))
        upright = abs(normal[2]) < np.sin(np.radians(LEAN_LIMIT_DEG)) and along
        return in_slot and upright and at_rest(station, f"plate{i}", AT_REST)

    def picked_up(self, station: Station, i: int) -> bool:
        """Held by the pads clear of the table, its centre at least LIFTED above where it rests flat."""
        touching = self.touching(station, i)
        return "pad" in touching and "table" not in touching and self.plate(station, i)[0][2] > PLATE_REST_Z + LIFTED

    def observe(self, station: Station) -> None:
        for i in range(PLATES):
            self._picked[i] = self._picked[i] or self.picked_up(station, i)

    def rubric(self, station: Station) -> Rubric:
        items = {}
        for i in range(PLATES):
            items[f"plate{i} picked up"] = int(self._picked[i])
            items[f"plate{i} in rack"] = int(self.in_rack(station, i))
            items[f"plate{i} placed correctly"] = int(self.placed(station, i))
        return Rubric(items, 3 * PLATES)
