"""dagger-round: roll out the current policy with the scripted expert watching (unattended in sim: it takes
over through a simulated passive leader when progress stalls or the policy strays), record every rollout,
prepare the episodes, continue training from the current checkpoint on the 80:10:10 mixture (previous data,
this round's intervention segments, the rest of the round), score both checkpoints in sim, record the round.
A rerun with the same parameters resumes: recorded rollouts, prepared episodes, training and scored trials
are all kept."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from prefect import flow, get_run_logger

from abc_core.data.dataset import EpisodeRef
from abc_core.sim import DAGGER_BLOCK, DAGGER_SEED, EVAL_SEED
from abc_core.train import TrainConfig, TrainJob, load_checkpoint
from abc_core.workspace import Workspace
from catalog import Catalog
from flows.prepare_data import prepare_data
from flows.sim_eval import evaluate
from tasks.dagger import mixture_parts, rollouts
from tasks.train import publish_run, train_policy


@flow(name="dagger-round")
def dagger_round(checkpoint: str | None = None, task: str = "bottles:bottles=1", episodes: int = 4,
                 seed: int | None = None, steps: int = 200, batch_size: int = 8, lr: float = 1e-5,
                 warmup_steps: int = 10, eval_trials: int = 4, eval_seconds: float | None = None,
                 previous_where: str | None = None, previous_datasets: list[str] | None = None,
                 expert: str = "careful", stall_s: float = 6.0, stray_s: float = 0.5, prefix: int = 1,
                 horizon: int = 8, image_size: int = 224, workers: int = 2) -> dict:
    """`checkpoint`: where the round starts (default: the newest round's result for this task). `seed`: the
    rollouts' first seed (default: round r takes DAgger block r, so that no round replays another's placements)."""
    if episodes > DAGGER_BLOCK:
        raise ValueError(f"{episodes} rollouts in one round: at most {DAGGER_BLOCK} (a round's block of seeds)")
    logger = get_run_logger()
    ws = Workspace.from_env().create()
    catalog = Catalog(ws.catalog_path)
    if checkpoint is None:
        last = catalog.rows("SELECT new_checkpoint FROM dagger_rounds WHERE task = ? ORDER BY round DESC LIMIT 1",
                            [task])
        if not last:
            raise ValueError(f"no earlier DAgger round on {task}: name the checkpoint to start from")
        checkpoint = last[0]["new_checkpoint"]
    parent = catalog.checkpoint(checkpoint)
    params = {"checkpoint": checkpoint, "task": task, "episodes": episodes, "seed": seed, "steps": steps,
              "batch_size": batch_size, "lr": lr, "expert": expert, "stall_s": stall_s, "stray_s": stray_s}
    digest = hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:8]
    existing = catalog.rows("SELECT round FROM dagger_rounds WHERE round_id LIKE ?", [f"%-{digest}"])
    number = existing[0]["round"] if existing else catalog.next_round(task)
    round_id = f"dagger-r{number}-{digest}"
    if seed is None:
        seed = DAGGER_SEED + (number - 1) * DAGGER_BLOCK
    dataset = round_id
    runner = {"prefix": prefix, "horizon": horizon, "expert": expert, "stall_s": stall_s, "stray_s": stray_s,
              "max_seconds": eval_seconds}

    clock = {"start": time.perf_counter()}
    before = evaluate({checkpoint: parent["path"]}, [task], eval_trials, EVAL_SEED, 1, runner, workers)
    clock["evaluation"] = time.perf_counter()
    out = ws.data_dir / "dagger" / round_id
    recorded = rollouts(parent["path"], task, list(range(seed, seed + episodes)), str(out), round_id, image_size,
                        runner, workers)
    clock["rollout"] = time.perf_counter()
    total, teleop = sum(r["steps"] for r in recorded), sum(r["intervention_steps"] for r in recorded)
    logger.info("round %d: %d rollouts, %d steps, %.0f%% under intervention", number, len(recorded), total,
                100 * teleop / max(1, total))
    prepare_data([str(out)], "recorder", dataset, category="pick-and-place", val_fraction=0.0,
                 image_size=image_size)
    parts = mixture_parts(str(ws.catalog_path), dataset, previous_where, previous_datasets)
    clock["data pipeline"] = time.perf_counter()

    parent_ckpt = load_checkpoint(parent["path"])
    config = TrainConfig(steps=steps, batch_size=batch_size, lr=lr, warmup_steps=warmup_steps,
                         eval_every=steps, checkpoint_every=steps, keep_best=1)
    run_dir = ws.runs_dir / round_id
    run_dir.mkdir(parents=True, exist_ok=True)
    norm = run_dir / "norm_stats.json"
    if not norm.is_file():
        norm.write_text((Path(parent["path"]) / "norm_stats.json").read_text())
    job = TrainJob(run_id=round_id, run_dir=str(run_dir), policy=parent_ckpt.policy.config, train=config,
                   train_episodes=[EpisodeRef(**r) for r in parts["train"]],
                   val_episodes=[EpisodeRef(**r) for r in parts["val"]] or
                   [EpisodeRef(**r) for r in parts["train"][:1]], norm_stats=str(norm),
                   catalog=str(ws.catalog_path), kind="dagger", parent=checkpoint, init_from=parent["path"],
                   mixture=parts["weights"], selection={"round": number, "dataset": dataset})
    summary = train_policy(job.to_json())
    publish_run(str(ws.catalog_path), round_id, str(run_dir))
    new = summary["last"]
    clock["training"] = time.perf_counter()
    after = evaluate({new: catalog.checkpoint(new)["path"]}, [task], eval_trials, EVAL_SEED, 1, runner, workers)
    clock["evaluation after"] = time.perf_counter()

    def progress(result):
        rows = [r for r in result["scores"] if r["task"] == task and r["mode"] == "sim"]
        return rows[0]["progress"] if rows else None

    row = {"round_id": round_id, "round": number, "task": task, "parent_checkpoint": checkpoint,
           "new_checkpoint": new, "dataset": dataset, "episodes": len(recorded), "steps": total,
           "intervention_steps": teleop, "intervention_ratio": teleop / max(1, total),
           "mixture": json.dumps(parts["weights"]), "sim_before": progress(before), "sim_after": progress(after)}
    catalog.record_round(row)
    marks = list(clock.items())
    timings = {name: t - marks[i - 1][1] for i, (name, t) in enumerate(marks) if i}
    timings["evaluation"] += timings.pop("evaluation after")
    timings["recording (within rollout, summed over workers)"] = sum(r.get("recording_s", 0) for r in recorded)
    logger.info("round %d took %s", number, {k: round(v, 1) for k, v in timings.items()})
    return row | {"timings": timings}
