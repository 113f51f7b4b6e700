"""One deployed episode on a station, recorded in the recorder format: the policy behind the protocol (a server's
URL) or loaded here (a checkpoint), the deployment loop and its safety layer, the recording thread."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from abc_core.eval.runner import Robot
from abc_core.robot.deploy import DeployConfig, Deployment, DeployResult, Infer
from abc_core.robot.recording import BackgroundRecorder
from abc_core.robot.safety import SafetyFilter, SafetyLimits


def holding_environment(send) -> Infer:
    """An `Infer` from `send(message) -> reply` (a server's protocol) that sends back the reply's "environment"
    (where a start-holding policy estimated the objects, environment_at start) with every later observation of
    the episode; an episode's first call is the one without a prefix."""
    held = {}

    def infer(observation: dict, prefix: np.ndarray | None) -> np.ndarray:
        message = dict(observation)
        if prefix is None:
            held.clear()
        else:
            message["action_prefix"] = prefix.astype(np.float32)
            message["prefix_length"] = len(prefix)
        message.update(held)
        reply = send(message)
        if "environment" in reply:
            held["environment"] = reply["environment"]
        return np.asarray(reply["actions"], np.float64)

    return infer


def remote_policy(url: str, prompt: str, api_key: str | None = None, timeout: float = 2.0) -> tuple[Infer, dict]:
    """A policy server as an `Infer`, and its metadata."""
    from abc_core.robot.client import PolicyClient

    client = PolicyClient(url, api_key, timeout)
    return holding_environment(lambda message: client.infer({**message, "prompt": prompt})), client.metadata


def local_policy(checkpoint: Path, prompt: str, device: str = "cpu") -> tuple[Infer, dict]:
    """A checkpoint loaded in this process as an `Infer` (what the server would run), and its metadata."""
    from abc_core.robot.policy_server import ServedPolicy

    served = ServedPolicy(Path(checkpoint), prompt=prompt, device=device)
    return holding_environment(served.infer), served.metadata()


@dataclass
class Episode:
    folder: Path
    result: DeployResult
    score: int | None = None
    max_score: int | None = None
    strict_success: bool | None = None
    items: dict | None = None  #: the sim rubric's points per item, where a simulator scored it


def summary(result: DeployResult) -> dict:
    lat = np.array(result.latencies) * 1000 if result.latencies else np.zeros(1)
    return {"stop_reason": result.stop_reason, "steps": len(result.steps), "policy_steps": result.policy_steps,
            "chunks": result.chunks, "latency_ms_p50": float(np.percentile(lat, 50)),
            "latency_ms_p95": float(np.percentile(lat, 95)), "prefix_max": max(result.prefixes, default=0),
            "clamped_steps": result.clamped, "missed_ticks": result.missed_ticks}


def deploy_episode(robot: Robot, infer: Infer, out: Path, episode_id: str, task: str, prompt: str, max_steps: int,
                   limits: SafetyLimits | None = None, config: DeployConfig = DeployConfig(), estop=lambda: False,
                   done=None, operator_id: str | None = None, extra: dict | None = None, teleop=None,
                   more=lambda result: {}) -> tuple[Path, DeployResult]:
    """Run and record one episode; returns its folder and what happened. With `teleop` (DAgger, see
    `Deployment.run`) the recording has its per-step intervention flags; `more(result)` adds metadata."""
    recorder = BackgroundRecorder(out, episode_id, task)
    deployment = Deployment(robot, infer, SafetyFilter(limits or SafetyLimits.yam()), config)
    try:
        result = deployment.run(max_steps, estop, done, lambda s: recorder.add(
            s.images, s.state, s.command, intervention=s.phase == "teleop", time_s=s.t), teleop)
    except BaseException:
        recorder.abort()
        raise
    folder = recorder.finish(prompt=prompt, operator_id=operator_id, collected_at=datetime.now(UTC),
                             with_interventions=teleop is not None,
                             extra={"deployment": {**summary(result), **(extra or {})}, **more(result)})
    return folder, result


def run_sim_station(task_spec: str, seeds: list[int], infer: Infer, out: Path, episode_prefix: str,
                    image_size: int = 224, max_seconds: float | None = None, config: DeployConfig = DeployConfig(),
                    estop=lambda: False, extra: dict | None = None) -> list[Episode]:
    """Deployed episodes on the simulated station, its nodes launched over ZMQ on 127.0.0.1: one per seed (the
    scene reset to it), ended by the task's rubric at strict success or by its time limit; each episode's score
    is kept with its recording."""
    from abc_core.robot.nodes import launch
    from abc_core.robot.sim_nodes import sim_station
    from abc_core.robot.station import SimStationRobot
    from abc_core.sim.tasks import make_task, parse_task

    name, options = parse_task(task_spec)
    task = make_task(name, **options)
    limit = round(min(task.time_limit_s, max_seconds or float("inf")) * 30)
    episodes = []
    with launch(sim_station(task_spec, seeds[0], image_size)) as station:
        robot = SimStationRobot(station)
        robot.wait_ready()
        infer(robot.get_observation(), None)  # warm up (first-call allocations, compilation) before any clock runs
        for seed in seeds:
            robot.reset(seed)
            folder, result = deploy_episode(
                robot, infer, out, f"{episode_prefix}-seed{seed:05d}", name, task.prompt, limit, config=config,
                estop=estop, done=lambda _: robot.rubric["strict_success"],
                extra={"station": "sim", "task_spec": task_spec, "seed": seed, **(extra or {})})
            r = robot.rubric
            episodes.append(Episode(folder, result, r["score"], r["max_score"], r["strict_success"], r["items"]))
            if estop():
                break
    return episodes


def run_station(spec, episodes: int, infer: Infer, out: Path, episode_prefix: str, task: str, prompt: str,
                max_seconds: float, config: DeployConfig = DeployConfig(), estop=lambda: False,
                between=lambda episode: None, extra: dict | None = None) -> list[Episode]:
    """Deployed episodes on a station from its `StationSpec` (a real one: the operator resets the scene
    `between` episodes and scores them afterwards); the pedal's e-stop button stops an episode like `estop`."""
    from abc_core.robot.nodes import launch
    from abc_core.robot.station import StationRobot

    done = []
    with launch(spec) as station:
        robot = StationRobot(station)
        robot.wait_ready()
        infer(robot.get_observation(), None)  # warm up
        for i in range(episodes):
            if i:
                between(i)
            pressed = robot.presses()["estop"]
            folder, result = deploy_episode(
                robot, infer, out, f"{episode_prefix}-{i:03d}", task, prompt, round(max_seconds * 30), config=config,
                estop=lambda p=pressed: estop() or robot.presses()["estop"] > p,
                extra={"station": spec.name, **(extra or {})})
            done.append(Episode(folder, result))
            if result.stop_reason == "e-stop":
                break
    return done
