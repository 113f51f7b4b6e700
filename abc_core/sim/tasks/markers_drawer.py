"""markers_drawer: put the markers in a drawer. A chest of three drawers stands in front of the robot, its fronts
facing it, each drawer on a slide with a bar handle; markers lie on the table at either side. +1 the drawer opened
(pulled out at least 10 cm), +1 per marker inside the drawer (lying within its walls), +1 the drawer closed again
after it was opened (within 1 cm of shut); 180 s. Variants `drawer=` (top, middle or bottom, default top) and
`markers=` (1 to 4, default 2); the markers alternate between the arms' sides."""

from __future__ import annotations

import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, set_free_pose, spaced_spot, touching_pads

DRAWERS = ("top", "middle", "bottom")
FRONT_X = 0.50  #: the chest's front face (the drawers' fronts when shut)
CHEST_HALF = (0.13, 0.18)  #: half depth (x) and half width (y) of the carcass
PLINTH = 0.04  # the carcass stands on a plinth this high: a level hand reaches the bottom handle over the table
DRAWER_PITCH = 0.05  # height of each drawer's slot: shallow drawers, as a desk's for pens
PANEL = 0.006  # thickness of the carcass's panels and the drawers' walls
DRAWER_HALF = (0.11, 0.165, 0.017)  #: half extents of a drawer's box (depth, width, wall height)
TRAVEL = 0.16  #: how far a drawer slides out
HANDLE_OUT = 0.035  # the handle's bar stands this far out of the drawer's front
HANDLE_HALF = (0.006, 0.05, 0.007)  # a bar the closed pads squeeze hard enough to pull  # half extents of the bar (m)
OPENED, CLOSED = 0.10, 0.01  #: drawn out at least this far is opened; at most this far is closed
MARKER_HALF, MARKER_HALF_LENGTH = 0.008, 0.06  #: half the barrel's side, half the length
CAP = 0.035  # the cap's length
# markers lie on the table beside the chest, each on its arm's side, clear of the drawn-out drawer
SPAWN_X = (0.24, 0.38)
SPAWN_Y = (0.23, 0.32)  # distance from the table's centre line: beside the open drawer
SPACING = 0.07


def slot_bottom(drawer: str) -> float:
    """Height of the floor of `drawer`'s slot in the carcass (the drawer's bottom rests just above it)."""
    return TABLE_TOP + PLINTH + PANEL + (len(DRAWERS) - 1 - DRAWERS.index(drawer)) * DRAWER_PITCH


class MarkersDrawer(SimTask):
    name = "markers_drawer"
    time_limit_s = 180.0
    stall_s = 39.0  # 1.5 x the experts' longest wait for a gain, 25.7 s (bench.sim, 3 styles x 4 seeds)
    category = "pick-and-place"  # the taxonomy puts articulated tasks there

    def __init__(self, drawer: str = "top", markers: int = 2):
        if drawer not in DRAWERS:
            raise ValueError(f"drawer {drawer!r}: expected one of {', '.join(DRAWERS)}")
        if not 1 <= markers <= 4:
            raise ValueError(f"markers {markers}: expected 1 to 4")
        self.drawer, self.markers = drawer, markers
        self.prompt = f"put the markers in the {drawer} drawer"
        self.opened = False

    def arm(self, i: int) -> str:
        return SIDES[i % 2]

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        box = mujoco.mjtGeom.mjGEOM_BOX
        # a handle pulled through closed pads slips out of them with pyramidal friction cones; elliptic ones hold
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10
        wood, front, metal = [0.55, 0.4, 0.28, 1], [0.72, 0.56, 0.4, 1], [0.6, 0.62, 0.65, 1]
        depth, width = CHEST_HALF
        height = PLINTH + len(DRAWERS) * DRAWER_PITCH + 2 * PANEL
        chest = spec.worldbody.add_body(name="chest", pos=[FRONT_X + depth, CENTRE_Y, TABLE_TOP])
        for sign in (1, -1):  # the sides
            chest.add_geom(type=box, size=[depth, PANEL / 2, height / 2], rgba=wood,
                           pos=[0, sign * (width - PANEL / 2), height / 2])
        chest.add_geom(type=box, size=[PANEL / 2, width, height / 2], pos=[depth - PANEL / 2, 0, height / 2], rgba=wood)
        for k in range(len(DRAWERS) + 1):  # the floor, the shelves between the slots and the top
            z = PLINTH + PANEL / 2 + k * DRAWER_PITCH + (PANEL if k == len(DRAWERS) else 0)
            chest.add_geom(type=box, size=[depth, width, PANEL / 2], pos=[0, 0, z], rgba=wood)
        chest.add_geom(type=box, size=[depth - 0.01, width - 0.01, PLINTH / 2], pos=[0, 0, PLINTH / 2], rgba=wood)
        d_depth, d_width, wall = DRAWER_HALF
        for name in DRAWERS:
            bottom = slot_bottom(name) + 0.002
            # drawer frame: origin at the middle of the inside of its floor, x towards the back of the chest
            drawer = chest.add_body(name=f"{name}_drawer", pos=[-depth + d_depth + PANEL, 0, bottom + PANEL])
            spec.add_exclude(bodyname1="chest", bodyname2=f"{name}_drawer")  # it slides on its joint, not the shelf
            drawer.add_joint(name=f"{name}_drawer", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-1, 0, 0],
                             range=[0, TRAVEL], damping=4.0, frictionloss=0.5, armature=0.05)
            drawer.add_geom(type=box, size=[d_depth, d_width, PANEL / 2], pos=[0, 0, -PANEL / 2], mass=0.25,
                            rgba=wood, friction=[0.8, 0.02, 0.002])
            for sign in (1, -1):
                drawer.add_geom(type=box, size=[d_depth, PANEL / 2, wall], pos=[0, sign * (d_width - PANEL / 2), wall],
                                mass=0.05, rgba=wood)
            drawer.add_geom(type=box, size=[PANEL / 2, d_width, wall], pos=[d_depth - PANEL / 2, 0, wall], mass=0.05,
                            rgba=wood)
            face_half = (DRAWER_PITCH - 0.008) / 2  # the front covers the slot, short of the shelves by 4 mm
            drawer.add_geom(name=f"{name}_front", type=box, size=[PANEL, width - PANEL - 0.002, face_half],
                            pos=[-d_depth - PANEL, 0, face_half - PANEL - 0.002], mass=0.1, rgba=front)
            handle_z = face_half - PANEL - 0.002
            for sign in (1, -1):  # two posts and the bar between them
                drawer.add_geom(type=box, size=[HANDLE_OUT / 2, 0.005, 0.005], mass=0.01, rgba=metal,
                                pos=[-d_depth - 2 * PANEL - HANDLE_OUT / 2, sign * (HANDLE_HALF[1] - 0.005), handle_z])
            drawer.add_geom(name=f"{name}_handle", type=box, size=HANDLE_HALF, mass=0.01, rgba=metal,
                            pos=[-d_depth - 2 * PANEL - HANDLE_OUT + HANDLE_HALF[0], 0, handle_z],
                            friction=[1.0, 0.02, 0.002])
        colours = ([0.15, 0.3, 0.8, 1], [0.85, 0.2, 0.2, 1], [0.15, 0.6, 0.3, 1], [0.1, 0.1, 0.1, 1])
        for i in range(self.markers):
            body = spec.worldbody.add_body(name=f"marker{i}", pos=[0, 0, 1])
            body.add_freejoint(name=f"marker{i}")
            # body frame: origin at the middle, x along the marker; a square barrel (round ones pivot between the
            # pads) in white, the cap in the ink's colour
            surface = dict(friction=[1.0, 0.02, 0.002], condim=6)
            body.add_geom(type=box, size=[MARKER_HALF_LENGTH - CAP / 2, MARKER_HALF, MARKER_HALF], pos=[-CAP / 2, 0, 0],
                          mass=0.012, rgba=[0.95, 0.95, 0.95, 1], **surface)
            body.add_geom(type=box, size=[CAP / 2, MARKER_HALF + 0.0005, MARKER_HALF + 0.0005], mass=0.004,
                          pos=[MARKER_HALF_LENGTH - CAP / 2, 0, 0], rgba=colours[i % len(colours)], **surface)

    def place(self, station: Station, rng: np.random.Generator) -> None:
        placed: list[np.ndarray] = []
        for i in range(self.markers):
            xy = spaced_spot(rng, self.arm(i), SPAWN_X, SPAWN_Y, placed, SPACING, f"marker {i}")
            placed.append(xy)
            yaw = rng.uniform(-np.pi, np.pi)
            set_free_pose(station, f"marker{i}", [*xy, TABLE_TOP + MARKER_HALF + 0.0005],
                          [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])

    def opening(self, station: Station, drawer: str | None = None) -> float:
        """How far (m) a drawer (by default the task's) is drawn out."""
        return float(station.data.joint(f"{drawer or self.drawer}_drawer").qpos[0])

    def handle(self, station: Station, drawer: str | None = None) -> np.ndarray:
        """World position of the middle of a drawer's handle bar."""
        return station.data.geom(f"{drawer or self.drawer}_handle").xpos.copy()

    def marker(self, station: Station, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Marker i's centre and its axis (unit vector), in world coordinates."""
        body = station.data.body(f"marker{i}")
        return body.xpos.copy(), body.xmat.reshape(3, 3)[:, 0].copy()

    def in_drawer(self, station: Station, i: int) -> bool:
        """Marker i lies within the drawer's walls, below their top, let go of."""
        body = station.data.body(f"{self.drawer}_drawer")
        centre, _ = self.marker(station, i)
        local = body.xmat.reshape(3, 3).T @ (centre - body.xpos)
        d_depth, d_width, wall = DRAWER_HALF
        inside = abs(local[0]) < d_depth - PANEL and abs(local[1]) < d_width - PANEL and -0.002 < local[2] < 2 * wall
        return bool(inside and not touching_pads(station, f"marker{i}"))

    def observe(self, station: Station) -> None:
        self.opened = self.opened or self.opening(station) >= OPENED

    def clear(self) -> None:
        self.opened = False

    def rubric(self, station: Station) -> Rubric:
        items = {"drawer opened": int(self.opened)}
        for i in range(self.markers):
            items[f"marker{i} in the drawer"] = int(self.in_drawer(station, i))
        items["drawer closed"] = int(self.opened and self.opening(station) <= CLOSED)
        return Rubric(items, self.markers + 2)
