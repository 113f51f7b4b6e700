"""sim-eval: checkpoints × tasks × seeded trials in the simulator, in parallel processes; each trial's rubric
breakdown, score, strict success, progress and duration go to the catalog (marked sim), rollout MP4s of the
first trials to $ABC_HOME/evals. A (checkpoint, task, seed) already scored under the same runner settings
(prefix, horizon, operator, time cap, render profile) is never run again, so reruns and the scheduled sweep only
fill in what is missing; one scored under other settings is run again and replaced."""

from __future__ import annotations

from prefect import flow

from abc_core.sim import EVAL_SEED
from abc_core.workspace import Workspace
from catalog import Catalog
from tasks.evaluate import evaluate_checkpoints


@flow(name="sim-eval")
def sim_eval(checkpoints: list[str] | None = None, tasks: list[str] | None = None, trials: int = 10,
             seed: int = EVAL_SEED, videos: int = 2, prefix: int = 1, horizon: int = 8, workers: int = 2,
             max_seconds: float | None = None, profile: str = "fast") -> dict:
    """`checkpoints`: catalog ids (default: all kept); `tasks`: e.g. ["bottles:bottles=1", "mugs"]; trials take
    seeds `seed`.. (default: the evaluation range, which no demonstration or DAgger rollout uses)."""
    catalog = Catalog(Workspace.from_env().create().catalog_path)
    chosen = {c: catalog.checkpoint(c)["path"] for c in checkpoints} if checkpoints else catalog.kept_checkpoints()
    runner = {"prefix": prefix, "horizon": horizon, "max_seconds": max_seconds, "profile": profile}
    return evaluate_checkpoints(chosen, tasks or ["bottles"], trials, seed, videos, runner, workers)


@flow(name="sim-eval-sweep")
def sim_eval_sweep(tasks: list[str] | None = None, trials: int = 10, seed: int = EVAL_SEED, videos: int = 1,
                   prefix: int = 1, horizon: int = 8, workers: int = 2, max_seconds: float | None = None) -> dict:
    """Every kept checkpoint without sim results for `tasks` gets them (what the schedule runs)."""
    return sim_eval(None, tasks, trials, seed, videos, prefix, horizon, workers, max_seconds)
