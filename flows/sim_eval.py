"""sim-eval: checkpoints × tasks × seeded trials in the simulator, in parallel processes; each trial's rubric
breakdown, score, strict success, progress and duration go to the catalog (marked sim), rollout MP4s of the
first trials to $ABC_HOME/evals. A (checkpoint, task, seed) already scored is never run again, so reruns and
the scheduled sweep only fill in what is missing."""

from __future__ import annotations

from prefect import flow, get_run_logger

from abc_core.sim import EVAL_SEED
from abc_core.workspace import Workspace
from catalog import Catalog
from tasks.evaluate import publish_scores, sim_trials


def resolve(catalog: Catalog, checkpoints: list[str] | None) -> dict[str, str]:
    """Catalog checkpoint ids -> folders (default: every kept checkpoint)."""
    if checkpoints:
        return {c: catalog.checkpoint(c)["path"] for c in checkpoints}
    return {r["checkpoint_id"]: r["path"] for r in catalog.rows(
        "SELECT checkpoint_id, path FROM checkpoints WHERE path IS NOT NULL ORDER BY created_at")}


def evaluate(checkpoints: dict[str, str], tasks: list[str], trials: int, seed: int, videos: int, runner: dict,
             workers: int) -> dict:
    logger = get_run_logger()
    ws = Workspace.from_env().create()
    catalog = Catalog(ws.catalog_path)
    todo = []
    for task_spec in tasks:
        done = catalog.scored_sim_trials(list(checkpoints), task_spec)
        for checkpoint_id, path in checkpoints.items():
            if not path:
                raise ValueError(f"checkpoint {checkpoint_id} was pruned (no files)")
            for s in range(seed, seed + trials):
                if (checkpoint_id, s) not in done:
                    video = None
                    if s - seed < videos:
                        video = str(ws.evals_dir / checkpoint_id / task_spec.replace(":", "_") / f"seed_{s}.mp4")
                    todo.append((checkpoint_id, path, task_spec, s, video))
    logger.info("%d sim trials to run (%d checkpoints × %d tasks × %d seeds, the rest already scored)",
                len(todo), len(checkpoints), len(tasks), trials)
    results = sim_trials(str(ws.catalog_path), todo, runner, workers) if todo else []
    scores = publish_scores(str(ws.catalog_path), list(checkpoints))
    return {"trials_run": len(results), "scores": scores, "results": results}


@flow(name="sim-eval")
def sim_eval(checkpoints: list[str] | None = None, tasks: list[str] | None = None, trials: int = 10,
             seed: int = EVAL_SEED, videos: int = 2, prefix: int = 1, horizon: int = 8, workers: int = 2,
             max_seconds: float | None = None, profile: str = "fast") -> dict:
    """`checkpoints`: catalog ids (default: all kept); `tasks`: e.g. ["bottles:bottles=1", "mugs"]; trials take
    seeds `seed`.. (default: the evaluation range, which no demonstration or DAgger rollout uses)."""
    catalog = Catalog(Workspace.from_env().create().catalog_path)
    runner = {"prefix": prefix, "horizon": horizon, "max_seconds": max_seconds, "profile": profile}
    return evaluate(resolve(catalog, checkpoints), tasks or ["bottles"], trials, seed, videos, runner, workers)


@flow(name="sim-eval-sweep")
def sim_eval_sweep(tasks: list[str] | None = None, trials: int = 10, seed: int = EVAL_SEED, videos: int = 1,
                   prefix: int = 1, horizon: int = 8, workers: int = 2, max_seconds: float | None = None) -> dict:
    """Every kept checkpoint without sim results for `tasks` gets them (what the schedule runs)."""
    return sim_eval(None, tasks, trials, seed, videos, prefix, horizon, workers, max_seconds)
