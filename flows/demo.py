"""demo: the whole DAG on a CPU in minutes. Expert demonstrations in simulation → prepare-data → pretrain (tiny)
→ sim-eval → real-eval queue → finetune → a DAgger round → sim-eval of every checkpoint, then the workspace
report. Every stage is idempotent, so a rerun resumes where the last one stopped."""

from __future__ import annotations

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from abc_core.demo import DemoConfig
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
def demo(settings: DemoConfig = DemoConfig()) -> dict:
    """The whole DAG at the sizes of `settings` (abc_core.demo.DemoConfig: the `abc demo` options)."""
    s = settings
    ws = Workspace.from_env().create()
    raw = ws.data_dir / "sim-demos"
    demonstrations(TASK, s.episodes, str(raw), workers=s.workers)
    prepare_data([str(raw)], "recorder", DATASET, category="pick-and-place", val_fraction=0.15, workers=s.workers)
    stage = min(750, s.pretrain_steps // 4)
    base = pretrain(datasets=[DATASET], run_name="demo-pretrain", train=TrainConfig(
        steps=s.pretrain_steps, cpu_budget_s=60 * s.pretrain_minutes, vision_steps=stage, placement_task=TASK,
        placement_renders=min(2000, 32 * stage), eval_every=500, checkpoint_every=None,
        threads=1))["last"]  # one thread: its CPU budget is its wall time, beside whatever else the machine runs
    evaluation = {"trials": s.trials, "max_seconds": s.seconds, "workers": s.workers}  # on the held-out seeds
    sim_eval([base], [TASK], **evaluation)
    queue = real_eval_queue([base], [TASK], trials=s.real_trials)
    tuned = finetune(base, datasets=[DATASET], where="operator_id = 'op-careful'", run_name="demo-finetune",
                     train=FinetuneConfig(steps=s.finetune_steps, batch_size=16, lr=1e-4, warmup_steps=10,
                                          eval_every=s.finetune_steps, checkpoint_every=s.finetune_steps))["last"]
    round_ = dagger_round(tuned, TASK, episodes=s.dagger_episodes, eval_trials=s.trials, eval_seconds=s.seconds,
                          previous_datasets=[DATASET], workers=s.workers,
                          train=DaggerConfig(steps=s.dagger_steps, batch_size=16))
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
