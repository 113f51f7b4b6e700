"""Learning benchmark: `python -m bench.learning [--episodes 100] [--cpu-minutes 60] [--trials 20]`.

Does the pipeline learn? Expert demonstrations of `bottles` with one bottle (the three operator styles in turn)
are recorded and prepared; the `tiny` preset is pretrained on them from scratch until it has used a fixed CPU
time budget (every thread counted); then checkpoints taken at about a quarter, half and all of the budget, the
scripted expert and a do-nothing policy each run the same held-out seeds (never a demonstration's seed), each
trial capped at `--seconds` of sim time (the expert needs 3.5 to 8 s). Printed: mean progress and strict success
per policy, the share of the expert's progress reached, the training and validation losses at each checkpoint,
the last checkpoint's scores on demonstration seeds (what it fits, beside what it generalizes to), and the time
each stage took, with the machine's load. `--home DIR` keeps the workspace: a rerun resumes.
"""

from __future__ import annotations

import argparse
import multiprocessing
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from abc_core.sim import DEMO_SEED, EVAL_SEED
from bench.machine import machine_load, use_workspace

TASK, OPTIONS = "bottles", {"bottles": 1}
SPEC = "bottles:bottles=1"  #: how sim-eval and the catalog name this variant


def reference_trial(job: tuple[str, int, float]) -> tuple[float, bool]:
    """One trial of the expert (styles in turn, as in the demonstrations) or of the do-nothing policy."""
    import torch

    from abc_core.eval.sim import ExpertPolicy, IdlePolicy, run_trial
    from abc_core.sim.experts import STYLES

    torch.set_num_threads(1)
    which, seed, seconds = job
    styles = list(STYLES)
    make = (lambda env: ExpertPolicy(env, styles[seed % len(styles)], seed)) if which == "expert" else (
        lambda env: IdlePolicy())
    result = run_trial(TASK, seed, make, task_options=OPTIONS, max_seconds=seconds)
    return result.progress, result.strict_success


def references(seeds: list[int], seconds: float) -> dict[str, tuple[float, float]]:
    jobs = [(which, s, seconds) for which in ("expert", "do-nothing") for s in seeds]
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("forkserver")) as pool:
        results = list(pool.map(reference_trial, jobs))
    out = {}
    for i, which in enumerate(("expert", "do-nothing")):
        part = results[i * len(seeds): (i + 1) * len(seeds)]
        out[which] = (float(np.mean([p for p, _ in part])), float(np.mean([s for _, s in part])))
    return out


def budget_checkpoints(catalog, run_id: str, budget_s: float) -> list[dict]:
    """The run's checkpoints nearest a quarter, a half and all of the CPU budget (by the CPU time logged)."""
    rows = catalog.rows(
        "SELECT c.checkpoint_id, c.step, m.value AS cpu_s FROM checkpoints c JOIN train_metrics m "
        "ON m.run_id = c.run_id AND m.step = c.step AND m.name = 'cpu_s' WHERE c.run_id = ? ORDER BY c.step",
        [run_id])
    chosen = []
    for fraction in (0.25, 0.5, 1.0):
        best = min(rows, key=lambda r: abs(r["cpu_s"] - fraction * budget_s))
        if best not in chosen:
            chosen.append(best)
    return chosen


def scores(catalog, checkpoint_id: str, seed: int, trials: int) -> dict:
    """Mean progress and strict success of a checkpoint's sim trials on seeds seed..seed+trials-1."""
    return catalog.rows("SELECT avg(progress) AS progress, avg(CAST(strict_success AS DOUBLE)) AS strict_success "
                        "FROM trials WHERE checkpoint_id = ? AND task = ? AND mode = 'sim' AND status = 'scored' "
                        "AND seed >= ? AND seed < ?", [checkpoint_id, SPEC, seed, seed + trials])[0]


def metric(catalog, run_id: str, step: int, name: str) -> float | None:
    """`name` at `step`, or its last value logged before (train loss is logged every few steps)."""
    rows = catalog.rows("SELECT value FROM train_metrics WHERE run_id = ? AND name = ? AND step <= ? "
                        "ORDER BY step DESC LIMIT 1", [run_id, name, step])
    return rows[0]["value"] if rows else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100, help="expert demonstrations")
    parser.add_argument("--cpu-minutes", type=float, default=60.0, help="training budget, CPU time")
    parser.add_argument("--trials", type=int, default=20, help="held-out seeds per policy")
    parser.add_argument("--seconds", type=float, default=30.0, help="sim time cap per trial")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--home", type=Path, default=None, help="keep the workspace here (default: temporary)")
    args = parser.parse_args()
    console = Console(width=200)
    load_start = machine_load()
    budget_s = args.cpu_minutes * 60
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

        stages = {}
        t0 = time.perf_counter()
        demos = home / "demos"
        generate(TASK, args.episodes, demos, operators=3, image_size=224, task_options=OPTIONS)
        stages["demonstrations"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        prepare_data([str(demos)], "recorder", "sim-bottles1", category="pick-and-place", val_fraction=0.1)
        stages["data pipeline"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        run = pretrain(datasets=["sim-bottles1"], run_name="learning", train=TrainConfig(
            steps=1_000_000, cpu_budget_s=budget_s, batch_size=args.batch_size, lr=args.lr, warmup_steps=200,
            eval_every=250, checkpoint_every=250, keep_best=1000))
        stages["training"] = time.perf_counter() - t0
        catalog = Catalog(Workspace.from_env().catalog_path)
        chosen = budget_checkpoints(catalog, run["run_id"], budget_s)
        t0 = time.perf_counter()
        sim_eval([c["checkpoint_id"] for c in chosen], [SPEC], trials=args.trials, seed=EVAL_SEED, videos=2,
                 max_seconds=args.seconds)
        # the last checkpoint once more on demonstration seeds: what it fits against what it generalizes to
        seen = min(args.trials, args.episodes)
        sim_eval([chosen[-1]["checkpoint_id"]], [SPEC], trials=seen, seed=DEMO_SEED, videos=0, max_seconds=args.seconds)
        stages["sim-eval (policy)"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        refs = references(list(range(EVAL_SEED, EVAL_SEED + args.trials)), args.seconds)
        stages["sim-eval (expert, do-nothing)"] = time.perf_counter() - t0
        samples = catalog.rows("SELECT count(*) AS n, sum(num_steps) AS frames FROM usable_episodes "
                               "WHERE dataset = 'sim-bottles1'")[0]

        expert_progress = refs["expert"][0]
        table = Table(title=f"tiny preset on {args.episodes} expert episodes of bottles (1 bottle), "
                            f"{args.cpu_minutes:.0f} CPU-minute budget, {args.trials} held-out seeds, "
                            f"trials capped at {args.seconds:.0f} s")
        for column in ("policy", "CPU-min", "steps", "samples seen", "train loss", "val loss",
                       "val action error", "progress", "strict success", "share of expert progress"):
            table.add_column(column)
        for c in chosen:
            s = scores(catalog, c["checkpoint_id"], EVAL_SEED, args.trials)
            values = [metric(catalog, run["run_id"], c["step"], n)
                      for n in ("train_loss", "val_loss", "val_action_error")]
            share = s["progress"] / expert_progress if expert_progress else float("nan")
            table.add_row(c["checkpoint_id"], f"{c['cpu_s'] / 60:.1f}", str(c["step"]),
                          str(c["step"] * args.batch_size),
                          *(f"{v:.4f}" if v is not None else "-" for v in values),
                          f"{s['progress']:.0%}", f"{s['strict_success']:.0%}", f"{share:.0%}")
        s = scores(catalog, chosen[-1]["checkpoint_id"], DEMO_SEED, seen)
        table.add_row(f"{chosen[-1]['checkpoint_id']} on {seen} demonstration seeds", "", "", "", "", "", "",
                      f"{s['progress']:.0%}", f"{s['strict_success']:.0%}",
                      f"{s['progress'] / expert_progress:.0%}" if expert_progress else "-")
        for which, (progress, success) in refs.items():
            table.add_row(which, "", "", "", "", "", "", f"{progress:.0%}", f"{success:.0%}",
                          f"{progress / expert_progress:.0%}" if expert_progress else "-")
        console.print(table)
        console.print(f"data: {samples['n']} usable episodes, {samples['frames']} frames; stage wall times: "
                      + ", ".join(f"{k} {v / 60:.1f} min" for k, v in stages.items()))
        console.print(f"rollout videos: {Workspace.from_env().evals_dir}" if args.home else
                      "rollout videos: pass --home DIR to keep them")
        console.print(f"machine load (1/5/15 min) at start {load_start}, at end {machine_load()}")


if __name__ == "__main__":
    main()
