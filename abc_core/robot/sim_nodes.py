"""Simulated stand-ins for the station's devices, so a whole station runs on one machine over real sockets: the
arms (MuJoCo physics of a task's scene in real time at 30 Hz), one node per rendered camera (each with its own
copy of the scene, posed from the arms node's published qpos), and leader arms that the sim expert moves when an
intervention starts, as a human would move the GELLO leaders.

Topics: arms/command (14,) in; arms/state (14,), sim/qpos {"seed", "qpos"}, sim/rubric {"seed", "score",
"max_score", "progress", "strict_success", "items", "time_s"} out; sim/reset {"seed"} in (a new episode);
camera/<role> {"image": (S, S, 3) uint8, "seed"} out; leader/joints (14,) out, dagger/mode {"mode"} in (from the
collection loop: "teleop" while an operator is in control)."""

from __future__ import annotations

import time

import numpy as np

from abc_core import layout
from abc_core.robot.nodes import Node, NodeSpec, StationSpec

ARMS_STATE, ARMS_COMMAND = "arms/state", "arms/command"
QPOS, RUBRIC, RESET = "sim/qpos", "sim/rubric", "sim/reset"
LEADER, DAGGER_MODE = "leader/joints", "dagger/mode"


def camera_topic(role: str) -> str:
    return f"camera/{role}"


def sim_station(task_spec: str, seed: int, image_size: int = layout.IMAGE_SIZE, rate_hz: float = layout.FPS,
                leader: str | None = None, pedal: dict | None = None) -> StationSpec:
    """The simulated YAM station for a task: arms and three cameras, and the deployment loop as the client that
    sends commands and resets; for DAgger, leader arms the sim expert moves in the `leader` style, and a
    keyboard pedal (`pedal`: its options, e.g. {"tty": ...})."""
    common = {"task": task_spec, "seed": seed, "image_size": image_size}
    nodes = [NodeSpec("arms", "sim-arms", rate_hz, (ARMS_STATE, QPOS, RUBRIC), (ARMS_COMMAND, RESET), common)]
    nodes += [NodeSpec(f"camera-{role}", "sim-camera", rate_hz, (camera_topic(role),), (QPOS,),
                       {**common, "role": role}) for role in layout.CAMERA_ROLES]
    if leader:
        nodes.append(NodeSpec("leader", "sim-leader", rate_hz, (LEADER,), (QPOS, ARMS_STATE, DAGGER_MODE),
                              {**common, "style": leader}))
    if pedal is not None:
        nodes.append(NodeSpec("pedal", "keyboard-pedal", 60.0, ("pedal",), (), pedal))
    return StationSpec("sim", tuple(nodes), {"deploy": (ARMS_COMMAND, RESET, *((DAGGER_MODE,) if leader else ()))})


def _env(options: dict, render: bool):
    from abc_core.sim.env import make_env
    from abc_core.sim.tasks import parse_task

    name, task_options = parse_task(options["task"])
    return make_env(name, int(options["seed"]), "fast", int(options.get("image_size", layout.IMAGE_SIZE)), render,
                    **task_options)


class SimArmsNode(Node):
    """Physics in real time: each tick applies the newest command (or holds the last) for one 30 Hz step."""

    def setup(self) -> None:
        self.env = _env(self.options, render=False)
        self.reset_request = None
        self._reset(int(self.options["seed"]))

    def _reset(self, seed: int) -> None:
        from abc_core.sim.station import HOME

        self.seed, self.reset_ns = seed, time.time_ns()
        self.env.reset(seed)
        self.command, self.info = HOME.copy(), None
        self._publish()

    def _publish(self) -> None:
        station, info = self.env.station, self.info
        self.publish(ARMS_STATE, station.state())
        self.publish(QPOS, {"seed": self.seed, "qpos": station.data.qpos.copy()})
        r = info.rubric if info is not None else None
        self.publish(RUBRIC, {"seed": self.seed, "score": r.score if r else 0, "max_score": r.max_score if r else 0,
                              "progress": r.progress if r else 0.0, "strict_success": bool(r and r.strict_success),
                              "items": dict(r.items) if r else {}, "time_s": info.time_s if info else 0.0})

    def tick(self) -> None:
        reset = self.latest.get(RESET)
        if reset is not None and (reset.node, reset.t_ns) != self.reset_request:  # a new episode
            self.reset_request = (reset.node, reset.t_ns)
            self._reset(int(reset.data["seed"]))
            return
        command = self.latest.get(ARMS_COMMAND)
        if command is not None and command.t_ns > self.reset_ns:  # none left over from the last episode
            self.command = np.asarray(command.data, float)
        self.info = self.env.advance(self.command)
        self._publish()

    def close(self) -> None:
        self.env.close()


class SimCameraNode(Node):
    """One camera: its own copy of the scene, posed from the newest sim/qpos and rendered at each tick."""

    def setup(self) -> None:
        self.env = _env(self.options, render=True)
        self.role, self.seed = self.options["role"], int(self.options["seed"])
        self.env.reset(self.seed)
        self.topic, self.rendered_seq = camera_topic(self.role), None

    def tick(self) -> None:
        pose = self.latest.get(QPOS)
        if pose is None or pose.seq == self.rendered_seq:
            return  # nothing new to show
        if pose.data["seed"] != self.seed:
            self.seed = int(pose.data["seed"])
            self.env.reset(self.seed)
        station = self.env.station
        station.show(pose.data["qpos"])
        self.publish(self.topic, {"image": station.render((self.role,))[self.role], "seed": self.seed})
        self.rendered_seq = pose.seq

    def close(self) -> None:
        self.env.close()


class SimLeaderNode(Node):
    """Leader arms moved by the sim expert: when an intervention starts (dagger/mode turns "teleop"), they are
    grabbed in the follower's pose and then moved by the tool motion the expert, planning on this node's copy of
    the scene (posed from sim/qpos), wants the follower to make; the collection loop maps them onto the follower
    as it maps GELLO leaders. Between interventions they stay where they were left."""

    def setup(self) -> None:
        from abc_core.dagger.leader import SimulatedLeader
        from abc_core.sim.ik import BimanualIK
        from abc_core.sim.station import HOME

        self.env = _env(self.options, render=False)
        self.seed = int(self.options["seed"])
        self.env.reset(self.seed)
        self.leader = SimulatedLeader(BimanualIK(self.env.station.model))
        self.joints, self.expert, self.intervention = HOME.copy(), None, None

    def tick(self) -> None:
        from abc_core.sim.experts import Driver, expert_for, style

        pose, mode, state = (self.latest.get(t) for t in (QPOS, DAGGER_MODE, ARMS_STATE))
        if pose is not None:
            if pose.data["seed"] != self.seed:
                self.seed = int(pose.data["seed"])
                self.env.reset(self.seed)
            self.env.station.show(pose.data["qpos"])
        teleop = mode is not None and mode.data["mode"] == "teleop" and state is not None
        if teleop and self.intervention != mode.t_ns:  # a new intervention: grab the leaders
            self.intervention = mode.t_ns
            follower = np.asarray(state.data, float)
            driver = Driver(self.env.station, style(self.options["style"]), np.random.default_rng(self.seed),
                            start=follower)
            self.expert = expert_for(self.env.task.name)(self.env.task, driver)
            self.joints = self.leader.grab(follower)
        if teleop and self.expert is not None:
            planned = next(self.expert, None)
            if planned is not None:
                self.joints = self.leader.move(planned[0])
        elif not teleop:
            self.expert = None
        self.publish(LEADER, self.joints)

    def close(self) -> None:
        self.env.close()
