"""Asynchronous chunked execution at 30 Hz, the way a policy runs on hardware: the robot keeps executing the
current chunk while the next one is computed in a background thread, and the actions it executes meanwhile are
sent as that chunk's prefix (inference-time RTC), so the new chunk continues from them. The prefix is as long as
inference takes: ⌈latency × 30⌉ + 1 steps, from the latencies measured so far in the episode.

Every command goes through the `SafetyFilter`. If the policy fails (its server died, refused, or nothing arrived
for `deadline_s`), or the e-stop is pressed, the arms hold their last command for `hold_s` and then move home at
the speed limit (after an e-stop they only hold); the reason is in the result, and nothing jumps."""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from abc_core import layout
from abc_core.eval.runner import Robot
from abc_core.robot.rate import Rate
from abc_core.robot.safety import SafetyFilter

#: the policy: (observation, prefix (d, 14) absolute or None) -> a chunk (chunk, 14) of absolute joint targets
#: whose first d rows are the prefix
Infer = Callable[[dict, np.ndarray | None], np.ndarray]


@dataclass(frozen=True)
class DeployConfig:
    horizon: int = 8  #: new actions executed from each chunk, after its prefix, before the next is asked for
    min_prefix: int = 1
    deadline_s: float = 1.0  #: no action to execute for this long: the policy is lost
    first_deadline_s: float = 30.0  #: the same for the first chunk (a cold server compiles, loads, warms up)
    hold_s: float = 1.0  #: after a loss, hold this long before going home
    home_s: float = 10.0  #: at most this long going home
    go_home: bool = True  #: after a loss, go home (else stay holding)
    fps: float = layout.FPS


@dataclass
class Step:
    """One executed control step."""

    t: float  #: seconds since the episode's first step
    state: np.ndarray  #: measured before the command
    command: np.ndarray  #: what was sent, after the safety filter
    #: "policy", "teleop" (an operator's), "waiting" (no action yet: holding), "hold" or "home" (after a stop)
    phase: str
    late: float  #: how late this tick came (s)
    images: dict | None = None


@dataclass
class DeployResult:
    steps: list[Step] = field(default_factory=list)
    stop_reason: str = "time limit"
    chunks: int = 0
    latencies: list[float] = field(default_factory=list)  #: seconds per chunk, request to answer
    prefixes: list[int] = field(default_factory=list)  #: prefix length sent with each chunk
    clamped: int = 0  #: steps where the speed clamp cut a target short
    missed_ticks: int = 0

    @property
    def policy_steps(self) -> int:
        return sum(s.phase == "policy" for s in self.steps)

    @property
    def duration_s(self) -> float:
        """The episode's length until it stopped (the hold and the way home after a stop not counted)."""
        return sum(s.phase in ("policy", "teleop", "waiting") for s in self.steps) / layout.FPS


class Deployment:
    """Runs `infer` on `robot` through `safety`; one `run` per episode."""

    def __init__(self, robot: Robot, infer: Infer, safety: SafetyFilter, config: DeployConfig = DeployConfig(),
                 chunk: int = layout.CHUNK):
        if config.min_prefix < 0 or config.horizon < 1 or config.min_prefix + config.horizon > chunk:
            raise ValueError(f"min_prefix {config.min_prefix} and horizon {config.horizon} must fit a {chunk}-step "
                             f"chunk")
        self.robot, self.infer, self.safety, self.config, self.chunk = robot, infer, safety, config, chunk

    def prefix_length(self, latencies: list[float]) -> int:
        """Steps the robot executes while the next chunk is computed: ⌈latency × fps⌉ + 1 for the slowest of the
        last few chunks (at least min_prefix, at most what leaves the horizon room in the chunk)."""
        if not latencies:
            return self.config.min_prefix
        need = math.ceil(max(latencies[-5:]) * self.config.fps) + 1
        return int(np.clip(need, self.config.min_prefix, self.chunk - self.config.horizon))

    def run(self, max_steps: int, estop: Callable[[], bool] = lambda: False,
            done: Callable[[Step], bool] | None = None, record: Callable[[Step], None] | None = None,
            teleop: Callable[[dict], np.ndarray | None] | None = None) -> DeployResult:
        """Up to `max_steps` control steps of the policy; `done(step)` returning True ends the episode (a rubric's
        success, an operator's button). Then, after a loss, the hold and the way home. `record(step)` sees every
        step, the hold and the way home included, with the images observed before its command (`Step.images`,
        dropped from the result afterwards). `teleop(observation)` (DAgger) returns the operator's target while
        they are in control, else None: their steps are executed instead of the policy's (phase "teleop"), and
        when they hand back, the policy's next chunk continues from the last of them, pinned as its prefix."""
        cfg, result = self.config, DeployResult()
        keep_images = record is not None
        observation = self.robot.get_observation()
        self.safety.start(observation["state"])
        queue: deque[np.ndarray] = deque()
        pending: Future | None = None
        launched = (0, 0, 0.0, False)  # step, prefix length, time of the request, prefix already executed
        operated: deque[np.ndarray] = deque(maxlen=self.chunk - cfg.horizon)  # the operator's last commands
        was_teleop = False
        rate, t0 = Rate(cfg.fps), time.perf_counter()
        idle_since = 0.0
        pool = ThreadPoolExecutor(1, thread_name_prefix="policy")
        step = 0

        def ask(observation: dict, images: dict | None, prefix: list, executed: bool) -> tuple[Future, tuple]:
            """Request the next chunk in the background, `prefix` pinned (executing now, or `executed` already)."""
            view = {"images": images if images is not None else dict(observation["images"]),
                    "state": np.asarray(observation["state"], float)}
            result.prefixes.append(len(prefix))
            future = pool.submit(self.infer, view, np.stack(prefix) if prefix else None)
            return future, (step, len(prefix), time.perf_counter() - t0, executed)
        try:
            while step < max_steps:
                late = rate.sleep() if step else 0.0
                now = time.perf_counter() - t0
                if estop():
                    result.stop_reason = "e-stop"
                    break
                observation = self.robot.get_observation()
                images = dict(observation["images"]) if keep_images or pending is None else None
                target = teleop(observation) if teleop is not None else None
                if target is not None:  # the operator is in control: nothing the policy planned is executed
                    command, phase, idle_since = self.safety(target), "teleop", now
                    operated.append(command)
                    queue.clear()
                    pending, was_teleop = None, True  # a chunk still being computed is dropped when it comes
                else:
                    if was_teleop:  # handed back: the next chunk continues from the operator's last commands
                        d = min(len(operated), self.prefix_length(result.latencies))
                        pending, launched = ask(observation, images, list(operated)[len(operated) - d:], True)
                        operated.clear()
                        was_teleop = False
                    if pending is not None and pending.done():
                        try:
                            chunk = np.asarray(pending.result(), float)
                        except Exception as exc:  # the server died, refused, or missed its deadline
                            result.stop_reason = f"policy lost: {exc}"
                            break
                        if chunk.shape != (self.chunk, layout.DIM):
                            result.stop_reason = f"policy lost: a chunk of shape {chunk.shape}, expected " \
                                                 f"({self.chunk}, {layout.DIM})"
                            break
                        if launched[3]:  # the prefix was the operator's, already executed: go on after it
                            queue = deque(chunk[launched[1]: launched[1] + cfg.horizon])
                        else:  # actions executed since the request: the prefix, or more if late
                            queue = deque(chunk[step - launched[0]: launched[1] + cfg.horizon])
                        result.latencies.append(time.perf_counter() - t0 - launched[2])
                        result.chunks += 1
                        pending = None
                    if pending is None and len(queue) <= self.prefix_length(result.latencies):
                        d = min(len(queue), self.prefix_length(result.latencies))
                        pending, launched = ask(observation, images, list(queue)[:d], False)
                    if queue:
                        command, phase, idle_since = self.safety(queue.popleft()), "policy", now
                    else:
                        command, phase = self.safety.hold(), "waiting"
                        deadline = cfg.first_deadline_s if not result.chunks else cfg.deadline_s
                        if now - idle_since > deadline:
                            result.stop_reason = f"policy lost: no action for {deadline:.1f} s"
                            break
                self.robot.send_action(command)
                executed = Step(now, np.asarray(observation["state"], float), command, phase, late,
                                images if keep_images else None)
                self._keep(result, executed, record)
                step += 1
                if done is not None and done(executed):
                    result.stop_reason = "done"
                    break
            if result.stop_reason not in ("done", "time limit"):
                self._wind_down(rate, t0, result, record, go_home=cfg.go_home and result.stop_reason != "e-stop")
        finally:
            pool.shutdown(wait=False, cancel_futures=True)
        result.clamped, result.missed_ticks = self.safety.clamped, rate.missed
        return result

    @staticmethod
    def _keep(result: DeployResult, step: Step, record: Callable[[Step], None] | None) -> None:
        if record is not None:
            record(step)
            step.images = None
        result.steps.append(step)

    def _wind_down(self, rate: Rate, t0: float, result: DeployResult, record: Callable[[Step], None] | None,
                   go_home: bool) -> None:
        """Hold the last command for hold_s, then (if asked) move home at the speed limit."""
        cfg = self.config
        holds = int(cfg.hold_s * cfg.fps)
        for i in range(holds + (int(cfg.home_s * cfg.fps) if go_home else 0)):
            homing = i >= holds
            if homing and self.safety.at_home():
                break
            late = rate.sleep()
            observation = self.robot.get_observation()
            images = dict(observation["images"]) if record is not None else None  # before the robot moves on
            command = self.safety.toward_home() if homing else self.safety.hold()
            self.robot.send_action(command)
            self._keep(result, Step(time.perf_counter() - t0, np.asarray(observation["state"], float), command,
                                    "home" if homing else "hold", late, images), record)
