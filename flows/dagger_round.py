"""dagger-round: roll out the current policy with the scripted expert watching (unattended in sim: it takes
over through a simulated passive leader when progress stalls, the policy strays, or, where asked, it pushes an
object), or take the rollouts an operator collected on a station (`abc robot dagger`), record every rollout,
prepare the episodes, continue training from the current checkpoint on the 80:10:10 mixture (previous data, this
round's intervention segments, the rest of the round), score both checkpoints in sim, record the round.
A rerun with the same parameters resumes: recorded rollouts, prepared episodes, training and scored trials
are all kept."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger

from abc_core.sim import EVAL_SEED
from abc_core.sim.tasks import make_task, parse_task
from abc_core.train import DaggerConfig
from abc_core.workspace import Workspace
from flows.prepare_data import prepare_data
from tasks.dagger import Stopwatch, collected_rollouts, mixture_parts, plan_round, record_round, rollouts
from tasks.evaluate import evaluate_checkpoints
from tasks.train import parent_checkpoint, run_training


@flow(name="dagger-round")
def dagger_round(checkpoint: str | None = None, task: str = "bottles:bottles=1", episodes: int = 4,
                 seed: int | None = None, eval_trials: int = 4, eval_seconds: float | None = None,
                 previous_where: str | None = None, previous_datasets: list[str] | None = None,
                 expert: str = "careful", stall_s: float | None = None, stray_s: float = 0.5,
                 push_m: float | None = None, miss_s: float | None = None, prefix: int = 1, horizon: int = 8,
                 image_size: int = 224, workers: int = 2, train: DaggerConfig = DaggerConfig(),
                 collected: str | None = None) -> dict:
    """`checkpoint`: where the round starts (default: the newest round's result for this task). `seed`: the rollouts'
    first seed (default: round r takes DAgger block r, so that no round replays another's placements).
    `previous_where`, `previous_datasets`: the earlier data, as SQL (train split); by default the data the parent
    checkpoint was trained on, drawn as its run drew it. `stall_s`, `stray_s`, `push_m`, `miss_s`: when the
    expert takes over (abc_core.dagger.sim.TeleopTrigger; stall_s and miss_s None: the task's own, push_m
    None and miss_s 0: never on a push or a missed grasp). `train`: the training settings (a partial dict is filled
    from the DAgger recipe). `collected`: a folder of episodes collected on a station (`abc robot dagger`) that
    the round trains from instead of its own sim rollouts."""
    name, options = parse_task(task)
    sim_task = make_task(name, **options)
    stall_s, miss_s = stall_s or sim_task.stall_s, sim_task.miss_s if miss_s is None else miss_s
    plan = plan_round(checkpoint, task, episodes, seed, {"train": train.__dict__, "expert": expert,
                                                          "stall_s": stall_s, "stray_s": stray_s,
                                                          "push_m": push_m, "miss_s": miss_s,
                                                          "collected": collected})
    parent = parent_checkpoint(plan["checkpoint"])
    runner = {"prefix": prefix, "horizon": horizon, "expert": expert, "stall_s": stall_s, "stray_s": stray_s,
              "push_m": push_m, "miss_s": miss_s, "max_seconds": eval_seconds}
    evaluation = dict(tasks=[task], trials=eval_trials, seed=EVAL_SEED, videos=1, runner=runner, workers=workers)
    out = Workspace.from_env().create().data_dir / "dagger" / plan["round_id"]
    clock = Stopwatch()
    with clock("evaluation"):
        before = evaluate_checkpoints({parent.checkpoint_id: parent.path}, **evaluation)
    if collected:
        out, recorded = Path(collected), collected_rollouts(collected)
    else:
        with clock("rollout"):
            recorded = rollouts(parent.path, task, plan["seeds"], str(out), plan["round_id"], image_size, runner,
                                workers)
    with clock("data pipeline"):
        prepare_data([str(out)], "recorder", plan["dataset"], category="pick-and-place", val_fraction=0.0,
                     image_size=image_size)
        parts = mixture_parts(plan["dataset"], parent.checkpoint_id, previous_where, previous_datasets)
    with clock("training"):
        new = run_training("dagger", plan["round_id"], parent.policy, train, parts, mixture=parts["weights"],
                           selection={"round": plan["number"], "dataset": plan["dataset"]}, parent=parent)["last"]
    with clock("evaluation"):
        after = evaluate_checkpoints({new: parent_checkpoint(new).path}, **evaluation)
    row = record_round(plan, task, parent.checkpoint_id, new, recorded, parts["weights"], before, after)
    clock.seconds["recording (within rollout, summed over workers)"] = sum(r.get("recording_s", 0) for r in recorded)
    get_run_logger().info("round %d: %.0f%% of %d steps under intervention; took %s", plan["number"],
                          100 * row["intervention_ratio"], row["steps"], clock.rounded())
    return row | {"timings": clock.seconds}
