"""Evaluation in simulation: the simulator behind the `Robot` protocol, reference policies (the scripted expert,
a do-nothing one), and one seeded trial of any policy with its rubric breakdown, timings and rollout video."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np

from abc_core.data.labels import check_labels
from abc_core.eval.runner import ChunkingPolicy, Policy, Timings, run_episode
from abc_core.sim.env import RolloutVideo, SimEnv, StepInfo, make_env
from abc_core.sim.experts import Driver, expert_for, style
from abc_core.sim.tasks import make_task, parse_task


class LazyViews(Mapping):
    """The cameras' images of one step, rendered the first time any of them is read. A chunking policy looks only
    when it plans its next chunk (every `horizon` steps), and the expert never does, so the steps in between cost
    physics alone. Reading them after the robot has moved on is refused: they would show a later state."""

    def __init__(self, render: Callable[[], dict[str, np.ndarray]], timings: Timings):
        self._render, self._timings = render, timings
        self._views: dict[str, np.ndarray] | None = None
        self.current = True

    def _rendered(self) -> dict[str, np.ndarray]:
        if self._views is None:
            if not self.current:
                raise RuntimeError("an observation's images were read after the robot moved on to the next step")
            t0 = time.perf_counter()
            self._views = self._render()
            self._timings.render += time.perf_counter() - t0
        return self._views

    def __getitem__(self, role: str) -> np.ndarray:
        return self._rendered()[role]

    def __iter__(self) -> Iterator[str]:
        return iter(self._rendered())

    def __len__(self) -> int:
        return len(self._rendered())


class SimRobot:
    """A `SimEnv` as a robot: an observation after every step, its images rendered when read; time in physics
    and rendering counted."""

    def __init__(self, env: SimEnv, video: RolloutVideo | None = None):
        self.env, self.video = env, video
        self.timings = Timings()
        self.info: StepInfo | None = None
        self._observation: dict | None = None

    def _observe(self) -> dict:
        if self._observation is not None and isinstance(self._observation["images"], LazyViews):
            self._observation["images"].current = False
        views = LazyViews(self.env.station.render, self.timings) if self.env.render else {}
        return {"images": views, "state": self.env.station.state()}

    def start(self, seed: int) -> None:
        self.env.reset(seed)
        self._observation = self._observe()
        self.info = None

    def get_observation(self) -> dict:
        return self._observation

    def send_action(self, action14: np.ndarray) -> None:
        t0 = time.perf_counter()
        self.info = self.env.advance(action14)
        self.timings.physics += time.perf_counter() - t0
        self._observation = self._observe()
        if self.video is not None:
            self.video.add(self._observation["images"], self.info)


class ExpertPolicy:
    """The task's scripted expert as a policy (it reads the objects from the simulator, as a watching
    teleoperator would); after its last phase it holds its last command."""

    def __init__(self, env: SimEnv, style_name: str = "careful", seed: int = 0):
        self.env, self.style_name, self.seed = env, style_name, seed
        self.reset()

    def reset(self) -> None:
        driver = Driver(self.env.station, style(self.style_name), np.random.default_rng(self.seed))
        self._steps = expert_for(self.env.task.name)(self.env.task, driver)
        self._last = None

    def act(self, observation: dict) -> np.ndarray:
        step = next(self._steps, None)
        if step is not None:
            self._last = step[0]
        return self._last if self._last is not None else observation["state"].copy()


class IdlePolicy:
    """Holds the pose it started in: the floor every task's score is measured against."""

    def reset(self) -> None:
        self._hold = None

    def act(self, observation: dict) -> np.ndarray:
        if self._hold is None:
            self._hold = observation["state"].copy()
        return self._hold


@dataclass
class TrialResult:
    task: str
    seed: int
    items: dict[str, int]
    score: int
    max_score: int
    progress: float
    strict_success: bool
    duration_s: float
    steps: int
    time_limit_s: float
    max_progress: float = 0.0  #: the best progress of any step (ABC's "max progress"), where `progress` is the last
    timings: Timings = field(default_factory=Timings)
    video: str | None = None


def run_trial(task: str, seed: int, make_policy: Callable[[SimEnv], Policy], *, video: Path | None = None,
              image_size: int = 224, render_profile: str = "fast", task_options: dict | None = None,
              max_seconds: float | None = None) -> TrialResult:
    """One seeded trial until strict success or the task's time limit (or `max_seconds`, if shorter)."""
    env = make_env(task, seed, render_profile, image_size, **(task_options or {}))
    recorder = RolloutVideo(video) if video is not None else None
    robot = SimRobot(env, recorder)
    try:
        robot.start(seed)
        policy = make_policy(env)
        limit = round(min(env.task.time_limit_s, max_seconds or float("inf")) * 30)
        best = [0.0]

        def step_done(_) -> bool:
            best[0] = max(best[0], robot.info.rubric.progress)
            return robot.info.done

        trace = run_episode(robot, policy, limit, on_step=step_done)
    finally:
        if recorder is not None:
            recorder.close()
        env.close()
    info = robot.info
    timings = robot.timings
    timings.policy = trace.timings.policy
    r = info.rubric
    return TrialResult(task, seed, dict(r.items), r.score, r.max_score, r.progress, r.strict_success, info.time_s,
                       info.step, info.time_limit_s, best[0], timings, str(video) if video else None)


def checkpoint_policy(checkpoint: str | Path, prefix: int = 1, horizon: int = 8, operator: str = "",
                      subtask: str = "", seed: int = 0) -> Callable[[SimEnv], ChunkingPolicy]:
    """A policy factory for `run_trial` from a checkpoint folder (loaded once per process)."""
    from abc_core.train.checkpoint import load_checkpoint

    loaded = load_checkpoint(checkpoint)
    check_labels(loaded.meta.get("labels"), operator, subtask, f"checkpoint {checkpoint}")

    def make(env: SimEnv) -> ChunkingPolicy:
        return ChunkingPolicy(loaded.policy, loaded.norm, env.task.prompt, prefix=prefix, horizon=horizon,
                              operator=operator, subtask=subtask, seed=seed)

    return make


@cache
def rubric_template(task: str, **task_options) -> dict[str, int]:
    """A task's rubric items and the points each is worth (what a real-robot operator scores)."""
    sim_task = make_task(task, **task_options)
    station = sim_task.make_station()
    sim_task.reset(station, 0)
    items = sim_task.rubric(station).items
    station.close()
    return dict.fromkeys(items, 1)


def scoring_sheet(spec: str) -> tuple[dict[str, int], float]:
    """What a real-robot trial of a task variant ("bottles:bottles=1") is scored by: its rubric items with the
    points each is worth, and its time limit (s)."""
    name, options = parse_task(spec)
    return rubric_template(name, **options), make_task(name, **options).time_limit_s
