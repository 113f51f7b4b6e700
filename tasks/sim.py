"""Simulation tasks: expert demonstrations recorded in the recorder format."""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NONE

from abc_core.sim import DEMO_SEED
from abc_core.sim.demos import generate
from abc_core.sim.tasks import parse_task


@task(name="sim-demonstrations", cache_policy=NONE)
def demonstrations(task_spec: str, episodes: int, out: str, seed: int = DEMO_SEED,
                   workers: int | None = None) -> list[str]:
    """`episodes` expert demonstrations (seeds seed..; the operator styles in turn) under `out`; a rerun records
    only those missing."""
    name, options = parse_task(task_spec)
    folders = generate(name, episodes, Path(out), seed=seed, workers=workers, task_options=options)
    get_run_logger().info("%d demonstrations of %s in %s", len(folders), task_spec, out)
    return [str(f) for f in folders]
