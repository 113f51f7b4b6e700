"""bottles: throw the plastic bottles into the bin. +1 per bottle inside the bin; 120 s."""

from __future__ import annotations

import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, set_free_pose

BIN_CENTRE = (0.42, CENTRE_Y)
BIN_INNER = (0.10, 0.14)  # half extents (m) of the inside
BIN_HEIGHT = 0.12
WALL = 0.01
BOTTLE_RADIUS, BOTTLE_HALF_LENGTH = 0.022, 0.045
# bottles start on either side of the bin, clear of its walls, within each arm's reach
SPAWN_X = (0.22, 0.48)
SPAWN_Y = ((CENTRE_Y + 0.25, CENTRE_Y + 0.41), (CENTRE_Y - 0.41, CENTRE_Y - 0.25))


def axis_ends(xy: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    half = BOTTLE_HALF_LENGTH * np.array([np.cos(yaw), np.sin(yaw)])
    return xy - half, xy + half


def segment_distance(a0, a1, b0, b1) -> float:
    """Shortest distance between two 2-D segments (sampled finely enough for spacing objects)."""
    s = np.linspace(0, 1, 25)[:, None]
    pa, pb = a0 + s * (a1 - a0), b0 + s * (b1 - b0)
    return float(np.min(np.linalg.norm(pa[:, None] - pb[None], axis=-1)))


class Bottles(SimTask):
    name = "bottles"
    prompt = "throw the plastic bottles into the bin"
    time_limit_s = 120.0
    stall_s = 12.0  # 1.5 x the experts' longest wait for a gain, 7.7 s (bench.sim, 3 styles x 4 seeds)
    miss_s = 1.0
    category = "pick-and-place"

    def __init__(self, bottles: int = 6):
        if not 1 <= bottles <= 6:
            raise ValueError(f"bottles {bottles}: expected 1 to 6")
        self.bottles = bottles

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        bin_body = spec.worldbody.add_body(name="bin", pos=[*BIN_CENTRE, TABLE_TOP])
        hx, hy = BIN_INNER
        grey = [0.3, 0.32, 0.35, 1]
        bin_body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx + WALL, hy + WALL, WALL / 2], pos=[0, 0, WALL / 2],
                          rgba=grey)
        side_x, side_y = [WALL / 2, hy + WALL, BIN_HEIGHT / 2], [hx + WALL, WALL / 2, BIN_HEIGHT / 2]
        for sx, sy, size in ((1, 0, side_x), (-1, 0, side_x), (0, 1, side_y), (0, -1, side_y)):
            bin_body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=size, rgba=grey,
                              pos=[sx * (hx + WALL / 2), sy * (hy + WALL / 2), BIN_HEIGHT / 2])
        for i in range(self.bottles):
            body = spec.worldbody.add_body(name=f"bottle{i}", pos=[0, 0, 1])
            body.add_freejoint(name=f"bottle{i}")
            # condim 6 adds rolling friction, so a nudged bottle stops instead of rolling off the table
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[BOTTLE_RADIUS, BOTTLE_HALF_LENGTH, 0],
                          mass=0.03, rgba=[0.55, 0.8, 0.95, 0.9], friction=[1.2, 0.01, 0.002], condim=6)

    def place(self, station: Station, rng: np.random.Generator) -> None:
        placed: list[tuple[np.ndarray, float]] = []
        # bottles alternate between the arms' sides; with an odd count the seed picks the side of the first, so
        # that one-bottle data exercises both arms (an even count draws nothing more: its placements stay as they
        # were)
        first = int(rng.integers(2)) if self.bottles % 2 else 0
        for i in range(self.bottles):
            lo, hi = SPAWN_Y[(first + i) % 2]
            for _ in range(1000):  # rejection sampling keeps the lying bottles apart
                xy, yaw = np.array([rng.uniform(*SPAWN_X), rng.uniform(lo, hi)]), rng.uniform(0, np.pi)
                ends = axis_ends(xy, yaw)
                if all(segment_distance(*ends, *axis_ends(*other)) > 2 * BOTTLE_RADIUS + 0.015
                       for other in placed):
                    break
            else:
                raise RuntimeError(f"no room for bottle {i} (seed draw exhausted)")
            placed.append((xy, yaw))
            # lying on its side: the capsule axis (z) turned onto world x, then yawed
            q_side = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
            q_yaw = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
            quat = np.empty(4)
            mujoco.mju_mulQuat(quat, q_yaw, q_side)
            set_free_pose(station, f"bottle{i}", [*xy, TABLE_TOP + BOTTLE_RADIUS + 0.001], quat)

    def in_bin(self, station: Station, i: int) -> bool:
        x, y, z = station.data.body(f"bottle{i}").xpos
        hx, hy = BIN_INNER
        return abs(x - BIN_CENTRE[0]) < hx and abs(y - BIN_CENTRE[1]) < hy and z < TABLE_TOP + BIN_HEIGHT

    def rubric(self, station: Station) -> Rubric:
        return Rubric({f"bottle{i} in bin": int(self.in_bin(station, i)) for i in range(self.bottles)}, self.bottles)
