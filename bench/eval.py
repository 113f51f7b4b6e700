"""Sim-eval benchmark: `python -m bench.eval [--trials 4] [--seconds 20]`.

A `tiny` checkpoint (freshly initialized: the speed does not depend on what it learned) runs seeded trials of
`bottles` with one bottle through the chunking runner (prefix 1, horizon 8, ten Euler steps per chunk, cameras
rendered at the cache's 224 px and resized to the policy's 96 px, as sim-eval does), each trial capped at
`--seconds` of sim time so that every trial costs the same. Measured in one run: trials/minute with 1 and with
2 worker processes, and where a trial's time goes (rendering, physics, policy inference), with the machine's
load at start and end.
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
import torch
from rich.console import Console
from rich.table import Table

from abc_core.data.norm import NormStats, Stats
from abc_core.eval.sim import checkpoint_policy, run_trial
from abc_core.models.policy import ABCPolicy, preset, without_environment
from abc_core.train.checkpoint import save_checkpoint
from bench.machine import machine_load


def untrained_checkpoint(root: Path, name: str = "tiny") -> Path:
    """A checkpoint of the `name` preset as initialised, with unit norm stats (what speed depends on, not skill)."""
    torch.manual_seed(0)
    policy = ABCPolicy(without_environment(preset(name)))  # untrained: no environment state to regress

    def unit(width: int) -> Stats:
        return Stats(np.zeros(width), np.ones(width), np.zeros(width), np.ones(width))

    norm = root / "norm_stats.json"
    norm.write_text(json.dumps(NormStats(unit(policy.config.state_dim), unit(policy.config.action_dim)).to_json()))
    return save_checkpoint(root / name, policy, {"run_id": "bench", "step": 0}, norm, None)


def trial(job: tuple[str, int, float]) -> dict:
    checkpoint, seed, seconds = job
    torch.set_num_threads(1)
    result = run_trial("bottles", seed, checkpoint_policy(checkpoint, seed=seed), image_size=224,
                       task_options={"bottles": 1}, max_seconds=seconds)
    t = result.timings
    return {"steps": result.steps, "policy": t.policy, "physics": t.physics, "render": t.render}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=4, help="trials per worker setting")
    parser.add_argument("--seconds", type=float, default=20.0, help="sim seconds per trial")
    args = parser.parse_args()
    console = Console()
    load_start = machine_load()
    rows, split = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = str(untrained_checkpoint(Path(tmp)))
        for workers in (1, 2):
            jobs = [(checkpoint, seed, args.seconds) for seed in range(args.trials)]
            context = multiprocessing.get_context("forkserver")
            with ProcessPoolExecutor(workers, mp_context=context) as pool:
                pool.submit(torch.zeros, 1).result()  # workers started before the clock does
                start = time.perf_counter()
                results = list(pool.map(trial, jobs))
                wall = time.perf_counter() - start
            rows.append((workers, len(jobs) / wall * 60, sum(r["steps"] for r in results) / wall))
            split[workers] = {k: sum(r[k] for r in results) for k in ("render", "physics", "policy")}
    table = Table(title=f"sim-eval, tiny preset, bottles (1 bottle), {args.seconds:.0f} s trials on this CPU")
    for column in ("workers", "trials/min", "control steps/s", "render", "physics", "policy"):
        table.add_column(column)
    for workers, per_minute, steps in rows:
        parts = split[workers]
        total = sum(parts.values())
        table.add_row(str(workers), f"{per_minute:.1f}", f"{steps:.0f}",
                      *(f"{parts[k] / total:.0%}" for k in ("render", "physics", "policy")))
    console.print(table)
    full = 120 * 30 / rows[-1][2]
    console.print(f"at the 2-worker rate a full 120 s trial (3600 steps, no early success) costs {full:.0f} s of "
                  f"the machine; machine load (1/5/15 min) at start {load_start}, at end {machine_load()}")


if __name__ == "__main__":
    main()
