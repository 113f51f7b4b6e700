"""demo: the whole DAG on a CPU in minutes. Expert demonstrations in simulation → prepare-data → pretrain (tiny)
→ sim-eval → real-eval queue → finetune → a DAgger round → sim-eval of every checkpoint, then the workspace
report. Every stage is idempotent, so a rerun resumes where the last one stopped."""

from __future__ import annotations

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from abc_core.train import DaggerConfig, FinetuneConfig, TrainConfig
from abc_core.workspace import Workspace
from flows.dagger_round import dagger_round
from flows.finetune import finetune
from flows.prepare_data import prepare_data
from flows.pretrain import pretrain
from flows.real_eval import real_eval_queue
from flows.sim_eval import sim_eval
from tasks.sim import demonstrations
from tasks.summary import workspace_report

TASK = "bottles:bottles=1"
DATASET = "sim-bottles1"


@flow(name="demo")
def demo(episodes: int = 40, pretrain_minutes: float = 12.0, pretrain_steps: int = 10_000, finetune_steps: int = 100,
         dagger_episodes: int = 2, dagger_steps: int = 60, trials: int = 10, seconds: float = 15.0,
         real_trials: int = 5, workers: int = 2) -> dict:
    """`pretrain_minutes`: the CPU time pretraining stops at (the tiny recipe, with a shorter vision stage: 750
    steps on 2000 placement renders), unless it reaches `pretrain_steps` first; `seconds`: the sim-time cap of an
    evaluation trial (the expert needs 3.5 to 8 s)."""
    ws = Workspace.from_env().create()
    raw = ws.data_dir / "sim-demos"
    demonstrations(TASK, episodes, str(raw), workers=workers)
    prepare_data([str(raw)], "recorder", DATASET, category="pick-and-place", val_fraction=0.15, workers=workers)
    stage = min(750, pretrain_steps // 4)
    base = pretrain(datasets=[DATASET], run_name="demo-pretrain", train=TrainConfig(
        steps=pretrain_steps, cpu_budget_s=60 * pretrain_minutes, vision_steps=stage, placement_task=TASK,
        placement_renders=min(2000, 32 * stage), eval_every=500, checkpoint_every=None,
        threads=1))["last"]  # one thread: its CPU budget is its wall time, beside whatever else the machine runs
    evaluation = {"trials": trials, "max_seconds": seconds, "workers": workers}  # on the held-out seeds
    sim_eval([base], [TASK], **evaluation)
    queue = real_eval_queue([base], [TASK], trials=real_trials)
    tuned = finetune(base, datasets=[DATASET], where="operator_id = 'op-careful'", run_name="demo-finetune",
                     train=FinetuneConfig(steps=finetune_steps, batch_size=16, lr=1e-4, warmup_steps=10,
                                          eval_every=finetune_steps, checkpoint_every=finetune_steps))["last"]
    round_ = dagger_round(tuned, TASK, episodes=dagger_episodes, eval_trials=trials, eval_seconds=seconds,
                          previous_datasets=[DATASET], workers=workers,
                          train=DaggerConfig(steps=dagger_steps, batch_size=16))
    checkpoints = [base, tuned, round_["new_checkpoint"]]
    scores = sim_eval(checkpoints, [TASK], **evaluation)["scores"]
    report = workspace_report(str(ws.catalog_path), str(ws.report_dir), str(ws.root))
    lines = [f"| {s['checkpoint_id']} | {s['trials']} | {s['progress']:.0%} | {s['strict_success']:.0%} |"
             for s in scores]
    succeeded = [s["checkpoint_id"] for s in scores if s["strict_success"]]
    create_markdown_artifact(key="demo", description="the demo's checkpoints and where to look", markdown="\n".join(
        ["| checkpoint | sim trials | progress | strict success |", "|---|---|---|---|", *lines, "",
         f"succeeded on a held-out trial: {', '.join(succeeded) or 'none'}", f"report: {report}",
         f"real-robot trials queued: {len(queue['queued'])} (abc real-eval next)"]))
    return {"checkpoints": checkpoints, "scores": scores, "succeeded": succeeded, "round": round_["round_id"],
            "intervention_ratio": round_["intervention_ratio"], "report": str(report),
            "videos": str(ws.evals_dir), "real_queue": queue["queued"]}
