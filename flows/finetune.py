"""finetune: continue a checkpoint from the catalog on episodes chosen by SQL (one task; an operator's later
half; a DAgger round's mixture), at LR 1e-5 by default with the rest of the recipe unchanged. The new
checkpoints record their parent, so lineage is a query (`checkpoint_lineage`)."""

from __future__ import annotations

from dataclasses import replace

from prefect import flow

from abc_core.train import FinetuneConfig
from tasks.train import parent_checkpoint, run_id_for, run_training, select_training_data


@flow(name="finetune")
def finetune(checkpoint: str, datasets: list[str] | None = None, where: str | None = None,
             mixture: dict[str, float] | None = None, max_prefix: int = 3, nproc: int = 1,
             run_name: str | None = None, train: FinetuneConfig = FinetuneConfig()) -> dict:
    """`checkpoint`: a catalog id (run/step_N). `max_prefix` 3: the released finetune's RTC range. `train`: the
    training settings (a partial dict is filled from the finetune recipe)."""
    parent = parent_checkpoint(checkpoint)
    policy = replace(parent.policy, max_prefix=max_prefix)
    selection = {"where": where, "datasets": datasets, "parent": checkpoint}
    run_id = run_name or run_id_for("finetune", policy.preset, policy.conditioning, {
        "selection": selection, "mixture": mixture, "train": train.__dict__, "max_prefix": max_prefix})
    data = select_training_data(where, datasets, mixture)
    return run_training("finetune", run_id, policy, train, data, mixture=mixture, selection=selection,
                        parent=parent, nproc=nproc)
