"""ABC-Sim benchmark: `python -m bench.sim [--seeds 10] [--image-size 224] [--success-only [--json F]]`.

Measured in one run and printed as tables, with the machine's load at start and end:
1. control steps/s (30 Hz steps of 8 physics substeps at 240 Hz) per task (its first variant in the success table:
   bottles with one bottle), without rendering and with the three cameras rendered after every step (fast
   profile): the slowest task is the one that limits sim-eval;
2. three-camera observations/s per render profile (fast, quality) at the image size;
3. expert episodes/minute per task: physics only (what the success table costs), and recorded (rendered at the
   image size and encoded to the recorder format, one process, one episode per task);
4. the experts' success table: strict success and mean progress per task and operator style over seeds
   0..N-1 (bottles with 1 and with 6 bottles), run across all cores, and the longest any expert waited for the
   score to rise beside the task's `stall_s` (how long a sim DAgger rollout waits before the expert takes over,
   which must be longer). `--success-only` measures only this
   (`--json F` also writes it as {"mujoco": version, "rows": [{task, style, success, progress, seconds}]}), which
   is how `bench.physics` compares MuJoCo releases.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import mujoco
import numpy as np
from rich.console import Console
from rich.table import Table

from abc_core.sim.demos import DemoSpec, record_demo, run_expert
from abc_core.sim.env import make_env
from abc_core.sim.experts import EXPERTS, STYLES
from abc_core.sim.station import HOME
from abc_core.sim.tasks import make_task
from bench.machine import machine_load

VARIANTS = {"bottles": [{"bottles": 1}, {"bottles": 6}], "mugs": [{}], "dishrack": [{}], "chess": [{}, {"pieces": 8}],
            "spell": [{}, {"word": "robot"}], "sweep": [{}, {"scraps": 8}],
            "markers_drawer": [{}, {"drawer": "middle"}, {"drawer": "bottom"}, {"markers": 4}],
            "hang_mug": [{}, {"mugs": 2}], "pour_beads": [{}]}


def variant_name(task: str, options: dict) -> str:
    return task + "".join(f" ({v} {k})" for k, v in options.items())


def control_rate(task: str, options: dict, render: bool, image_size: int, seconds: float = 3.0) -> float:
    env = make_env(task, 0, "fast", image_size, render=render, **options)
    env.reset()
    wave = np.zeros(14)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        wave[[0, 7]] = 0.3 * np.sin(steps / 30)  # keep the arms moving, so contacts and rendering change
        env.step(HOME + wave)
        steps += 1
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def observation_rate(profile: str, image_size: int, seconds: float = 5.0) -> float:
    env = make_env("bottles", 0, profile, image_size, bottles=6)
    env.reset()
    env.observation()  # the first render creates the GL context
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.observation()
        n += 1
    rate = n / (time.perf_counter() - start)
    env.close()
    return rate


def expert_trial(job: tuple[str, dict, str, int]) -> tuple[str, dict, str, int, bool, float, float, int, float]:
    """One expert episode: ..., its CPU seconds, its steps, and its longest wait (s) for the score to rise."""
    task, options, style, seed = job
    env = make_env(task, render=False, **options)
    start = time.process_time()
    info, best, gained_at, wait = None, 0, 0.0, 0.0
    for step in run_expert(env, style, seed):
        info = step[3]
        if info.rubric.score > best:
            best, wait, gained_at = info.rubric.score, max(wait, info.time_s - gained_at), info.time_s
    cpu = time.process_time() - start
    return task, options, style, seed, info.rubric.strict_success, info.rubric.progress, cpu, info.step, wait


def expert_success(seeds: int, tasks: list[str] | None = None) -> list[dict]:
    """Strict success, mean progress and mean episode length per task variant and operator style (of `tasks`, or
    of every task with an expert), the episodes run across all cores."""
    tasks = tasks or list(EXPERTS)
    jobs = [(task, options, style, seed) for task in tasks for options in VARIANTS.get(task, [{}])
            for style in STYLES for seed in range(seeds)]
    with ProcessPoolExecutor(multiprocessing.cpu_count(), mp_context=multiprocessing.get_context("forkserver")) as pool:
        trials = list(pool.map(expert_trial, jobs))
    rows = []
    for task in tasks:
        for options in VARIANTS.get(task, [{}]):
            for style in STYLES:
                mine = [t for t in trials if t[0] == task and t[1] == options and t[2] == style]
                rows.append({"task": variant_name(task, options), "style": style,
                             "success": float(np.mean([t[4] for t in mine])),
                             "progress": float(np.mean([t[5] for t in mine])),
                             "seconds": float(np.mean([t[7] for t in mine]) / 30),
                             "longest_wait_s": max(t[8] for t in mine),
                             "stall_s": make_task(task, **options).stall_s,
                             "episodes_per_cpu_minute": len(mine) / (sum(t[6] for t in mine) / 60)})
    return rows


def success_table(rows: list[dict], seeds: int) -> Table:
    table = Table(title=f"scripted experts on MuJoCo {mujoco.__version__}: strict success and mean progress over "
                        f"seeds 0..{seeds - 1}")
    for column in ("task", *STYLES, "mean episode (s)", "longest wait for a gain (s)", "DAgger stall_s"):
        table.add_column(column)
    for task in dict.fromkeys(r["task"] for r in rows):
        mine = {r["style"]: r for r in rows if r["task"] == task}
        cells = [f"{mine[s]['success']:.0%} ({mine[s]['progress']:.0%})" for s in STYLES]
        table.add_row(task, *cells, f"{np.mean([r['seconds'] for r in mine.values()]):.1f}",
                      f"{max(r['longest_wait_s'] for r in mine.values()):.1f}",
                      f"{next(iter(mine.values()))['stall_s']:.0f}")
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds per task and style in the success table")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--success-only", action="store_true", help="measure only the experts' success table")
    parser.add_argument("--json", type=Path, help="with --success-only: also write the table to this file")
    parser.add_argument("--tasks", nargs="+", choices=list(EXPERTS), help="with --success-only: only these tasks")
    args = parser.parse_args()
    console = Console()
    load_start = machine_load()
    size = args.image_size
    if args.success_only:
        rows = expert_success(args.seeds, args.tasks)
        console.print(success_table(rows, args.seeds))
        if args.json:
            args.json.write_text(json.dumps({"mujoco": mujoco.__version__, "seeds": args.seeds, "rows": rows}))
        return

    rates = Table(title=f"ABC-Sim speed on this CPU ({size}×{size} cameras)")
    for column in ("measure", "value"):
        rates.add_column(column)
    for task in EXPERTS:
        options = VARIANTS.get(task, [{}])[0]
        rates.add_row(f"control steps/s, physics only / rendering 3 cameras (fast): {variant_name(task, options)}",
                      f"{control_rate(task, options, False, size):.0f} / {control_rate(task, options, True, size):.1f}")
    for profile in ("fast", "quality"):
        rates.add_row(f"3-camera observations/s, {profile}", f"{observation_rate(profile, size):.1f}")

    rows = expert_success(args.seeds)
    for task in dict.fromkeys(r["task"] for r in rows):
        mine = [r for r in rows if r["task"] == task]
        rates.add_row(f"expert episodes/min, physics only: {task}",
                      f"{len(mine) / sum(1 / r['episodes_per_cpu_minute'] for r in mine):.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        for task in EXPERTS:
            options = VARIANTS.get(task, [{}])[0]
            start = time.perf_counter()
            record_demo(DemoSpec(task, 0, "careful", image_size=size, task_options=options), Path(tmp))
            rates.add_row(f"expert episodes/min, recorded: {variant_name(task, options)}",
                          f"{60 / (time.perf_counter() - start):.2f}")
    console.print(rates)
    console.print(success_table(rows, args.seeds))
    console.print(f"machine load (1/5/15 min) at start {load_start}, at end {machine_load()}; "
                  f"{multiprocessing.cpu_count()} cores")


if __name__ == "__main__":
    main()
