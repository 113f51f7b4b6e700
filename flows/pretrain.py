"""pretrain: select episodes from the catalog (SQL and/or datasets, optionally a weighted mixture), train
ABC-DiT from scratch or from pretrained encoders, register its checkpoints. Reruns with the same parameters
resume the same run."""

from __future__ import annotations

from dataclasses import replace

from prefect import flow

from abc_core.models.policy import preset as model_preset
from abc_core.train import TrainConfig
from abc_core.workspace import Workspace
from tasks.train import make_job, publish_run, run_id_for, select_training_data, train_policy


@flow(name="pretrain")
def pretrain(datasets: list[str] | None = None, where: str | None = None, mixture: dict[str, float] | None = None,
             preset: str = "tiny", conditioning: str = "xattn", steps: int = 2000, cpu_budget_s: float | None = None,
             batch_size: int = 32,
             lr: float = 1e-4, warmup_steps: int = 1000, vision_lr_scale: float = 0.1, accumulate: int = 1,
             precision: str = "auto", compile: bool = False, eval_every: int = 100, checkpoint_every: int = 500,
             keep_best: int = 3, max_prefix: int = 7, vision_weights: str | None = None,
             text_weights: str | None = None, workers: int = 0, nproc: int = 1, seed: int = 0,
             run_name: str | None = None) -> dict:
    ws = Workspace.from_env().create()
    policy = replace(model_preset(preset), conditioning=conditioning, max_prefix=max_prefix,
                     vision_weights=vision_weights, text_weights=text_weights)
    config = TrainConfig(steps=steps, cpu_budget_s=cpu_budget_s, batch_size=batch_size, lr=lr,
                         warmup_steps=warmup_steps, vision_lr_scale=vision_lr_scale, accumulate=accumulate,
                         precision=precision, compile=compile, eval_every=eval_every,
                         checkpoint_every=checkpoint_every, keep_best=keep_best, workers=workers, seed=seed)
    selection = {"where": where, "datasets": datasets}
    run_id = run_name or run_id_for("pretrain", preset, conditioning, {
        "selection": selection, "mixture": mixture, "policy": policy.to_json(), "train": config.__dict__})
    run_dir = str(ws.runs_dir / run_id)
    data = select_training_data(str(ws.catalog_path), run_dir, where, datasets, mixture)
    job = make_job(run_id, run_dir, policy, config, data, str(ws.catalog_path), "pretrain", mixture, selection)
    summary = train_policy(job, nproc)
    publish_run(str(ws.catalog_path), run_id, run_dir)
    return summary
