"""finetune: continue a checkpoint from the catalog on episodes chosen by SQL (one task; an operator's later
half; a DAgger round's mixture), at LR 1e-5 by default with the rest of the recipe unchanged. The new
checkpoints record their parent, so lineage is a query (`checkpoint_lineage`)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from prefect import flow

from abc_core.train import TrainConfig, load_checkpoint
from abc_core.workspace import Workspace
from catalog import Catalog
from tasks.train import make_job, publish_run, run_id_for, select_training_data, train_policy


@flow(name="finetune")
def finetune(checkpoint: str, datasets: list[str] | None = None, where: str | None = None,
             mixture: dict[str, float] | None = None, steps: int = 1000, batch_size: int = 32, lr: float = 1e-5,
             warmup_steps: int = 1000, accumulate: int = 1, precision: str = "auto", eval_every: int = 100,
             checkpoint_every: int = 500, keep_best: int = 3, max_prefix: int = 3, workers: int = 0,
             nproc: int = 1, seed: int = 0, run_name: str | None = None, kind: str = "finetune") -> dict:
    """`checkpoint`: a catalog id (run/step_N). `max_prefix` 3: the released finetune's RTC range."""
    ws = Workspace.from_env().create()
    catalog = Catalog(ws.catalog_path)
    parent = catalog.checkpoint(checkpoint)
    if not parent["path"]:
        raise ValueError(f"checkpoint {checkpoint} was pruned: its files are gone")
    policy = replace(load_checkpoint(parent["path"]).policy.config, max_prefix=max_prefix)
    config = TrainConfig(steps=steps, batch_size=batch_size, lr=lr, warmup_steps=warmup_steps, accumulate=accumulate,
                         precision=precision, eval_every=eval_every, checkpoint_every=checkpoint_every,
                         keep_best=keep_best, workers=workers, seed=seed)
    selection = {"where": where, "datasets": datasets, "parent": checkpoint}
    run_id = run_name or run_id_for(kind, policy.preset, policy.conditioning, {
        "selection": selection, "mixture": mixture, "train": config.__dict__, "max_prefix": max_prefix})
    run_dir = str(ws.runs_dir / run_id)
    data = select_training_data(str(ws.catalog_path), run_dir, where, datasets, mixture,
                                str(Path(parent["path"]) / "norm_stats.json"))
    job = make_job(run_id, run_dir, policy, config, data, str(ws.catalog_path), kind, mixture, selection,
                   parent=checkpoint, init_from=parent["path"])
    summary = train_policy(job, nproc)
    publish_run(str(ws.catalog_path), run_id, run_dir)
    return summary
