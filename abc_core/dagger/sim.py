"""A DAgger rollout in simulation, unattended: the policy runs; the scripted expert watches and takes over through a
simulated passive leader arm whose poses go through the same delta + IK mapping a human's would; the whole
rollout is recorded, policy and intervention segments alike, with a per-step intervention flag.

When the expert takes over (`TeleopTrigger`):
- progress stalls: the rubric score has not risen for `stall_s` seconds of policy control (by default the task's
  own `SimTask.stall_s`, longer than its experts ever wait between two gains),
- the policy misses a grasp, on tasks that set `SimTask.miss_s` (bottles: 1 s): a hand it closed holds nothing
  `miss_s` seconds later, still closed (a fumble opened again sooner is left alone). On bottles, from the 35 %
  checkpoint, a round taking over on a miss at 1 s scored 45 % over 80 seeds and its replicate 31 %, one on the
  stall alone 38 % over 40; training without rollouts 46 % over 80 (README),
- where asked (`push_m`), the policy pushes an object: one has slid more than `push_m` in the table's plane,
  without being lifted, since the policy took control or last raised the score. This takes over before the push
  has gone far, so the segment starts about where the object lay (a head that holds the objects' starting poses
  is told nearly the truth). Off by default: at 1.5 cm on bottles a round did worse than without (README), or
- the policy leaves the expert's path: a commanded tool point outside the region the expert's own motions stay
  in (`PATH_BOX`, the table area from just above its surface to 0.45 m) for `stray_s` seconds.
It hands back at the first phase change after it raised the score (it fixed what was stuck), or when its
demonstration ends; the last executed intervention actions become the policy's RTC prefix."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import mujoco
import numpy as np

from abc_core import layout
from abc_core.dagger.intervention import InterventionStateMachine, Mode
from abc_core.dagger.leader import LeaderMapping, SimulatedLeader
from abc_core.eval.runner import ChunkingPolicy
from abc_core.formats.recorder import EpisodeRecorder
from abc_core.sim.demos import segments
from abc_core.sim.env import SimEnv
from abc_core.sim.experts import STYLES, Driver, expert_for, style
from abc_core.sim.experts.base import GRIP
from abc_core.sim.ik import BimanualIK
from abc_core.sim.station import CENTRE_Y, SIDES
from abc_core.sim.tasks.base import touching_pads

PATH_BOX = ((0.05, 0.70), (CENTRE_Y - 0.55, CENTRE_Y + 0.55), (-0.005, 0.45))  # x, y, z bounds of the tool points


@dataclass(frozen=True)
class TeleopTrigger:
    stall_s: float | None = None  #: None: the task's `stall_s`
    stray_s: float = 0.5
    push_m: float | None = None  #: None: never on a push
    lift_m: float = 0.02  #: an object that rose this much is held, not pushed
    miss_s: float | None = None  #: None: the task's `miss_s`; 0: never on a missed grasp


def objects(observation: dict) -> np.ndarray:
    """(objects, 3): the free objects' positions, from the recorded environment state."""
    return observation["environment_state"].reshape(-1, layout.OBJECT_POSE)[:, :3]


def pushed(rest: np.ndarray, now: np.ndarray, push_m: float | None, lift_m: float) -> bool:
    """Has an object slid more than `push_m` from `rest` in the table's plane, while it rose less than `lift_m`?"""
    if not push_m:
        return False
    slid = np.linalg.norm(now[:, :2] - rest[:, :2], axis=1) > push_m
    return bool(np.any(slid & (now[:, 2] - rest[:, 2] < lift_m)))


class MissedGrasp:
    """Watches the policy's gripper commands for a grasp that closed on nothing: a hand commanded shut (< 0.2) that,
    `miss_s` later and not opened again (>= 0.5) in between, has no free object between its pads."""

    def __init__(self, station, miss_s: float | None):
        model = station.model
        self.station = station
        self.bodies = [model.body(model.jnt_bodyid[j]).name
                       for j in np.flatnonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)]
        self.wait = round(miss_s * layout.FPS) if miss_s else None
        self.closed_at: dict[str, int] = {}

    def __call__(self, step: int, action: np.ndarray, before: np.ndarray) -> bool:
        """Has a grasp been missed, given the command at `step` and the one executed before it?"""
        if self.wait is None:
            return False
        missed = False
        for side, i in GRIP.items():
            if action[i] < 0.2 <= before[i]:
                self.closed_at[side] = step
            elif action[i] >= 0.5:
                self.closed_at.pop(side, None)
            if self.closed_at.get(side) == step - self.wait:
                missed = missed or not any(touching_pads(self.station, b, (side,)) for b in self.bodies)
        return missed

    def reset(self) -> None:
        """The expert took over: no grasp of the policy's is pending."""
        self.closed_at.clear()


@dataclass
class RolloutStats:
    folder: Path
    steps: int
    intervention_steps: int
    interventions: int
    score: int
    max_score: int
    strict_success: bool
    transitions: list = field(default_factory=list)
    recording_s: float = 0.0  #: encoding and writing the episode (the rest of the rollout is sim and policy)


def off_path(ik: BimanualIK, action14: np.ndarray) -> bool:
    for side in SIDES:
        p = ik.tcp_pose(action14, side).translation()
        if any(not lo <= v <= hi for v, (lo, hi) in zip(p, PATH_BOX, strict=True)):
            return True
    return False


def dagger_rollout(env: SimEnv, runner: ChunkingPolicy, seed: int, out: Path, episode_id: str,
                   expert_style: str = "careful", trigger: TeleopTrigger = TeleopTrigger()) -> RolloutStats:
    """Run one episode under the policy with the expert watching, and record all of it to `out`."""
    obs = env.reset(seed)
    runner.reset()
    ik = BimanualIK(env.station.model)
    machine = InterventionStateMachine(prefix=runner.prefix)
    mapping, leader = LeaderMapping(ik), SimulatedLeader(ik)
    rng = np.random.default_rng(seed)
    expert = None
    labels: list[str] = []
    best, last_gain, strayed, scored_at_takeover, raised = 0, 0, 0, 0, False
    info, label, recording = None, "", 0.0
    rest = objects(obs)  # where the objects lay when the policy took (back) control or last raised the score
    limit = round(env.task.time_limit_s * layout.FPS)
    stall = (trigger.stall_s or env.task.stall_s) * layout.FPS
    miss_s = env.task.miss_s if trigger.miss_s is None else trigger.miss_s
    missed, executed = MissedGrasp(env.station, miss_s), obs["state"]
    with EpisodeRecorder(out, episode_id, env.task.name) as recorder:
        for step in range(limit):
            if machine.mode is Mode.POLICY:
                action = runner.act(obs)
                strayed = strayed + 1 if off_path(ik, action) else 0
                stalled = step - last_gain > stall
                shoved = pushed(rest, objects(obs), trigger.push_m, trigger.lift_m)
                if missed(step, action, executed) or stalled or shoved or strayed > trigger.stray_s * layout.FPS:
                    missed.reset()
                    machine.press()
                    driver = Driver(env.station, style(expert_style), rng, start=obs["state"])
                    expert = expert_for(env.task.name)(env.task, driver)
                    mapping.start(leader.grab(obs["state"]), obs["state"])
                    scored_at_takeover, raised, strayed = best, False, 0
            if machine.mode is Mode.TELEOP:
                planned = next(expert, None)
                previous = label
                if planned is not None:
                    wanted, label = planned
                    action = mapping.step(leader.move(wanted))
                if planned is None or (raised and label != previous):
                    mapping.stop()
                    runner.handoff(machine.press().prefix)
                    last_gain, label, rest = step, "", objects(obs)
                    action = runner.act(obs)
            teleop, executed = machine.executed(action), action.copy()
            t0 = time.perf_counter()
            recorder.add(obs["images"], obs["state"], action, teleop, obs["environment_state"])
            recording += time.perf_counter() - t0
            labels.append(label if teleop else "")
            obs, info = env.step(action)
            if info.rubric.score > best:
                best, last_gain, rest = info.rubric.score, step, objects(obs)
                raised = raised or (teleop and best > scored_at_takeover)
            if info.done:
                break
        t0 = time.perf_counter()
        spans = [s for s in segments(labels) if s.label]
        flags = np.array(recorder.interventions)
        folder = recorder.finish(
            prompt=env.task.prompt, operator_id=STYLES[expert_style].operator_id, collected_at=datetime.now(UTC),
            subtasks=spans, with_interventions=True,
            extra={"dagger": {"seed": seed, "score": info.rubric.score, "max_score": info.rubric.max_score,
                              "intervention_steps": int(flags.sum())}})
    recording += time.perf_counter() - t0
    return RolloutStats(folder, len(flags), int(flags.sum()), sum(t.to is Mode.TELEOP for t in machine.transitions),
                        info.rubric.score, info.rubric.max_score, info.rubric.strict_success, machine.transitions,
                        recording)

