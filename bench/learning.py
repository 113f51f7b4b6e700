"""Learning benchmark: `python -m bench.learning [--bottles 1] [--episodes 100] [--cpu-minutes 60] [--trials 40]
[--privileged]`.

Does the pipeline learn? Expert demonstrations of `bottles` (the three operator styles in turn) are recorded and
prepared; the `tiny` preset is pretrained on them from scratch with its recipe until it has used a fixed CPU time
budget (every thread counted); then checkpoints taken at about a quarter, half and all of the budget, the
scripted expert and a do-nothing policy each run the same held-out seeds (never a demonstration's seed), each
trial capped at `--seconds` of sim time. `--privileged` trains the privileged-state ablation beside it (the
bottles' starting poses in place of images, same head, loss, sampler and runner, same CPU budget on the other
core) and scores it at the full budget on the same seeds: it tells a vision failure from a control failure.
Printed: mean progress and strict success with its 95 % interval (Wilson) per policy, the share of the expert's
progress, the losses at each checkpoint and how far its environment-state readout puts the bottle in the
held-out trials' first frames (cm), the time each stage took and the machine's load; `--plot` gets strict
success against CPU-minutes as a PNG. `--fit-trials N` scores the last checkpoint on N demonstration seeds too
(what it fits, beside what it generalizes to). `--home DIR` keeps the workspace: a rerun resumes. For an
ablation, `--train JSON` and `--policy JSON` change settings of the recipe and fields of the preset, and
`--run-name NAME` trains it as another run of the same workspace, on the same data.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table
from scipy.stats import binomtest

from abc_core.sim import DEMO_SEED, EVAL_SEED
from bench.machine import machine_load, use_workspace

TASK = "bottles"
FRACTIONS = (0.25, 0.5, 1.0)
SECONDS = 25.0  #: sim-time cap of a trial


def bottles_task(bottles: int) -> tuple[dict, str, str]:
    """The bottles task with `bottles` bottles: its options, its sim-eval spec and its dataset's name."""
    return {"bottles": bottles}, f"{TASK}:bottles={bottles}", f"sim-bottles{bottles}"


def pool(workers: int = 2) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("forkserver"))


def reference_trial(job: tuple[str, int, float, dict, str]) -> tuple[float, bool]:
    """One trial of the expert (styles in turn, as in the demonstrations), the do-nothing policy, or a saved
    privileged policy (`which` is its file)."""
    import torch

    from abc_core.eval.sim import ExpertPolicy, IdlePolicy, run_trial
    from abc_core.sim.experts import STYLES
    from bench import privileged

    torch.set_num_threads(1)
    which, seed, seconds, options, prompt = job
    styles = list(STYLES)
    if which == "expert":
        def make(env):
            return ExpertPolicy(env, styles[seed % len(styles)], seed)
    elif which == "do-nothing":
        def make(env):
            return IdlePolicy()
    else:
        def make(env):
            return privileged.load(which, prompt, env, seed)
    result = run_trial(TASK, seed, make, task_options=options, max_seconds=seconds)
    return result.progress, result.strict_success


def run_references(policies: list[str], seeds: list[int], seconds: float, options: dict, prompt: str
                   ) -> dict[str, list[tuple[float, bool]]]:
    jobs = [(which, s, seconds, options, prompt) for which in policies for s in seeds]
    with pool() as workers:
        results = list(workers.map(reference_trial, jobs))
    return {which: results[i * len(seeds): (i + 1) * len(seeds)] for i, which in enumerate(policies)}


def budget_checkpoints(catalog, run_id: str, budget_s: float) -> list[dict]:
    """The run's checkpoints nearest a quarter, a half and all of the CPU budget (by the CPU time logged)."""
    rows = catalog.rows(
        "SELECT c.checkpoint_id, c.step, m.value AS cpu_s FROM checkpoints c JOIN train_metrics m "
        "ON m.run_id = c.run_id AND m.step = c.step AND m.name = 'cpu_s' WHERE c.run_id = ? ORDER BY c.step",
        [run_id])
    chosen = []
    for fraction in FRACTIONS:
        best = min(rows, key=lambda r: abs(r["cpu_s"] - fraction * budget_s))
        if best not in chosen:
            chosen.append(best)
    return chosen


def trial_results(catalog, checkpoint_id: str, spec: str, seed: int, trials: int) -> list[tuple[float, bool]]:
    return [(r["progress"], r["strict_success"]) for r in catalog.rows(
        "SELECT progress, strict_success FROM trials WHERE checkpoint_id = ? AND task = ? AND mode = 'sim' "
        "AND status = 'scored' AND seed >= ? AND seed < ? ORDER BY seed", [checkpoint_id, spec, seed, seed + trials])]


def first_frame_error(folder: str, train: list, spec: str, trials: int) -> str:
    """How far (cm, RMS over the held-out trials and every bottle, in x and y) the checkpoint's environment-state
    readout puts the bottles in each trial's first frame, rendered as a demonstration records it (both arms at
    home): where the policy must find them before it has moved, what its vision knows of where to reach. "-" where
    the policy has no readout."""
    import torch

    from abc_core.data.dataset import environment_stats
    from abc_core.layout import OBJECT_POSE, environment_target
    from abc_core.train import load_checkpoint
    from abc_core.train.placements import PlacementRenders

    torch.set_num_threads(1)
    saved = load_checkpoint(folder)
    policy, c = saved.policy.eval(), saved.policy.config
    if not c.aux_state_weight:
        return "-"
    stats = environment_stats(train, c.environment_target, c.environment_at)  # what the run normalized it with
    held = PlacementRenders.render(spec, trials, c.image_size, c.environment_target, stats, first_seed=EVAL_SEED)
    with torch.no_grad():
        estimate = policy.aux_state(policy.summaries(held.images(np.arange(trials)))[0].flatten(1))
    error = stats.unnormalize(estimate.double().numpy()) - stats.unnormalize(held.targets.astype(np.float64))
    per_object = environment_target(np.eye(1, OBJECT_POSE, 3), c.environment_target).shape[1]
    error = error.reshape(trials, -1, per_object)  # every object's block begins x, y, z
    x, y = 100 * np.sqrt(np.mean(error[..., :2] ** 2, axis=(0, 1)))
    return f"{x:.1f}, {y:.1f}"


def metric(catalog, run_id: str, step: int, name: str) -> float | None:
    """`name` at `step`, or its last value logged before (train loss is logged every few steps)."""
    rows = catalog.rows("SELECT value FROM train_metrics WHERE run_id = ? AND name = ? AND step <= ? "
                        "ORDER BY step DESC LIMIT 1", [run_id, name, step])
    return rows[0]["value"] if rows else None


def success(results: list[tuple[float, bool]]) -> tuple[float, float, float, float]:
    """(mean progress, strict success, its 95 % Wilson interval low, high)."""
    k, n = sum(bool(s) for _, s in results), len(results)
    ci = binomtest(k, n).proportion_ci(0.95, method="wilson")
    return float(np.mean([p for p, _ in results])), k / n, ci.low, ci.high


def plot(curves: dict[str, list[tuple[float, tuple]]], flat: dict[str, tuple], title: str, path: Path) -> Path:
    """Strict success (with its interval) and mean progress against CPU-minutes per trained policy, side by side
    (with several bottles, progress is what moves first); references as lines. Each later policy is drawn 0.8
    CPU-minutes to the right, so that equal points at the same budget stay apart."""
    from abc_core.plots import pyplot, save_png

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, which, label in ((axes[0], 1, "strict success"), (axes[1], 0, "mean progress")):
        for i, (name, points) in enumerate(curves.items()):
            x = [m + 0.8 * i for m, _ in points]
            y = np.array([s[which] for _, s in points])
            err = 100 * np.array([[s[1] - s[2], s[3] - s[1]] for _, s in points]).T if which == 1 else None
            ax.errorbar(x, 100 * y, yerr=err, marker="o", capsize=4, label=name)
        for (name, s), style in zip(flat.items(), ("--", ":"), strict=False):
            ax.axhline(100 * s[which], linestyle=style, color="grey", label=f"{name} ({s[which]:.0%})")
        ax.set(xlabel="training CPU-minutes", ylabel=f"{label} on held-out seeds (%)", ylim=(-3, 103))
        ax.set_xlim(left=0)
        ax.legend(loc="best")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bottles", type=int, default=1, help="bottles per episode (the paper's task has 6)")
    parser.add_argument("--episodes", type=int, default=100, help="expert demonstrations")
    parser.add_argument("--cpu-minutes", type=float, default=60.0, help="training budget, CPU time")
    parser.add_argument("--trials", type=int, default=40, help="held-out seeds per policy")
    parser.add_argument("--seconds", type=float, default=SECONDS, help="sim time cap per trial")
    parser.add_argument("--fit-trials", type=int, default=0,
                        help="the last checkpoint on this many demonstration seeds too")
    parser.add_argument("--backbone", default=None, help="vit or resnet (default: the tiny preset's)")
    parser.add_argument("--privileged", action="store_true", help="train and score the privileged-state ablation")
    parser.add_argument("--train", type=json.loads, default={}, metavar="JSON",
                        help='training settings other than the recipe\'s, e.g. \'{"lr": 1e-3}\'')
    parser.add_argument("--policy", type=json.loads, default={}, metavar="JSON",
                        help='PolicyConfig fields other than the preset\'s, e.g. \'{"flow_draws": 1}\'')
    parser.add_argument("--run-name", default=None, help="the training run (default: learning-BOTTLES); another "
                        "name trains another run in the same workspace, on the same data")
    parser.add_argument("--plot", type=Path, default=Path("bench-learning.png"), help="success-vs-CPU plot")
    parser.add_argument("--home", type=Path, default=None, help="keep the workspace here (default: temporary)")
    args = parser.parse_args()
    console = Console(width=220)
    load_start = machine_load()
    budget_s = args.cpu_minutes * 60
    options, spec, dataset = bottles_task(args.bottles)
    held_out = list(range(EVAL_SEED, EVAL_SEED + args.trials))
    with tempfile.TemporaryDirectory() as tmp:
        home = args.home or Path(tmp)
        use_workspace(home)
        from abc_core.data.dataset import EpisodeRef
        from abc_core.data.norm import compute_norm_stats
        from abc_core.sim.demos import generate
        from abc_core.train import TrainConfig
        from abc_core.video.cache import CacheEpisode
        from abc_core.workspace import Workspace
        from bench import privileged
        from catalog import Catalog
        from flows.prepare_data import prepare_data
        from flows.pretrain import pretrain
        from flows.sim_eval import sim_eval

        stages = {}
        t0 = time.perf_counter()
        demos = home / "demos"
        generate(TASK, args.episodes, demos, operators=3, image_size=224, task_options=options)
        stages["demonstrations"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        prepare_data([str(demos)], "recorder", dataset, category="pick-and-place", val_fraction=0.1)
        stages["data pipeline"] = time.perf_counter() - t0
        catalog = Catalog(Workspace.from_env().catalog_path)
        prompt = catalog.rows("SELECT any_value(prompt) AS p FROM usable_episodes WHERE dataset = ?", [dataset])[0]["p"]

        train = [EpisodeRef(**r) for r in catalog.select_episodes(datasets=[dataset], split="train")]

        t0 = time.perf_counter()
        ablation = None
        if args.privileged:  # on the second core, while the image policy trains on the first
            norm = compute_norm_stats((CacheEpisode(e.cache_uri).states_actions() for e in train),
                                      space=privileged.privileged_policy(args.bottles, args.policy).config.action_space)
            workers = pool(1)
            ablation = workers.submit(privileged.train, train, norm, TASK, options, budget_s, (1.0,),
                                      home / "privileged", overrides=args.policy)
        run = pretrain(datasets=[dataset], run_name=args.run_name or f"learning-{args.bottles}",
                       backbone=args.backbone, policy=args.policy, train=TrainConfig(**{
                           "steps": 10 ** 7, "cpu_budget_s": budget_s, "eval_every": 250, "checkpoint_every": 250,
                           "keep_best": 10 ** 4, "threads": 1 if args.privileged else None,
                           "placement_task": spec, **args.train}))
        saved = ablation.result() if ablation else []
        if ablation:
            workers.shutdown()
        stages["training"] = time.perf_counter() - t0
        chosen = budget_checkpoints(catalog, run["run_id"], budget_s)

        t0 = time.perf_counter()
        sim_eval([c["checkpoint_id"] for c in chosen], [spec], trials=args.trials, seed=EVAL_SEED, videos=2,
                 max_seconds=args.seconds)
        seen = min(args.fit_trials, args.episodes)
        if seen:
            sim_eval([chosen[-1]["checkpoint_id"]], [spec], trials=seen, seed=DEMO_SEED, videos=0,
                     max_seconds=args.seconds)
        stages["sim-eval (policy)"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        refs = run_references(["expert", "do-nothing", *(s["path"] for s in saved)], held_out, args.seconds, options,
                              prompt)
        stages["sim-eval (expert, do-nothing, privileged)"] = time.perf_counter() - t0
        samples = catalog.rows("SELECT count(*) AS n, sum(num_steps) AS frames FROM usable_episodes "
                               "WHERE dataset = ?", [dataset])[0]

        expert = success(refs["expert"])
        table = Table(title=f"tiny preset ({run['run_id']}) on {args.episodes} expert episodes of bottles "
                            f"({args.bottles} bottle{'s' if args.bottles > 1 else ''}), {args.cpu_minutes:.0f} "
                            f"CPU-minute budget, {args.trials} held-out seeds, trials capped at {args.seconds:.0f} s")
        for column in ("policy", "CPU-min", "steps", "train loss", "val loss", "val action error",
                       "first-frame bottle error x, y (cm)", "progress", "strict success [95% CI]",
                       "share of expert progress"):
            table.add_column(column)

        def cells(s):
            return (f"{s[0]:.0%}", f"{s[1]:.0%} [{s[2]:.0%}–{s[3]:.0%}]",
                    f"{s[0] / expert[0]:.0%}" if expert[0] else "-")

        curves = {"image policy": [], "privileged state": []}
        for c in chosen:
            s = success(trial_results(catalog, c["checkpoint_id"], spec, EVAL_SEED, args.trials))
            curves["image policy"].append((c["cpu_s"] / 60, s))
            values = [metric(catalog, run["run_id"], c["step"], n) for n in ("train_loss", "val_loss",
                                                                            "val_action_error")]
            path = catalog.rows("SELECT path FROM checkpoints WHERE checkpoint_id = ?", [c["checkpoint_id"]])
            table.add_row(c["checkpoint_id"], f"{c['cpu_s'] / 60:.1f}", str(c["step"]),
                          *(f"{v:.4f}" if v is not None else "-" for v in values),
                          first_frame_error(path[0]["path"], train, spec, args.trials), *cells(s))
        if seen:
            s = success(trial_results(catalog, chosen[-1]["checkpoint_id"], spec, DEMO_SEED, seen))
            table.add_row(f"{chosen[-1]['checkpoint_id']} on {seen} demonstration seeds", "", "", "", "", "", "",
                          *cells(s))
        for p in saved:
            s = success(refs[p["path"]])
            curves["privileged state"].append((p["cpu_s"] / 60, s))
            table.add_row("privileged state (bottle poses, no images)", f"{p['cpu_s'] / 60:.1f}", str(p["step"]),
                          f"{p['loss']:.4f}", "", "", "", *cells(s))
        flat = {which: success(refs[which]) for which in ("expert", "do-nothing")}
        for which, s in flat.items():
            table.add_row(which, "", "", "", "", "", "", *cells(s))
        console.print(table)
        path = plot({k: v for k, v in curves.items() if v}, flat, f"bottles ({args.bottles}), tiny preset, "
                    f"{args.trials} held-out seeds", args.plot)
        console.print(f"data: {samples['n']} usable episodes, {samples['frames']} frames; stage wall times: "
                      + ", ".join(f"{k} {v / 60:.1f} min" for k, v in stages.items()))
        console.print(f"plot: {path}; rollout videos: " + (str(Workspace.from_env().evals_dir) if args.home else
                                                            "pass --home DIR to keep them"))
        console.print(f"machine load (1/5/15 min) at start {load_start}, at end {machine_load()}")


if __name__ == "__main__":
    main()
