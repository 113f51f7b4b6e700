"""DAgger benchmark: `python -m bench.dagger --home DIR [--checkpoint ID] [--episodes 20] [--trials 40]`.

Does a DAgger round improve a policy? It starts from a checkpoint of a `bench.learning` workspace (`--home`, the
same DIR that run kept) that succeeds on part of the held-out seeds: by default the one of that run's scored
checkpoints whose strict success is nearest 40 %. One round runs on this CPU, as `abc dagger` runs it: rollouts of
the policy with the scripted expert (`--expert`, an operator style; careful by default) taking over when it stalls
or strays (or, with `--push-m`, pushes the bottle), recorded and prepared, then training from the checkpoint on the
80:10:10 mixture (the parent's own data as its run drew it, the intervention segments, the rest of the round).
Printed: strict success and progress before and after over the same held-out seeds, with 95 % intervals (Wilson
per checkpoint; a paired bootstrap over seeds for the change), the intervention ratio, and the round's wall time by
stage, with the machine's load at start and end.
`--control` also trains from the same checkpoint with the same settings on its own data alone (no rollouts) and
scores it on the same seeds: the round's gain over that is what its rollouts taught, not its extra steps.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table
from scipy.stats import bootstrap

from abc_core.sim import EVAL_SEED
from bench.learning import SECONDS, success, trial_results
from bench.machine import machine_load, use_workspace


def starting_checkpoint(catalog, spec: str, trials: int, target: float = 0.4) -> str:
    """The learning run's checkpoint whose held-out strict success is nearest `target`."""
    rows = catalog.rows(
        "SELECT checkpoint_id, avg(CAST(strict_success AS DOUBLE)) AS s, count(*) AS n FROM trials "
        "WHERE task = ? AND mode = 'sim' AND status = 'scored' AND seed >= ? AND seed < ? "
        "AND checkpoint_id LIKE 'learning-%' GROUP BY checkpoint_id HAVING count(*) = ?",
        [spec, EVAL_SEED, EVAL_SEED + trials, trials])
    if not rows:
        raise SystemExit(f"no checkpoint of a bench.learning run has {trials} scored held-out trials of {spec} in "
                         "this workspace: run `python -m bench.learning --home DIR` first, or pass --checkpoint")
    return min(rows, key=lambda r: abs(r["s"] - target))["checkpoint_id"]


def trial_cap(catalog, checkpoint: str, spec: str, trials: int, asked: float | None) -> float | None:
    """The sim-time cap of the round's trials: as asked, else that of the starting checkpoint's scored held-out
    trials, so that they are not run again (a trial scored under another cap is), else bench.learning's."""
    if asked is not None:
        return asked
    caps = {settings.get("max_seconds") for (_, seed), settings in catalog.scored_sim_trials([checkpoint], spec).items()
            if EVAL_SEED <= seed < EVAL_SEED + trials}
    return caps.pop() if len(caps) == 1 else SECONDS


def moved_at_interventions(catalog, dataset: str) -> np.ndarray:
    """For each intervention segment of a round's `dataset`: how far (cm, in the table's plane) the first object
    had moved from where it started when the expert took over. A head that holds where the objects start is
    given that start for the whole segment, while the expert acts on where the object is now."""
    from abc_core.data.idle import runs
    from abc_core.formats.recorder import interventions
    from abc_core.formats.source import source_path
    from abc_core.video.cache import CacheEpisode

    sources = catalog.episode_sources(dataset)
    moved = []
    for row in catalog.select_episodes(datasets=[dataset]):
        flags = interventions(source_path(sources[row["episode_id"]])[0])
        world = CacheEpisode(row["cache_uri"]).environment_state()
        moved += [100 * float(np.linalg.norm(world[a, :2] - world[0, :2])) for a, _ in runs(flags, True)]
    return np.array(moved)


def control(catalog, start: str, train) -> str:
    """Train from `start` as a round would (`train`, a DaggerConfig), on the data the checkpoint's run was trained
    on, drawn as that run drew it, and nothing else; the last checkpoint. A rerun resumes the same run."""
    from prefect import flow

    from tasks.dagger import trained_on
    from tasks.train import digest, parent_checkpoint, run_training

    parent = parent_checkpoint(start)
    job = trained_on(catalog, start)
    data = {"train": [asdict(e) for e in job.train_episodes], "val": [asdict(e) for e in job.val_episodes]}
    run_id = f"control-{digest({'checkpoint': start, 'train': train.__dict__})}"
    trained = flow(name="dagger-control", validate_parameters=False)(run_training)
    return trained("finetune", run_id, parent.policy, train, data, mixture=job.mixture,
                   selection={"control_of": start}, parent=parent)["last"]


def paired_change(before: list, after: list):
    """Mean change in strict success over the same seeds, and its 95 % interval (a paired bootstrap)."""
    b, a = (np.array([float(s) for _, s in r]) for r in (before, after))
    interval = bootstrap((b, a), lambda x, y: np.mean(y - x), paired=True, vectorized=False, n_resamples=10_000,
                         confidence_level=0.95, method="percentile", random_state=0).confidence_interval
    return a.mean() - b.mean(), interval


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--home", type=Path, required=True, help="a bench.learning workspace")
    parser.add_argument("--checkpoint", default=None, help="where the round starts (default: nearest 40 %% success)")
    parser.add_argument("--bottles", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=20, help="rollouts in the round")
    parser.add_argument("--trials", type=int, default=40, help="held-out seeds before and after")
    parser.add_argument("--seconds", type=float, default=None, help="sim time cap per trial and rollout (default: "
                        "the cap the starting checkpoint's held-out trials had, so that they are not run again)")
    parser.add_argument("--steps", type=int, default=400, help="training steps of the round")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--push-m", type=float, default=None, help="the expert takes over when the policy has "
                        "pushed the bottle this far (m) along the table (default: never)")
    parser.add_argument("--miss-s", type=float, default=None, help="the expert takes over when a hand the policy "
                        "closed still holds nothing this long (s) after (default: bottles' 1 s; 0: never)")
    parser.add_argument("--expert", default="careful", help="the operator style of the scripted expert that takes "
                        "over: careful, fast or sloppy (abc_core.sim.experts.STYLES)")
    parser.add_argument("--seed", type=int, default=None, help="the rollouts' first seed (default: the round's "
                        "block of DAgger seeds); the same settings with another seed are another round, a replicate")
    parser.add_argument("--workers", type=int, default=2, help="sim processes for rollouts and evaluation")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads of the round's training (default: the cores this process may use)")
    parser.add_argument("--control", action="store_true", help="also train as the round does on the checkpoint's "
                        "own data alone, and score that on the same seeds")
    args = parser.parse_args()
    console = Console(width=200)
    load_start = machine_load()
    use_workspace(args.home)
    from abc_core.train import DaggerConfig
    from abc_core.workspace import Workspace
    from catalog import Catalog
    from flows.dagger_round import dagger_round
    from flows.sim_eval import sim_eval

    spec = f"bottles:bottles={args.bottles}"
    catalog = Catalog(Workspace.from_env().catalog_path)
    start = args.checkpoint or starting_checkpoint(catalog, spec, args.trials)
    seconds = trial_cap(catalog, start, spec, args.trials, args.seconds)
    train = DaggerConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup_steps=20,
                         threads=args.threads)
    row = dagger_round(start, spec, episodes=args.episodes, seed=args.seed, eval_trials=args.trials,
                       eval_seconds=seconds, expert=args.expert, push_m=args.push_m, miss_s=args.miss_s,
                       workers=args.workers, train=train)
    rows = {start: trial_results(catalog, start, spec, EVAL_SEED, args.trials),
            row["new_checkpoint"]: trial_results(catalog, row["new_checkpoint"], spec, EVAL_SEED, args.trials)}
    before, after = rows[start], rows[row["new_checkpoint"]]
    comparisons = [("change in strict success", before)]
    if args.control:
        t0 = time.perf_counter()
        alone = control(catalog, start, train)
        sim_eval([alone], [spec], trials=args.trials, seed=EVAL_SEED, videos=0, workers=args.workers,
                 max_seconds=seconds)
        rows[f"{alone} (no rollouts)"] = trial_results(catalog, alone, spec, EVAL_SEED, args.trials)
        comparisons.append(("the round against the same training without rollouts", rows[f"{alone} (no rollouts)"]))
        row["timings"]["control (training and evaluation)"] = time.perf_counter() - t0

    table = Table(title=f"one DAgger round on bottles ({args.bottles}) from {start}: {args.episodes} rollouts, "
                        f"{args.steps} steps at batch {args.batch_size}, LR {args.lr:g}; {args.trials} held-out seeds")
    for column in ("checkpoint", "progress", "strict success [95% CI]"):
        table.add_column(column)
    for name, results in rows.items():
        s = success(results)
        table.add_row(name, f"{s[0]:.0%}", f"{s[1]:.0%} [{s[2]:.0%}–{s[3]:.0%}]")
    console.print(table)
    for what, base in comparisons:
        mean, interval = paired_change(base, after)
        verdict = ("an improvement beyond its interval" if interval.low > 0 else
                   "a loss beyond its interval" if interval.high < 0 else "not beyond its interval")
        console.print(f"{what}: {mean:+.0%} [95% CI {interval.low:+.0%} to {interval.high:+.0%}, paired over "
                      f"seeds]: {verdict}")
    console.print(f"intervention ratio {row['intervention_ratio']:.0%} of {row['steps']} rollout steps; round "
                  "wall time by stage: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in row["timings"].items()))
    moved = moved_at_interventions(catalog, row["dataset"])
    if len(moved):
        console.print(f"where the expert took over, the bottle had moved from its start by {np.median(moved):.1f} cm "
                      f"(median; over 1 cm in {(moved > 1).sum()} of {len(moved)} segments, the largest "
                      f"{moved.max():.1f} cm)")
    console.print(f"machine load (1/5/15 min) at start {load_start}, at end {machine_load()}")


if __name__ == "__main__":
    main()
