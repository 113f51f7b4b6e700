"""The simulator as an environment: `make_env(task, seed, render_profile)`, `reset() -> obs`,
`step(action14) -> (obs, info)` with the rubric so far in `info`, and a rollout video of the three views."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from abc_core import layout
from abc_core.sim.station import HOME, StationConfig
from abc_core.sim.tasks import SimTask, make_task
from abc_core.sim.tasks.base import Rubric
from abc_core.video.encode import EncoderSettings, VideoWriter


@dataclass
class StepInfo:
    rubric: Rubric
    step: int
    time_s: float
    time_limit_s: float

    @property
    def done(self) -> bool:
        """Strict success, or the task's time is up."""
        return self.rubric.strict_success or self.time_s >= self.time_limit_s


class SimEnv:
    """One task on one station. Observations are `{"images": {"top", "left", "right"}, "state": (14,),
    "environment_state": (7 × objects,)}` (the objects' poses: privileged, for recording as training targets);
    with `render=False` the images are left out (physics-only rollouts, e.g. for the experts' statistics)."""

    def __init__(self, task: SimTask, seed: int = 0, config: StationConfig = StationConfig(), render: bool = True):
        self.task, self.seed, self.render = task, seed, render
        self.station = task.make_station(config)
        self.steps = 0

    def reset(self, seed: int | None = None) -> dict:
        if seed is not None:
            self.seed = seed
        self.task.reset(self.station, self.seed, HOME)
        self.steps = 0
        return self.observation()

    def observation(self) -> dict:
        return {"images": self.station.render() if self.render else {}, "state": self.station.state(),
                "environment_state": self.station.environment_state()}

    def step(self, action14: np.ndarray) -> tuple[dict, StepInfo]:
        info = self.advance(action14)
        return self.observation(), info

    def advance(self, action14: np.ndarray) -> StepInfo:
        """One 30 Hz step of physics and the rubric, without rendering (`step` = `advance` + `observation`)."""
        action = np.asarray(action14, dtype=np.float64)
        if action.shape != (layout.DIM,):
            raise ValueError(f"action of shape {action.shape}: expected ({layout.DIM},) in the 14-D layout")
        self.station.step(action)
        self.task.observe(self.station)
        self.steps += 1
        return StepInfo(self.task.rubric(self.station), self.steps, self.steps / layout.FPS, self.task.time_limit_s)

    def close(self) -> None:
        self.station.close()


def make_env(task: str, seed: int = 0, render_profile: str = "fast", image_size: int = layout.IMAGE_SIZE,
             render: bool = True, **task_options) -> SimEnv:
    """An environment for a registered task (options such as `bottles=1` go to the task)."""
    config = StationConfig(image_size=image_size, profile=render_profile)
    return SimEnv(make_task(task, **task_options), seed, config, render)


def side_by_side(images: dict[str, np.ndarray], caption: str = "") -> np.ndarray:
    """The three camera views in a row (top, left, right) with a caption drawn on the top view."""
    frame = np.concatenate([images[role] for role in layout.CAMERA_ROLES], axis=1)
    if caption:
        scale = frame.shape[0] / 400
        for colour, width in (((0, 0, 0), 3), ((255, 255, 255), 1)):
            cv2.putText(frame, caption, (6, int(22 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                        max(1, round(width * scale * 1.5)), cv2.LINE_AA)
    return frame


class RolloutVideo:
    """An MP4 of a rollout: the three views side by side, the score and time overlaid. `strip` also keeps a
    frame every half second, for a PNG strip of the rollout (`write_strip`)."""

    def __init__(self, path: Path, encoder: EncoderSettings = EncoderSettings(crf=23, threads=1)):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = VideoWriter(self.path, encoder)
        self.keyframes: list[np.ndarray] = []

    def add(self, images: dict[str, np.ndarray], info: StepInfo | None = None) -> None:
        caption = ""
        if info is not None:
            caption = f"{info.rubric.score}/{info.rubric.max_score}  {info.time_s:5.1f} s"
        frame = side_by_side(images, caption)
        if self._writer.count % (layout.FPS // 2) == 0:
            self.keyframes.append(frame)
        self._writer.write(frame)

    def close(self) -> int:
        return self._writer.close()

    def write_strip(self, path: Path, frames: int = 6) -> None:
        """`frames` moments of the rollout, evenly spaced, stacked top to bottom in one PNG."""
        picks = np.linspace(0, len(self.keyframes) - 1, min(frames, len(self.keyframes))).round().astype(int)
        strip = np.concatenate([self.keyframes[i] for i in picks], axis=0)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: could not write the PNG strip")
