"""Evaluation tasks: sim trials of checkpoints (each recorded in the catalog with its rubric breakdown and the
runner settings it ran under, none run twice under the same ones), and the score table as a Prefect artifact."""

from __future__ import annotations

import json
from pathlib import Path

from prefect import get_run_logger, task
from prefect.artifacts import create_table_artifact
from prefect.cache_policies import NONE

from abc_core import layout
from abc_core.eval.sim import checkpoint_policy, rubric_template, run_trial
from abc_core.sim.tasks import parse_task
from abc_core.video.storage import write_bytes
from abc_core.workspace import Workspace
from catalog import Catalog
from tasks.fanout import fan_out

#: the runner settings a sim trial's outcome depends on, with their defaults: a trial scored under other ones is
#: run again (and replaced), so a checkpoint's scores for a task all come from one set of settings
TRIAL_SETTINGS = {"prefix": 1, "horizon": 8, "operator": "", "max_seconds": None, "profile": "fast"}


def trial_settings(runner: dict) -> dict:
    return {k: runner.get(k, default) for k, default in TRIAL_SETTINGS.items()}


def sim_trial_id(checkpoint_id: str, task: str, seed: int) -> str:
    return f"sim/{checkpoint_id}/{task}/{seed}"


def trials_dir(evals_dir: Path, checkpoint_id: str, task: str) -> Path:
    """Where a checkpoint's trials of a task keep their videos and summary."""
    return evals_dir / checkpoint_id / task.replace(":", "_")


def sim_trial(catalog_path: str, checkpoint_id: str, checkpoint_path: str, task_spec: str, seed: int,
              video: str | None, runner: dict) -> dict:
    """One trial, recorded in the catalog (runs in a worker process of `sim_trials`)."""
    name, options = parse_task(task_spec)
    settings = trial_settings(runner)
    make_policy = checkpoint_policy(checkpoint_path, prefix=settings["prefix"], horizon=settings["horizon"],
                                    operator=settings["operator"], seed=seed)
    # cameras render at the training cache's size; the runner resizes them to the policy's input the way the
    # data loader resized the cached frames (INTER_AREA), so the policy sees the same kind of image in both
    image_size = layout.IMAGE_SIZE
    result = run_trial(name, seed, make_policy, video=Path(video) if video else None, image_size=image_size,
                       render_profile=settings["profile"], task_options=options,
                       max_seconds=settings["max_seconds"])
    row = {"trial_id": sim_trial_id(checkpoint_id, task_spec, seed), "checkpoint_id": checkpoint_id,
           "task": task_spec, "mode": "sim", "seed": seed, "status": "scored", "score": result.score,
           "max_score": result.max_score, "progress": result.progress, "max_progress": result.max_progress,
           "strict_success": result.strict_success, "duration_s": result.duration_s,
           "time_limit_s": result.time_limit_s, "video": result.video,
           "config": json.dumps(runner | {"image_size": image_size})}
    Catalog(Path(catalog_path)).record_trial(row, result.items, rubric_template(name, **options))
    t = result.timings
    return row | {"items": result.items, "timings": {"policy": t.policy, "physics": t.physics, "render": t.render}}


@task(name="sim-trials", cache_policy=NONE)
def sim_trials(catalog_path: str, todo: list[tuple], runner: dict, workers: int) -> list[dict]:
    """(checkpoint id, path, task, seed, video) jobs across `workers` processes."""
    jobs = [(catalog_path, c, p, t, s, v, runner) for c, p, t, s, v in todo]
    results = fan_out(sim_trial, jobs, "sim-eval trials", workers=workers, processes=True)
    for r in results:
        get_run_logger().info("%s: %d/%d", r["trial_id"], r["score"], r["max_score"])
    return results


@task(name="publish-scores", cache_policy=NONE)
def publish_scores(catalog_path: str, checkpoint_ids: list[str], key: str = "sim-scores") -> list[dict]:
    if not checkpoint_ids:
        return []
    rows = Catalog(Path(catalog_path)).scores(checkpoint_ids)
    create_table_artifact(key=key, table=rows, description="strict success, progress, mean reward and mean max "
                                                            "progress per checkpoint and task")
    return rows


def write_summaries(scores: list[dict], evals_dir: Path) -> list[str]:
    """ABC's evaluation summary of each (checkpoint, task) in sim, as evals/<checkpoint>/<task>/summary.json."""
    paths = []
    for s in (s for s in scores if s["mode"] == "sim"):
        path = trials_dir(evals_dir, s["checkpoint_id"], s["task"]) / "summary.json"
        summary = {"checkpoint_id": s["checkpoint_id"], "task": s["task"], "trials": s["trials"],
                   "success_rate": s["strict_success"], "num_success": s["successes"],
                   "mean_reward": s["mean_reward"], "mean_progress": s["progress"],
                   "mean_max_progress": s["max_progress"]}
        write_bytes(path, json.dumps(summary, indent=1).encode())
        paths.append(str(path))
    return paths


def evaluate_checkpoints(checkpoints: dict[str, str], tasks: list[str], trials: int, seed: int, videos: int,
                         runner: dict, workers: int) -> dict:
    """Checkpoints (id -> folder) × tasks × seeds `seed`.. in sim, skipping what is already scored under the same
    runner settings; rollout MP4s of the first `videos` seeds; then the score table."""
    ws = Workspace.from_env().create()
    catalog = Catalog(ws.catalog_path)
    todo, rescored = [], 0
    wanted = trial_settings(runner)
    for task_spec in tasks:
        done = catalog.scored_sim_trials(list(checkpoints), task_spec)
        for checkpoint_id, path in checkpoints.items():
            if not path:
                raise ValueError(f"checkpoint {checkpoint_id} was pruned (no files)")
            for s in range(seed, seed + trials):
                scored = done.get((checkpoint_id, s))
                if scored is None or trial_settings(scored) != wanted:
                    rescored += scored is not None
                    video = None
                    if s - seed < videos:
                        video = str(trials_dir(ws.evals_dir, checkpoint_id, task_spec) / f"seed_{s}.mp4")
                    todo.append((checkpoint_id, path, task_spec, s, video))
    get_run_logger().info("%d sim trials to run (%d checkpoints × %d tasks × %d seeds, the rest already scored); "
                          "%d of them were scored under other runner settings (%s here) and are run again",
                          len(todo), len(checkpoints), len(tasks), trials, rescored, wanted)
    results = sim_trials(str(ws.catalog_path), todo, runner, workers) if todo else []
    scores = publish_scores(str(ws.catalog_path), list(checkpoints))
    summaries = write_summaries([s for s in scores if s["task"] in tasks], ws.evals_dir)
    return {"trials_run": len(results), "scores": scores, "results": results, "summaries": summaries}
