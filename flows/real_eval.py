"""real-eval-queue: N real-robot trials per (checkpoint, task) with the task's rubric and time limit (queued
until there are N, so a rerun queues none).
Operators take them with `abc real-eval next | score | list`, or, with `interactive=True`, in the Prefect UI:
the flow pauses at each trial for a form of the rubric items, validated, and records it like the CLI does."""

from __future__ import annotations

import json

from prefect import flow, get_run_logger
from prefect.artifacts import create_table_artifact
from prefect.flow_runs import pause_flow_run
from pydantic import Field, create_model

from abc_core.eval.sim import scoring_sheet
from abc_core.workspace import Workspace
from catalog import Catalog, ScoreRejected


def score_form(items: dict[str, int]):
    """A Prefect run-input form: one bounded integer per rubric item, the operator and the duration."""
    fields = {f"item_{i}": (int, Field(0, ge=0, le=top, title=name)) for i, (name, top) in enumerate(items.items())}
    fields["operator"] = (str, Field("", title="operator"))
    fields["duration_s"] = (float, Field(0.0, ge=0, title="duration (s)"))
    return create_model("RubricScore", **fields)


@flow(name="real-eval-queue")
def real_eval_queue(checkpoints: list[str], tasks: list[str] | None = None, trials: int = 10,
                    interactive: bool = False, timeout_s: int = 3600) -> dict:
    logger = get_run_logger()
    catalog = Catalog(Workspace.from_env().create().catalog_path)
    queued = []
    for task_spec in tasks or ["bottles"]:
        items, limit = scoring_sheet(task_spec)
        for checkpoint_id in checkpoints:
            queued += catalog.queue_real_trials(checkpoint_id, task_spec, trials, items, limit)
    logger.info("queued %d real trials", len(queued))
    create_table_artifact(key="real-eval-queue", table=[{"trial": t} for t in queued],
                          description="real-robot trials to run: abc real-eval next")
    scored = []
    while interactive and (trial := catalog.next_real_trial()) is not None:
        items = json.loads(trial["config"])["items"]
        logger.info("trial %s: run it (limit %.0f s), then enter the rubric", trial["trial_id"], trial["time_limit_s"])
        answer = pause_flow_run(wait_for_input=score_form(items), timeout=timeout_s)
        points = {name: getattr(answer, f"item_{i}") for i, name in enumerate(items)}
        try:
            scored.append(catalog.score_real_trial(trial["trial_id"], points, answer.operator or None,
                                                   answer.duration_s or None))
        except ScoreRejected as e:
            logger.error("%s", e)
    return {"queued": queued, "scored": scored}
