"""Running a policy at 30 Hz the ABC way, on the simulator or on a robot behind the same two calls.

Asynchronous action chunking with an executed-action prefix: the policy is asked for a new chunk when `prefix`
actions of the current one are left; those `prefix` actions are what the robot executes while the new chunk is
computed, so the new chunk is sampled with them pinned (inference-time RTC) and then continues from them for
`horizon` more steps. Vision features are computed once per chunk and reused by all ten Euler steps."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np
import torch

from abc_core import layout
from abc_core.data.norm import NormStats
from abc_core.models.policy import ABCPolicy, compose_prompt
from abc_core.sim.tool_space import tool_space


class Robot(Protocol):
    """What a hardware driver implements to be run by `run_episode`."""

    def get_observation(self) -> dict:
        """{"images": {"top", "left", "right"}: (H, W, 3) uint8 RGB, "state": (14,) joints and grippers}"""

    def send_action(self, action14: np.ndarray) -> None:
        """Absolute joint targets (gripper in [0, 1], 1 = open), held until the next call (30 Hz)."""


class Policy(Protocol):
    def reset(self) -> None: ...

    def act(self, observation: dict) -> np.ndarray: ...


@dataclass
class Timings:
    """Seconds spent in each part of a rollout."""

    policy: float = 0.0
    physics: float = 0.0
    render: float = 0.0


def policy_state(space: str, observed: np.ndarray) -> np.ndarray:
    """The state a policy acting in `space` reads, for an observed one (the robot's (14,) joints, and whatever a
    privileged policy appends)."""
    return np.asarray(observed, np.float64) if space == "joint" else tool_space().state(observed)


def to_joints(space: str, actions: np.ndarray, start14: np.ndarray) -> np.ndarray:
    """(T, 14) joint targets for (T, action width) unnormalized actions in `space`: in tool space each step's
    inverse kinematics starts from the step before, the first from `start14`."""
    if space == "joint":
        return actions
    out, command = [], np.asarray(start14, np.float64)
    for action in actions:
        command = tool_space().joints(action, command)
        out.append(command)
    return np.stack(out) if out else np.zeros((0, layout.DIM))


def observed_images(policy: ABCPolicy, observation: dict, device: str = "cpu") -> torch.Tensor:
    """(1, cameras, 3, S, S) uint8: an observation's camera images ({role: (H, W, 3) uint8}) at the policy's size."""
    size = policy.config.image_size
    views = []
    for role in layout.CAMERA_ROLES:
        image = observation["images"][role]
        if image.shape[0] != size or image.shape[1] != size:
            image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
        views.append(image.transpose(2, 0, 1))
    return torch.from_numpy(np.stack(views)[None]).to(device)


@torch.no_grad()
def estimate_environment(policy: ABCPolicy, observation: dict, device: str = "cpu") -> np.ndarray:
    """(environment_dim,) float32, normalized: the policy's environment-state readout of the observation's images
    (for environment_at start: where the objects start, read from an episode's first observation)."""
    summaries, _ = policy.summaries(observed_images(policy, observation, device))
    return policy.aux_state(summaries.flatten(1))[0].float().cpu().numpy()


@torch.no_grad()
def sample_chunk(policy: ABCPolicy, norm: NormStats, observation: dict, prompt: str, pinned: np.ndarray | None = None,
                 steps: int = 10, generator: torch.Generator | None = None, device: str = "cpu",
                 environment: np.ndarray | None = None) -> np.ndarray:
    """One normalized action chunk (chunk, action width) for an observation ({"images": {role: (H, W, 3) uint8},
    "state": (14,)}): the cameras encoded once, then `steps` Euler steps with `pinned` (d, action width), normalized
    actions already being executed, held as the chunk's first d (inference-time RTC). `environment`
    (environment_dim,), normalized: the state the head is given in place of the images' estimate (a start state
    held since the episode's first observation; with estimate conditioning the images are then not read)."""
    state = policy_state(policy.config.action_space, observation["state"])
    state = torch.from_numpy(norm.state.normalize(state).astype(np.float32))[None].to(device)
    given = None if environment is None else torch.from_numpy(np.asarray(environment, np.float32))[None].to(device)
    blind = given is not None and policy.config.conditioning == "estimate"
    images = None if blind else observed_images(policy, observation, device)
    cond = policy.encode(images, state, [prompt], true_environment=given)
    prefix = torch.from_numpy(np.asarray(pinned, np.float32)[None]).to(device) if pinned is not None else None
    return policy.sample(cond, prefix, steps=steps, generator=generator)[0].cpu().numpy()


@dataclass
class ChunkingPolicy:
    """A trained ABC-DiT behind `act(observation) -> action14`."""

    policy: ABCPolicy
    norm: NormStats
    prompt: str
    prefix: int = 1  #: actions of the running chunk pinned into the next one (the paper found 1 beat 4)
    horizon: int = 8  #: new actions executed from each chunk before the next inference
    operator: str = ""  #: optional conditioning appended to the prompt
    subtask: str = ""
    steps: int = 10
    seed: int = 0
    device: str = "cpu"
    chunks: int = field(default=0, init=False)

    def __post_init__(self):
        chunk = self.policy.config.chunk
        if not 0 <= self.prefix < chunk or not 1 <= self.horizon <= chunk - self.prefix:
            raise ValueError(f"prefix {self.prefix} and horizon {self.horizon} must fit a {chunk}-step chunk")
        self.policy.eval().to(self.device)
        self.reset()

    def reset(self) -> None:
        self._queue: deque[np.ndarray] = deque()  # normalized actions still to execute
        self._executed = 0
        self._command: np.ndarray | None = None  # the last joint targets sent (where tool-space IK starts)
        self._generator = torch.Generator().manual_seed(self.seed)
        self.chunks = 0
        #: with environment_at start: the objects' start, estimated from the episode's first observation
        self.environment: np.ndarray | None = None

    def _replan(self, observation: dict) -> None:
        pinned = list(self._queue)[: self.prefix]
        prompt = compose_prompt(self.prompt, self.operator, self.subtask)
        if self.policy.config.holds_start and self.environment is None:
            self.environment = estimate_environment(self.policy, observation, self.device)
        chunk = sample_chunk(self.policy, self.norm, observation, prompt, np.stack(pinned) if pinned else None,
                             self.steps, self._generator, self.device, self.environment)
        self._queue = deque([*pinned, *chunk[len(pinned): len(pinned) + self.horizon]])
        self.chunks += 1

    def handoff(self, executed: np.ndarray | None) -> None:
        """Control comes back from a teleoperator: the next chunk continues from `executed` (d, 14), the last
        actions the robot carried out, pinned as its prefix."""
        self._queue = deque()
        if executed is not None and len(executed):
            executed = np.asarray(executed, float)
            self._command = executed[-1]
            if self.prefix:
                space = self.policy.config.action_space
                pinned = executed if space == "joint" else tool_space().poses(executed)
                self._queue.extend(self.norm.actions.normalize(pinned)[-self.prefix:])
        self._executed = len(self._queue)  # pinned, but already carried out: not to be sent again

    def act(self, observation: dict) -> np.ndarray:
        if len(self._queue) <= self.prefix:
            self._replan(observation)
        for _ in range(self._executed):
            self._queue.popleft()
        self._executed = 0
        action = self.norm.actions.unnormalize(self._queue.popleft().astype(np.float64))
        start = observation["state"][: layout.DIM] if self._command is None else self._command
        self._command = to_joints(self.policy.config.action_space, action[None], start)[0]
        return self._command


@dataclass
class Trace:
    actions: list[np.ndarray] = field(default_factory=list)
    timings: Timings = field(default_factory=Timings)


def run_episode(robot: Robot, policy: Policy, max_steps: int, on_step: Callable[[int], bool] | None = None
                ) -> Trace:
    """Observe, act, send at 30 Hz for up to `max_steps` steps; `on_step(step)` returning True stops early
    (the simulator's rubric says the task is done)."""
    policy.reset()
    trace = Trace()
    for step in range(max_steps):
        observation = robot.get_observation()
        t0 = time.perf_counter()
        action = policy.act(observation)
        trace.timings.policy += time.perf_counter() - t0
        robot.send_action(action)
        trace.actions.append(action)
        if on_step is not None and on_step(step):
            break
    return trace
