"""DAgger tasks: one recorded rollout with the expert watching, and the round's training mixture."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from prefect import task
from prefect.cache_policies import NONE

from abc_core.dagger.mixture import round_parts
from abc_core.dagger.sim import TeleopTrigger, dagger_rollout
from abc_core.data.dataset import EpisodeRef
from abc_core.eval.runner import ChunkingPolicy
from abc_core.eval.sim import parse_task
from abc_core.formats.source import source_path
from abc_core.sim.env import make_env
from abc_core.train.checkpoint import load_checkpoint
from catalog import Catalog
from flows.progress import in_processes


def rollout(checkpoint_path: str, task_spec: str, seed: int, out: str, episode_id: str, image_size: int,
            runner: dict) -> dict:
    """One recorded rollout (runs in a worker process of `rollouts`)."""
    folder = Path(out) / parse_task(task_spec)[0] / f"episode_{episode_id}"
    if (folder / "episode.json").is_file():  # recorded by an earlier run of this round
        flags = np.load(folder / "interventions.npy")
        return {"episode_id": episode_id, "steps": len(flags), "intervention_steps": int(flags.sum())}
    name, options = parse_task(task_spec)
    loaded = load_checkpoint(checkpoint_path)
    env = make_env(name, seed, "fast", image_size, **options)
    try:
        policy = ChunkingPolicy(loaded.policy, loaded.norm, env.task.prompt, prefix=runner["prefix"],
                                horizon=runner["horizon"], seed=seed)
        stats = dagger_rollout(env, policy, seed, Path(out), episode_id, runner["expert"],
                               TeleopTrigger(runner["stall_s"], runner["stray_s"]))
    finally:
        env.close()
    return {"episode_id": episode_id, "steps": stats.steps, "intervention_steps": stats.intervention_steps,
            "score": stats.score, "interventions": stats.interventions, "recording_s": stats.recording_s}


@task(name="dagger-rollouts", cache_policy=NONE)
def rollouts(checkpoint_path: str, task_spec: str, seeds: list[int], out: str, round_id: str, image_size: int,
             runner: dict, workers: int) -> list[dict]:
    jobs = [(checkpoint_path, task_spec, s, out, f"{round_id}-seed{s:05d}", image_size, runner) for s in seeds]
    return in_processes(rollout, jobs, workers, "DAgger rollouts")


@task(name="dagger-mixture", cache_policy=NONE)
def mixture_parts(catalog_path: str, dataset: str, previous_where: str | None,
                  previous_datasets: list[str] | None) -> dict:
    """80:10:10 windows: earlier data (train split), this round's intervention segments, the rest of the round."""
    catalog = Catalog(Path(catalog_path))
    earlier = previous_datasets or [d for d in catalog.datasets() if d != dataset]  # earlier rounds included
    previous = [EpisodeRef(**r) for r in catalog.select_episodes(previous_where, datasets=earlier, split="train")]
    val = catalog.select_episodes(previous_where, datasets=earlier, split="val")
    rows = catalog.rows("SELECT episode_id, source_uri FROM episodes WHERE dataset = ? AND status = 'indexed'",
                        [dataset])
    flags = {r["episode_id"]: np.load(source_path(r["source_uri"])[0] / "interventions.npy") for r in rows}
    round_refs = [EpisodeRef(**r) for r in catalog.select_episodes(datasets=[dataset])]
    parts, weights = round_parts(previous, round_refs, flags)
    return {"train": [r.__dict__ for r in parts], "val": val, "weights": weights}
