"""DAgger on a station: the collection state machine the operator drives with the pedal.

    waiting ──toggle──▶ policy ◀──toggle──▶ intervention ──end──▶ finished

The arms hold until the first toggle; then the policy runs through the deployment loop. A toggle hands control
to the operator: the leader arms' motion since that moment is mapped onto the followers (the passive-leader
mapping, `abc_core.dagger.leader`), and the next toggle hands back, the operator's last commands pinned as the
policy's next prefix. `mark` flags the intervention in progress (or the last one) as discarded: it stays in the
recording, listed in the episode's metadata. `end` finishes the episode. The whole rollout is recorded with a
per-step intervention flag (interventions.npy), ready to be a DAgger round's dataset."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from abc_core.dagger.intervention import InterventionStateMachine, Mode
from abc_core.dagger.leader import LeaderMapping
from abc_core.robot.deploy import DeployConfig, DeployResult, Infer
from abc_core.robot.rate import Rate
from abc_core.robot.run import deploy_episode
from abc_core.robot.safety import SafetyLimits
from abc_core.robot.sim_nodes import DAGGER_MODE
from abc_core.robot.station import StationRobot


@dataclass
class Collected:
    folder: Path
    result: DeployResult
    intervention_steps: int
    interventions: list[list[int]] = field(default_factory=list)  #: [start, end) steps of each intervention
    discarded: list[list[int]] = field(default_factory=list)  #: those the operator marked


def wait_for_start(robot: StationRobot, timeout_s: float) -> bool:
    """Hold until the pedal's toggle (True) or end (False) is pressed."""
    seen, rate, deadline = robot.presses(), Rate(30), time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rate.sleep()
        now = robot.presses()
        if now["end"] > seen["end"]:
            return False
        if now["toggle"] > seen["toggle"]:
            return True
    raise TimeoutError(f"nobody pressed the pedal's toggle within {timeout_s:.0f} s")


def collect_episode(robot: StationRobot, infer: Infer, out: Path, episode_id: str, task: str, prompt: str,
                    max_steps: int, config: DeployConfig = DeployConfig(), limits: SafetyLimits | None = None,
                    estop=lambda: False, extra: dict | None = None) -> Collected:
    """One collection episode, from the first toggle to `end` (or `max_steps`, or the e-stop)."""
    from abc_core.sim.ik import BimanualIK
    from abc_core.sim.station import Station

    mapping = LeaderMapping(BimanualIK(Station().model))  # the follower arms' kinematics
    machine = InterventionStateMachine()
    seen = robot.presses()
    spans: list[list[int]] = []
    discarded: list[list[int]] = []
    calls = [0]  # the deployment loop asks once per control step

    def mode(name: str) -> None:
        robot.endpoint.publish(DAGGER_MODE, {"mode": name})

    def operator(observation: dict):
        step, calls[0] = calls[0], calls[0] + 1
        now = robot.presses()
        if now["toggle"] > seen["toggle"]:
            seen["toggle"] = now["toggle"]
            machine.press()
            if machine.mode is Mode.TELEOP:
                mapping.start(robot.leader(), observation["state"])
                spans.append([step, step])
            else:
                mapping.stop()
            mode(machine.mode.value)
        if now["mark"] > seen["mark"]:
            seen["mark"] = now["mark"]
            if spans and spans[-1] not in discarded:
                discarded.append(spans[-1])
        if machine.mode is Mode.TELEOP:
            spans[-1][1] = step + 1
            return mapping.step(robot.leader())
        return None

    def teleop_steps(result: DeployResult) -> int:
        return sum(s.phase == "teleop" for s in result.steps)

    mode("policy")
    try:
        folder, result = deploy_episode(
            robot, infer, out, episode_id, task, prompt, max_steps, limits, config,
            estop=lambda: estop() or robot.presses()["estop"] > seen["estop"],
            done=lambda _: robot.presses()["end"] > seen["end"], extra=extra, teleop=operator,
            more=lambda result: {"dagger": {"intervention_steps": teleop_steps(result), "interventions": spans,
                                            "discarded": discarded}})
    finally:
        mode("policy")
    teleop = teleop_steps(result)
    return Collected(folder, result, teleop, spans, discarded)


def collect_episodes(robot: StationRobot, infer: Infer, out: Path, labels: list[str], task: str, prompt: str,
                     max_steps: int, config: DeployConfig = DeployConfig(), estop=lambda: False,
                     before=lambda label: None, start_timeout_s: float = 600.0, extra=lambda label: {}
                     ) -> list[Collected]:
    """One collection episode per label (its id's suffix): `before(label)` sets the scene, then each starts on the
    pedal's toggle; `end` before the start stops collecting."""
    infer(robot.get_observation(), None)  # warm up
    episodes = []
    for label in labels:
        before(label)
        if not wait_for_start(robot, start_timeout_s):
            break
        episodes.append(collect_episode(robot, infer, out, f"dagger-{label}", task, prompt, max_steps, config,
                                        estop=estop, extra=extra(label)))
        if episodes[-1].result.stop_reason == "e-stop":
            break
    return episodes


def collect_on_sim_station(task_spec: str, seeds: list[int], infer: Infer, out: Path, image_size: int = 224,
                           max_seconds: float | None = None, config: DeployConfig = DeployConfig(),
                           leader_style: str = "careful", tty: str = "/dev/tty", estop=lambda: False,
                           on_wait=lambda seed: None, start_timeout_s: float = 600.0) -> list[Collected]:
    """Collection episodes on the simulated station: its leader arms moved by the sim expert in `leader_style`
    once an intervention starts, the keyboard pedal on `tty`; one episode per seed, each started when the
    operator toggles (`on_wait(seed)` is called while it waits)."""
    from abc_core.robot.nodes import launch
    from abc_core.robot.sim_nodes import sim_station
    from abc_core.robot.station import SimStationRobot
    from abc_core.sim.tasks import make_task, parse_task

    name, options = parse_task(task_spec)
    task = make_task(name, **options)
    limit = round(min(task.time_limit_s, max_seconds or float("inf")) * 30)
    with launch(sim_station(task_spec, seeds[0], image_size, leader=leader_style, pedal={"tty": tty})) as station:
        robot = SimStationRobot(station)
        robot.wait_ready()

        def before(label: str) -> None:
            robot.reset(int(label.removeprefix("seed")))
            on_wait(int(label.removeprefix("seed")))

        return collect_episodes(robot, infer, out, [f"seed{s:05d}" for s in seeds], name, task.prompt, limit, config,
                                estop, before, start_timeout_s,
                                lambda label: {"station": "sim", "task_spec": task_spec,
                                               "seed": int(label.removeprefix("seed"))})
