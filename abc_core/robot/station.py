"""A launched station behind the `Robot` protocol the deployment loop drives: the newest arm state and camera images
from the station's nodes, commands published to its arms. The simulated and the real station share the topics
(arms/command, camera/<role>, pedal), but for the state: one arms/state from the simulator, arm/<side>/state from
each real arm."""

from __future__ import annotations

import time

import numpy as np

from abc_core import layout
from abc_core.robot.devices import BUTTONS, PEDAL
from abc_core.robot.nodes import Endpoint, Launched
from abc_core.robot.sim_nodes import ARMS_COMMAND, ARMS_STATE, LEADER, RESET, RUBRIC, camera_topic
from abc_core.sim.station import SIDES


class StationFault(RuntimeError):
    """A device stopped publishing: its node died or hangs."""


class StationRobot:
    """The arms' state from arms/state (the simulated station) or from each arm's arm/<side>/state (a real one);
    the pedal's presses where the station has one."""

    def __init__(self, station: Launched, client: str = "deploy", stale_s: float = 0.5, extra: tuple[str, ...] = ()):
        published = {t for node in station.spec.nodes for t in node.publishes}
        self.cameras = {role: camera_topic(role) for role in layout.CAMERA_ROLES}
        self.state_topics = (ARMS_STATE,) if ARMS_STATE in published else tuple(f"arm/{s}/state" for s in SIDES)
        self.pedal = PEDAL if PEDAL in published else None
        sides = tuple(f"leader/{s}/joints" for s in SIDES)
        self.leader_topics = (LEADER,) if LEADER in published else sides if set(sides) <= published else ()
        self.topics = (*self.state_topics, *self.cameras.values(), *([self.pedal] if self.pedal else []),
                       *self.leader_topics, *extra)
        self.endpoint: Endpoint = station.client(client, self.topics)
        self.stale_s = stale_s

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        self.endpoint.wait_for(self.topics, timeout_s)

    def get_observation(self) -> dict:
        """The newest of every topic. After a pause the sockets hold a few old messages (their high-water marks drop
        the newer ones), so an old message is drained away for up to `stale_s` before it counts as a fault."""
        latest, deadline = self.endpoint.latest, time.monotonic() + self.stale_s
        while True:
            self.endpoint.drain()
            missing = [t for t in self.topics if t not in latest]
            if missing:
                raise StationFault(f"nothing received on {', '.join(missing)} yet (call wait_ready first)")
            stale = [t for t in self.topics if latest[t].age_s > self.stale_s]
            if not stale:
                break
            if time.monotonic() > deadline:
                raise StationFault(f"{stale[0]} from {latest[stale[0]].node} is {latest[stale[0]].age_s:.2f} s old: "
                                   "the node stopped publishing")
            self.endpoint.sub.poll(5)
        return {"images": {role: latest[t].data["image"] for role, t in self.cameras.items()},
                "state": np.concatenate([np.asarray(latest[t].data, float) for t in self.state_topics])}

    def leader(self) -> np.ndarray:
        """The leader arms' 14-D joints."""
        if not self.leader_topics:
            raise StationFault("this station has no leader arms (a DAgger collection needs both)")
        self.endpoint.drain()
        return np.concatenate([np.asarray(self.endpoint.latest[t].data, float) for t in self.leader_topics])

    def presses(self) -> dict[str, int]:
        """Each pedal button's presses so far (zeros without a pedal)."""
        self.endpoint.drain()
        message = self.endpoint.latest.get(self.pedal) if self.pedal else None
        return dict.fromkeys(BUTTONS, 0) | (message.data["counts"] if message else {})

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
