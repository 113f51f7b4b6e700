"""Demonstrations from the simulator: the scripted experts run in their operator styles, recorded in our
recorder format (three camera streams, 14-D state and action at 30 Hz, operator id, subtask segments, prompt),
so the data pipeline ingests them like any teleoperated data. Generation runs across processes."""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from tqdm import tqdm

from abc_core import layout
from abc_core.episode import Subtask, episode_folder
from abc_core.formats.recorder import EpisodeRecorder
from abc_core.sim import DEMO_SEED
from abc_core.sim.env import RolloutVideo, SimEnv, StepInfo, make_env
from abc_core.sim.experts import STYLES, Driver, expert_for, style
from abc_core.workspace import remove_stale_temps


@dataclass(frozen=True)
class DemoSpec:
    task: str
    seed: int
    style: str
    image_size: int = layout.IMAGE_SIZE
    render_profile: str = "fast"
    task_options: dict = field(default_factory=dict)

    @property
    def episode_id(self) -> str:
        options = "".join(f"-{k}{v}" for k, v in sorted(self.task_options.items()))
        return f"{self.task}{options}-seed{self.seed:05d}"


def segments(labels: list[str]) -> list[Subtask]:
    """Runs of equal consecutive labels as subtask spans (end exclusive)."""
    spans: list[Subtask] = []
    for step, label in enumerate(labels):
        if spans and spans[-1].label == label:
            spans[-1] = Subtask(spans[-1].start_step, step + 1, label)
        else:
            spans.append(Subtask(step, step + 1, label))
    return spans


def run_expert(env: SimEnv, style_name: str, seed: int) -> Iterator[tuple[dict, np.ndarray, str, StepInfo]]:
    """Reset `env` to `seed` and let the task's expert act: yields (observation before the action, action,
    subtask label, info after it) until the expert is done or the task's time is up."""
    obs = env.reset(seed)
    driver = Driver(env.station, style(style_name), np.random.default_rng(seed))
    for action, label in expert_for(env.task.name)(env.task, driver):
        next_obs, info = env.step(action)
        yield obs, action, label, info
        obs = next_obs
        if info.time_s >= info.time_limit_s:
            return


def record_demo(spec: DemoSpec, out: Path) -> tuple[Path, StepInfo]:
    """Run one expert episode with rendering and write it under `out/<task>/episode_<id>`."""
    env = make_env(spec.task, spec.seed, spec.render_profile, spec.image_size, **spec.task_options)
    labels: list[str] = []
    try:
        with EpisodeRecorder(out, spec.episode_id, spec.task) as recorder:
            for step in run_expert(env, spec.style, spec.seed):
                obs, action, label, info = step
                recorder.add(obs["images"], obs["state"], action, environment_state=obs["environment_state"])
                labels.append(label)
            rubric = info.rubric
            folder = recorder.finish(
                prompt=env.task.prompt, operator_id=STYLES[spec.style].operator_id, collected_at=datetime.now(UTC),
                subtasks=segments(labels),
                extra={"sim": {"seed": spec.seed, "style": spec.style, "task_options": spec.task_options,
                               "score": rubric.score, "max_score": rubric.max_score,
                               "strict_success": rubric.strict_success, "rubric": rubric.items}})
    finally:
        env.close()
    return folder, info


def recorded_task(folder: Path) -> str | None:
    """The sim task a demonstration `record_demo` wrote says it ran, as sim-eval names it ("bottles:bottles=1");
    None for an episode recorded anywhere else."""
    meta = json.loads((Path(folder) / "episode.json").read_text())
    sim = (meta.get("extra") or {}).get("sim")
    if sim is None:
        return None
    options = ",".join(f"{k}={v}" for k, v in sorted(sim.get("task_options", {}).items()))
    return f"{meta['task']}:{options}" if options else meta["task"]


def _record(spec: DemoSpec, out: Path) -> tuple[str, bool]:
    folder, info = record_demo(spec, out)
    return str(folder), info.rubric.strict_success


def generate(task: str, episodes: int, out: Path, operators: int = len(STYLES), seed: int = DEMO_SEED,
             workers: int | None = None, progress: bool = True, **spec_options) -> list[Path]:
    """Record `episodes` expert demonstrations (seeds seed, seed+1, ...; styles taken in turn from the first
    `operators`) into `out`, in parallel processes. Episodes already recorded are kept, so a rerun resumes."""
    if not 1 <= operators <= len(STYLES):
        raise ValueError(f"operators {operators}: expected 1 to {len(STYLES)} ({', '.join(STYLES)})")
    names = list(STYLES)[:operators]
    specs = [DemoSpec(task, seed + i, names[i % operators], **spec_options) for i in range(episodes)]
    remove_stale_temps([out / task])  # episodes a killed run was recording
    todo = [s for s in specs if not (episode_folder(out / task, s.episode_id) / "episode.json").is_file()]
    workers = workers or min(len(todo), multiprocessing.cpu_count()) or 1
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc=f"sim demos ({task})", unit="ep",
               disable=not progress)
    # forkserver: a fresh interpreter per worker, so no worker inherits the parent's GL context
    context = multiprocessing.get_context("forkserver")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = [pool.submit(_record, s, out) for s in todo]
        successes = 0
        for future in as_completed(futures):
            successes += future.result()[1]
            bar.update()
            bar.set_postfix(success=f"{successes}/{bar.n - (len(specs) - len(todo))}")
    bar.close()
    return [episode_folder(out / task, s.episode_id) for s in specs]


def render_rollout(task: str, seed: int, path: Path, style_name: str = "careful", image_size: int = 224,
                   render_profile: str = "fast", strip: Path | None = None, **task_options) -> StepInfo:
    """The expert's rollout as an MP4 (three views, score overlaid), for a look; `strip`: also a PNG strip."""
    env = make_env(task, seed, render_profile, image_size, **task_options)
    video = RolloutVideo(path)
    try:
        for step in run_expert(env, style_name, seed):
            obs, _, _, info = step
            video.add(obs["images"], info)
    finally:
        video.close()
        env.close()
    if strip is not None:
        video.write_strip(strip)
    return info


def render_placements(task: str, seeds: range, image_size: int = layout.IMAGE_SIZE, render_profile: str = "fast",
                      **task_options) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The first frame of `task` at each of `seeds`' placements, as a demonstration records it (both arms at home)
    but without an expert run: per camera role (N, S, S, 3) uint8 images, and the objects' poses (N, 7 × objects)."""
    env = make_env(task, seeds[0], render_profile, image_size, **task_options)
    views: dict[str, list[np.ndarray]] = {role: [] for role in layout.CAMERA_ROLES}
    poses = []
    try:
        for seed in seeds:
            obs = env.reset(seed)
            for role in views:
                views[role].append(obs["images"][role])
            poses.append(obs["environment_state"])
    finally:
        env.close()
    return {role: np.stack(v) for role, v in views.items()}, np.stack(poses)
