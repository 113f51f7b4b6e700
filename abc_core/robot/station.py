"""A launched station behind the `Robot` protocol the deployment loop drives: the newest arm state and camera images
from the station's nodes, commands published to its arms. The topics are the same on the simulated and the real
station: arms/state, arms/command, camera/<role>."""

from __future__ import annotations

import time

import numpy as np

from abc_core import layout
from abc_core.robot.nodes import Endpoint, Launched
from abc_core.robot.sim_nodes import ARMS_COMMAND, ARMS_STATE, RESET, RUBRIC, camera_topic


class StationFault(RuntimeError):
    """A device stopped publishing: its node died or hangs."""


class StationRobot:
    def __init__(self, station: Launched, client: str = "deploy", stale_s: float = 0.5, extra: tuple[str, ...] = ()):
        self.cameras = {role: camera_topic(role) for role in layout.CAMERA_ROLES}
        self.topics = (ARMS_STATE, *self.cameras.values(), *extra)
        self.endpoint: Endpoint = station.client(client, self.topics)
        self.stale_s = stale_s

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        self.endpoint.wait_for(self.topics, timeout_s)

    def get_observation(self) -> dict:
        self.endpoint.drain()
        latest = self.endpoint.latest
        for topic in self.topics:
            if topic not in latest:
                raise StationFault(f"nothing received on {topic} yet (call wait_ready first)")
            if latest[topic].age_s > self.stale_s:
                raise StationFault(f"{topic} from {latest[topic].node} is {latest[topic].age_s:.2f} s old: the node "
                                   "stopped publishing")
        return {"images": {role: latest[t].data["image"] for role, t in self.cameras.items()},
                "state": np.asarray(latest[ARMS_STATE].data, float)}

    def send_action(self, action14: np.ndarray) -> None:
        self.endpoint.publish(ARMS_COMMAND, np.asarray(action14, np.float64))


class SimStationRobot(StationRobot):
    """The simulated station: also resets the scene to a seed, and reads the task's rubric."""

    def __init__(self, station: Launched, client: str = "deploy", stale_s: float = 0.5):
        super().__init__(station, client, stale_s, extra=(RUBRIC,))

    def reset(self, seed: int, timeout_s: float = 30.0) -> None:
        """A new episode on `seed`; returns once the arms and every camera show it."""
        deadline = time.monotonic() + timeout_s
        sent, last_try = time.time_ns(), 0.0
        while True:
            self.endpoint.drain()
            latest = self.endpoint.latest
            fresh = {t for t in (RUBRIC, *self.cameras.values())
                     if t in latest and latest[t].t_ns > sent and latest[t].data["seed"] == seed}
            if len(fresh) == 1 + len(self.cameras):
                return
            if RUBRIC not in fresh and time.monotonic() - last_try > 1.0:
                # again until the arms show it: a message sent before a subscriber has connected is lost
                self.endpoint.publish(RESET, {"seed": int(seed)})
                last_try = time.monotonic()
            if time.monotonic() > deadline:
                raise StationFault(f"the station did not show seed {seed} within {timeout_s:.0f} s")
            self.endpoint.sub.poll(20)

    @property
    def rubric(self) -> dict:
        return self.endpoint.latest[RUBRIC].data
