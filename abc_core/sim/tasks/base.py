"""What every sim task provides: objects added to the station's spec, seeded placement, a rubric."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, SIDES, Station, StationConfig, build_spec


@dataclass(frozen=True)
class Rubric:
    """A scored state: points per rubric item, and what the ABC paper reports from them."""

    items: dict[str, int]
    max_score: int

    @property
    def score(self) -> int:
        return sum(self.items.values())

    @property
    def progress(self) -> float:
        return self.score / self.max_score

    @property
    def strict_success(self) -> bool:
        return self.score == self.max_score


class SimTask(ABC):
    name: str
    prompt: str
    time_limit_s: float
    category: str  #: the catalog's task category (catalog/migrations/0005_taxonomy.sql)
    #: how long a sim DAgger rollout lets the policy go without raising the rubric score before the scripted
    #: expert takes over: longer than the experts' own longest wait between two gains, or the expert would take
    #: over from a policy that is doing what they do
    stall_s: float
    #: where every grasp is of a free object, a sim DAgger rollout's expert takes over when a hand the policy closed
    #: still holds none this long (s) after; None where a hand closes on other things (a handle, a fixed part)
    miss_s: float | None = None

    @abstractmethod
    def add_objects(self, spec: mujoco.MjSpec) -> None:
        """Add this task's bodies (each with a free joint where it can move) to the station's spec."""

    @abstractmethod
    def place(self, station: Station, rng: np.random.Generator) -> None:
        """Put the objects at their randomized start poses."""

    @abstractmethod
    def rubric(self, station: Station) -> Rubric:
        """Score the episode so far (the current state, plus any events latched by `observe`)."""

    def observe(self, station: Station) -> None:  # noqa: B027 - an optional hook
        """Called after every control step. Tasks whose rubric items are events that a later state no longer
        shows (a mug grasped, a plate picked up) latch them here and clear them in `clear`."""

    def clear(self) -> None:  # noqa: B027 - an optional hook
        """Forget latched events; called by `reset`."""

    def make_station(self, config: StationConfig = StationConfig()) -> Station:
        spec = build_spec(config)
        self.add_objects(spec)
        return Station(config, spec)

    def reset(self, station: Station, seed: int, joints14: np.ndarray | None = None) -> None:
        station.reset(joints14)
        self.clear()
        self.place(station, np.random.default_rng(seed))
        mujoco.mj_forward(station.model, station.data)


def set_free_pose(station: Station, joint: str, pos, quat=(1, 0, 0, 0)) -> None:
    adr = station.model.joint(joint).qposadr[0]
    station.data.qpos[adr: adr + 7] = [*pos, *quat]
    vadr = station.model.joint(joint).dofadr[0]
    station.data.qvel[vadr: vadr + 6] = 0


AT_REST = (0.02, 0.3)  #: linear (m/s) and angular (rad/s) speed under which a free body has come to rest


def at_rest(station: Station, joint: str, limits: tuple[float, float] = AT_REST) -> bool:
    """Whether the body on free joint `joint` moves slower than `limits` (linear, angular)."""
    v = station.model.joint(joint).dofadr[0]
    speed = station.data.qvel[v: v + 6]  # a free joint's linear then angular velocity
    return bool(np.linalg.norm(speed[:3]) < limits[0] and np.linalg.norm(speed[3:]) < limits[1])


def ring(body: mujoco.MjsBody, radius: float, height: float, wall: float, z0: float, rgba, mass: float = 0.0,
         segments: int = 16, **surface) -> None:
    """A vertical wall of `segments` boxes round the body's z axis, `radius` outside, from z0 up `height`; `mass`
    (if any) shared among them."""
    middle = radius - wall / 2
    half_width = middle * np.tan(np.pi / segments) + 0.0005  # a hair of overlap closes the ring
    for k in range(segments):
        a = 2 * np.pi * k / segments
        geom = body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[wall / 2, half_width, height / 2], rgba=rgba,
                             pos=[middle * np.cos(a), middle * np.sin(a), z0 + height / 2],
                             quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], **surface)
        if mass:
            geom.mass = mass / segments


def touching_pads(station: Station, body: str, sides=SIDES) -> bool:
    """Whether any grip pad of `sides` is in contact with `body`."""
    model, data = station.model, station.data
    target = model.body(body).id
    pads = {model.geom(f"{side}_{finger}_pad").id for side in sides for finger in ("tip_left", "tip_right")}
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        if (g1 in pads and model.geom_bodyid[g2] == target) or (g2 in pads and model.geom_bodyid[g1] == target):
            return True
    return False


def spaced_spot(rng: np.random.Generator, side: str, x_range, off_centre, placed: list[np.ndarray], spacing: float,
                what: str) -> np.ndarray:
    """A spot (x, y) on `side`'s half of the table: x in `x_range`, y at a distance in `off_centre` from the
    table's centre line; drawn again until it is at least `spacing` from every spot in `placed`."""
    out = 1 if side == SIDES[0] else -1
    for _ in range(1000):
        xy = np.array([rng.uniform(*x_range), CENTRE_Y + out * rng.uniform(*off_centre)])
        if all(np.linalg.norm(xy - other) > spacing for other in placed):
            return xy
    raise RuntimeError(f"no room for {what} (seed draw exhausted)")
