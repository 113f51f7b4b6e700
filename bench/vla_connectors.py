"""ABC-VLA's connectors on equal terms: `python -m bench.vla_connectors [--episodes 20] [--cpu-minutes 5]
[--trials 12]`.

Expert demonstrations of `bottles` are recorded and prepared once; `vla-tiny` is then pretrained on them from
scratch with each connector (adaln, xattn, xattn-fast) in turn: the same data, data order and seeds, the same
recipe and the same CPU-time budget (every thread counted). Each run's last checkpoint, the scripted expert and
a do-nothing policy then run the same held-out seeds. Printed: per connector the steps the budget bought, the
losses, the mean sim progress and strict success with its 95 % interval (Wilson). The paper's ranking (aggregate
progress adaln 61.4 % > xattn + FAST 32.6 % > xattn 11.7 %, at scale) is the hypothesis this checks at a CPU's
budget, not a number it reproduces. `--home DIR` keeps the workspace: a rerun resumes each run and rescores.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from abc_core.models.policy import VLA_CONNECTORS
from abc_core.sim import EVAL_SEED
from bench.learning import TASK, bottles_task, budget_checkpoints, metric, run_references, success, trial_results
from bench.machine import machine_load, use_workspace

#: on a CPU budget of minutes: a short warmup and a cosine decay to the budget's end, at the tiny preset's LR
CPU_RECIPE = {"lr": 3e-4, "warmup_steps": 50, "schedule": "cosine", "batch_size": 16}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bottles", type=int, default=1, help="bottles per episode")
    parser.add_argument("--episodes", type=int, default=20, help="expert demonstrations")
    parser.add_argument("--cpu-minutes", type=float, default=5.0, help="training budget per connector, CPU time")
    parser.add_argument("--trials", type=int, default=12, help="held-out seeds per policy")
    parser.add_argument("--seconds", type=float, default=15.0, help="sim time cap per trial")
    parser.add_argument("--train", type=json.loads, default={}, metavar="JSON",
                        help="training settings over the CPU recipe, e.g. '{\"lr\": 1e-4}'")
    parser.add_argument("--home", type=Path, default=None, help="keep the workspace here (default: temporary)")
    args = parser.parse_args()
    console = Console(width=200)
    load_start = machine_load()
    budget_s = args.cpu_minutes * 60
    options, spec, dataset = bottles_task(args.bottles)
    with tempfile.TemporaryDirectory() as tmp:
        home = args.home or Path(tmp)
        use_workspace(home)
        from abc_core.sim.demos import generate
        from abc_core.train import TrainConfig
        from abc_core.workspace import Workspace
        from catalog import Catalog
        from flows.prepare_data import prepare_data
        from flows.pretrain import pretrain
        from flows.sim_eval import sim_eval

        stages: dict[str, float] = {}
        t0 = time.perf_counter()
        generate(TASK, args.episodes, home / "demos", operators=3, image_size=96, task_options=options)
        prepare_data([str(home / "demos")], "recorder", dataset, category="pick-and-place", val_fraction=0.1)
        stages["demonstrations and data"] = time.perf_counter() - t0
        catalog = Catalog(Workspace.from_env().catalog_path)
        prompt = catalog.rows("SELECT any_value(prompt) AS p FROM usable_episodes WHERE dataset = ?", [dataset])[0]["p"]

        runs = {}
        for connector in VLA_CONNECTORS:
            t0 = time.perf_counter()
            runs[connector] = pretrain(datasets=[dataset], preset="vla-tiny", conditioning=connector,
                                       run_name=f"vla-{connector}", train=TrainConfig(**{
                                           **CPU_RECIPE, "steps": 10 ** 7, "cpu_budget_s": budget_s,
                                           "eval_every": 100, "checkpoint_every": 100, **args.train}))
            stages[f"training {connector}"] = time.perf_counter() - t0
        last = {c: budget_checkpoints(catalog, r["run_id"], budget_s)[-1] for c, r in runs.items()}

        t0 = time.perf_counter()
        sim_eval([c["checkpoint_id"] for c in last.values()], [spec], trials=args.trials, seed=EVAL_SEED, videos=1,
                 max_seconds=args.seconds)
        refs = run_references(["expert", "do-nothing"], list(range(EVAL_SEED, EVAL_SEED + args.trials)),
                              args.seconds, options, prompt)
        stages["sim-eval"] = time.perf_counter() - t0

        table = Table(title=f"vla-tiny by connector: {args.episodes} expert episodes of bottles ({args.bottles}), "
                            f"{args.cpu_minutes:g} CPU-minutes each, {args.trials} held-out seeds, trials capped at "
                            f"{args.seconds:g} s")
        for column in ("connector", "CPU-min", "steps", "train loss", "val loss", "val action error", "progress",
                       "strict success [95% CI]"):
            table.add_column(column)
        for connector, c in last.items():
            s = success(trial_results(catalog, c["checkpoint_id"], spec, EVAL_SEED, args.trials))
            values = [metric(catalog, runs[connector]["run_id"], c["step"], n)
                      for n in ("train_loss", "val_loss", "val_action_error")]
            table.add_row(connector, f"{c['cpu_s'] / 60:.1f}", str(c["step"]),
                          *(f"{v:.4f}" if v is not None else "-" for v in values),
                          f"{s[0]:.0%}", f"{s[1]:.0%} [{s[2]:.0%}–{s[3]:.0%}]")
        for which in ("expert", "do-nothing"):
            s = success(refs[which])
            table.add_row(which, "", "", "", "", "", f"{s[0]:.0%}", f"{s[1]:.0%} [{s[2]:.0%}–{s[3]:.0%}]")
        console.print(table)
        console.print("stage wall times: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in stages.items()))
        console.print(f"machine load (1/5/15 min) at start {load_start}, at end {machine_load()}")


if __name__ == "__main__":
    main()
