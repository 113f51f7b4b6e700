"""DAgger tasks: the round's plan (number, id, seeds), recorded rollouts with the expert watching, the round's
training mixture, and the round's record in the catalog."""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import numpy as np
from prefect import task
from prefect.cache_policies import NONE

from abc_core.dagger.mixture import round_parts
from abc_core.dagger.sim import TeleopTrigger, dagger_rollout
from abc_core.data.dataset import EpisodeRef
from abc_core.episode import FOLDER_GLOB, episode_folder
from abc_core.eval.runner import ChunkingPolicy
from abc_core.formats.recorder import INTERVENTIONS, interventions
from abc_core.formats.source import source_path
from abc_core.sim import DAGGER_BLOCK, DAGGER_SEED
from abc_core.sim.env import make_env
from abc_core.sim.tasks import parse_task
from abc_core.train.checkpoint import load_checkpoint
from abc_core.train.job import TrainJob
from abc_core.workspace import Workspace
from catalog import Catalog
from tasks.fanout import fan_out
from tasks.train import digest


class Stopwatch:
    """Wall time per stage, summed over the stage's visits (a round evaluates twice)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start

    def rounded(self) -> dict[str, float]:
        return {k: round(v, 1) for k, v in self.seconds.items()}


@task(name="plan-dagger-round", cache_policy=NONE)
def plan_round(checkpoint: str | None, task_spec: str, episodes: int, seed: int | None, spec: dict) -> dict:
    """The round's number and id (a rerun with the same parameters finds the same round), where it starts
    (default: the newest round's result for the task) and its rollouts' seeds (round r: DAgger block r)."""
    if episodes > DAGGER_BLOCK:
        raise ValueError(f"{episodes} rollouts in one round: at most {DAGGER_BLOCK} (a round's block of seeds)")
    catalog = Catalog(Workspace.from_env().catalog_path)
    if checkpoint is None:
        checkpoint = catalog.last_round_checkpoint(task_spec)
        if checkpoint is None:
            raise ValueError(f"no earlier DAgger round on {task_spec}: name the checkpoint to start from")
    tag = digest({"checkpoint": checkpoint, "task": task_spec, "episodes": episodes, "seed": seed, **spec})
    number = catalog.round_with_tag(tag) or catalog.next_round(task_spec)
    first = DAGGER_SEED + (number - 1) * DAGGER_BLOCK if seed is None else seed
    round_id = f"dagger-r{number}-{tag}"
    return {"number": number, "round_id": round_id, "dataset": round_id, "checkpoint": checkpoint,
            "seeds": list(range(first, first + episodes))}


def recorded(episode_id: str, flags: np.ndarray) -> dict:
    """An episode's steps and intervention steps, from its intervention flags."""
    return {"episode_id": episode_id, "steps": len(flags), "intervention_steps": int(flags.sum())}


def rollout(checkpoint_path: str, task_spec: str, seed: int, out: str, episode_id: str, image_size: int,
            runner: dict) -> dict:
    """One recorded rollout (runs in a worker process of `rollouts`)."""
    name, options = parse_task(task_spec)
    folder = episode_folder(Path(out) / name, episode_id)
    if (folder / "episode.json").is_file():  # recorded by an earlier run of this round
        return recorded(episode_id, interventions(folder))
    loaded = load_checkpoint(checkpoint_path)
    env = make_env(name, seed, "fast", image_size, **options)
    try:
        policy = ChunkingPolicy(loaded.policy, loaded.norm, env.task.prompt, prefix=runner["prefix"],
                                horizon=runner["horizon"], seed=seed)
        stats = dagger_rollout(env, policy, seed, Path(out), episode_id, runner["expert"],
                               TeleopTrigger(runner["stall_s"], runner["stray_s"], runner["push_m"],
                                             miss_s=runner["miss_s"]))
    finally:
        env.close()
    return {"episode_id": episode_id, "steps": stats.steps, "intervention_steps": stats.intervention_steps,
            "score": stats.score, "interventions": stats.interventions, "recording_s": stats.recording_s}


@task(name="dagger-rollouts", cache_policy=NONE)
def rollouts(checkpoint_path: str, task_spec: str, seeds: list[int], out: str, round_id: str, image_size: int,
             runner: dict, workers: int) -> list[dict]:
    jobs = [(checkpoint_path, task_spec, s, out, f"{round_id}-seed{s:05d}", image_size, runner) for s in seeds]
    return fan_out(rollout, jobs, "DAgger rollouts", workers=workers, processes=True)


@task(name="dagger-collected", cache_policy=NONE)
def collected_rollouts(folder: str) -> list[dict]:
    """What a station's collection recorded: per episode its steps and intervention steps (the recorder format's
    interventions.npy); a folder with none is refused."""
    found = []
    for episode_json in sorted(Path(folder).glob(f"**/{FOLDER_GLOB}/episode.json")):
        marked = interventions(episode_json.parent)
        if marked is None:
            raise ValueError(f"{episode_json.parent}: no {INTERVENTIONS}; a DAgger round takes episodes recorded "
                             "with their intervention flags (abc robot dagger)")
        found.append(recorded(json.loads(episode_json.read_text())["episode_id"], marked))
    if not found:
        raise ValueError(f"{folder}: no recorded episodes")
    return found


def discarded_spans(folder: Path) -> list[list[int]]:
    """The interventions an operator marked as discarded while collecting on a station (`abc robot dagger`)."""
    extra = json.loads((folder / "episode.json").read_text()).get("extra") or {}
    return (extra.get("dagger") or {}).get("discarded", [])


@task(name="dagger-mixture", cache_policy=NONE)
def trained_on(catalog: Catalog, checkpoint: str) -> TrainJob:
    """The job of the run that saved `checkpoint`: what it was trained on, and how it drew it."""
    job_file = Path(catalog.run(catalog.checkpoint(checkpoint)["run_id"])["run_dir"]) / "job.json"
    if not job_file.is_file():
        raise ValueError(f"{job_file}: the checkpoint's run left no job, so what it was trained on is unknown; "
                         "name the earlier data with previous_where or previous_datasets")
    return TrainJob.load(job_file)


def mixture_parts(dataset: str, parent: str, previous_where: str | None, previous_datasets: list[str] | None) -> dict:
    """80:10:10 windows: the data the parent checkpoint was trained on, drawn as its run drew it (or the train
    split of an explicit selection), this round's intervention segments, the rest of the round."""
    catalog = Catalog(Workspace.from_env().catalog_path)
    if previous_where or previous_datasets:
        chosen = {"where": previous_where, "datasets": previous_datasets}
        previous = [EpisodeRef(**r) for r in catalog.select_episodes(split="train", **chosen)]
        val, previous_mixture = catalog.select_episodes(split="val", **chosen), None
    else:
        job = trained_on(catalog, parent)
        previous, val = job.train_episodes, [asdict(e) for e in job.val_episodes]
        previous_mixture = job.mixture or steps_by_part(previous)
    round_rows = catalog.select_episodes(datasets=[dataset])
    sources = catalog.episode_sources(dataset)
    folders = {r["episode_id"]: source_path(sources[r["episode_id"]])[0] for r in round_rows}
    flags = {e: interventions(folder) for e, folder in folders.items()}
    discarded = {e: discarded_spans(folder) for e, folder in folders.items()}
    parts, weights = round_parts(previous, [EpisodeRef(**r) for r in round_rows], flags, previous_mixture,
                                 discarded)
    return {"train": [r.__dict__ for r in parts], "val": val, "weights": weights}


def steps_by_part(refs: list[EpisodeRef]) -> dict[str, float]:
    """A run without a mixture drew every step alike: its parts weigh what steps they hold."""
    out: dict[str, float] = {}
    for r in refs:
        out[r.mixture_part] = out.get(r.mixture_part, 0) + r.steps
    return out


@task(name="record-dagger-round", cache_policy=NONE)
def record_round(plan: dict, task_spec: str, parent: str, new: str, recorded: list[dict], weights: dict,
                 before: dict, after: dict) -> dict:
    def progress(result):
        rows = [r for r in result["scores"] if r["task"] == task_spec and r["mode"] == "sim"]
        return rows[0]["progress"] if rows else None

    total, teleop = sum(r["steps"] for r in recorded), sum(r["intervention_steps"] for r in recorded)
    row = {"round_id": plan["round_id"], "round": plan["number"], "task": task_spec, "parent_checkpoint": parent,
           "new_checkpoint": new, "dataset": plan["dataset"], "episodes": len(recorded), "steps": total,
           "intervention_steps": teleop, "intervention_ratio": teleop / max(1, total),
           "mixture": json.dumps(weights), "sim_before": progress(before), "sim_after": progress(after)}
    Catalog(Workspace.from_env().catalog_path).record_round(row)
    return row
