"""DAgger benchmark: `python -m bench.dagger [--demos 4] [--pretrain-steps 150] [--episodes 2] [--steps 50]`.

On this CPU, in one run: expert demonstrations of `bottles` with one bottle are recorded and prepared, a `tiny`
policy is pretrained on them, then two DAgger rounds run back to back (the second starts from the first's
checkpoint). Printed: each round's wall time split into rollout (simulation and policy), recording (encoding
the episodes, summed over the parallel rollouts), data pipeline (ingest, re-encode, index), training and
evaluation (sim-eval before and after), its intervention ratio and the sim progress before and after, with the
machine's load at start and end. Everything lives in a temporary ABC_HOME.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

from bench.machine import machine_load, use_workspace


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=int, default=4)
    parser.add_argument("--pretrain-steps", type=int, default=150)
    parser.add_argument("--episodes", type=int, default=2, help="rollouts per round")
    parser.add_argument("--steps", type=int, default=50, help="training steps per round")
    parser.add_argument("--eval-trials", type=int, default=2)
    parser.add_argument("--eval-seconds", type=float, default=20.0)
    args = parser.parse_args()
    console = Console(width=200)
    load_start = machine_load()
    with tempfile.TemporaryDirectory() as home:
        use_workspace(Path(home))
        from abc_core.sim.demos import generate
        from abc_core.train import DaggerConfig, TrainConfig
        from flows.dagger_round import dagger_round
        from flows.prepare_data import prepare_data
        from flows.pretrain import pretrain

        demos = Path(home) / "demos"
        generate("bottles", args.demos, demos, operators=3, image_size=224, task_options={"bottles": 1})
        prepare_data([str(demos)], "recorder", "sim-bottles", category="pick-and-place", val_fraction=0.25)
        base = pretrain(datasets=["sim-bottles"], run_name="bench-base", train=TrainConfig(
            steps=args.pretrain_steps, batch_size=8, warmup_steps=10, eval_every=args.pretrain_steps,
            checkpoint_every=args.pretrain_steps))
        rounds, start = [], base["last"]
        for _ in range(2):
            row = dagger_round(start, episodes=args.episodes, eval_trials=args.eval_trials,
                               eval_seconds=args.eval_seconds,
                               train=DaggerConfig(steps=args.steps, batch_size=8, warmup_steps=5))
            rounds.append(row)
            start = row["new_checkpoint"]
    table = Table(title=f"DAgger rounds on this CPU ({args.episodes} rollouts, {args.steps} training steps each)")
    names = list(rounds[0]["timings"])
    for column in ("round", *names, "total (s)", "intervention ratio", "sim progress before → after"):
        table.add_column(column)
    for row in rounds:
        t = row["timings"]
        total = sum(v for k, v in t.items() if not k.startswith("recording"))
        table.add_row(str(row["round"]), *(f"{t[n]:.0f}" for n in names), f"{total:.0f}",
                      f"{row['intervention_ratio']:.0%}", f"{row['sim_before']:.2f} → {row['sim_after']:.2f}")
    console.print(table)
    console.print(f"machine load (1/5/15 min) at start {load_start}, at end {machine_load()}")


if __name__ == "__main__":
    main()
