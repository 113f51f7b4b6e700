"""Shared fixtures: one Prefect test harness for the session, a fresh workspace per test."""

from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # the builders beside the tests
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: offscreen rendering on the CPU
# Before anything imports Prefect: its home must never be the user's workspace during tests.
os.environ["PREFECT_HOME"] = tempfile.mkdtemp(prefix="abc-test-prefect-")
atexit.register(shutil.rmtree, os.environ["PREFECT_HOME"], ignore_errors=True)


@pytest.fixture(autouse=True)
def torch_threads():
    """Every test leaves torch's thread count as it found it. One that raised it above the cores and kept it there
    once made every later test run oversubscribed (a 30 s test took over ten minutes on 2 cores)."""
    torch = sys.modules.get("torch")  # imported by collecting nearly every test module; a test without it has none
    before = torch.get_num_threads() if torch else None
    yield
    if torch:
        torch.set_num_threads(before)


@pytest.fixture(scope="session")
def prefect_harness(tmp_path_factory):
    os.environ["PREFECT_LOCAL_STORAGE_PATH"] = str(tmp_path_factory.mktemp("prefect-results"))
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture
def workspace(tmp_path, monkeypatch):
    from abc_core.workspace import Workspace

    home = tmp_path / "abc_home"
    monkeypatch.setenv("ABC_HOME", str(home))
    return Workspace(home).create()


def settle(task, station, seconds: float = 1.0, action=None) -> None:
    """Step a sim task's station for `seconds` holding `action` (default: the arms at home), latching the task's
    events after every step as the env does."""
    from abc_core.sim.station import HOME

    for _ in range(int(seconds * 30)):
        station.step(HOME if action is None else action)
        task.observe(station)


def seeded_placement(task, station, where):
    """`where(station)` after a reset to seed 3, checked to come out the same after a second reset to seed 3 and
    otherwise after a reset to seed 4 (the station is left on seed 4). Returns the first reading."""
    import numpy as np

    from abc_core.sim.station import HOME

    task.reset(station, seed=3, joints14=HOME)
    first = where(station)
    task.reset(station, seed=3, joints14=HOME)
    assert np.allclose(first, where(station))
    task.reset(station, seed=4, joints14=HOME)
    assert not np.allclose(first, where(station))
    return first


def demonstrate_on(task, station, seed: int, style_name: str):
    """Reset `task` to `seed` and step its expert in `style_name` to the end, latching events as the env does; then
    let the scene settle for half a second. Returns (the subtask labels seen, steps taken, the driver)."""
    import numpy as np

    from abc_core.sim.experts import Driver, expert_for, style
    from abc_core.sim.station import HOME

    task.reset(station, seed, HOME)
    driver = Driver(station, style(style_name), np.random.default_rng(seed))
    labels, steps = set(), 0
    for action, label in expert_for(task.name)(task, driver):
        station.step(action)
        task.observe(station)
        labels.add(label)
        steps += 1
    settle(task, station, 0.5, driver.command)
    return labels, steps, driver


def demos_through_prepare_data(workspace, out, task: str, options: dict | None = None):
    """Record expert demonstrations of `task` on seeds 0 and 1 (the careful and the fast operator) and run
    prepare-data over them. Returns the catalog's (episode_id, operator_id, status) rows, its subtask labels and the
    catalog."""
    from abc_core.sim.demos import generate
    from abc_core.sim.tasks import TASKS
    from catalog import Catalog
    from flows.prepare_data import prepare_data

    generate(task, 2, out, operators=2, workers=2, progress=False, image_size=48, task_options=options or {})
    prepare_data([str(out)], "recorder", f"sim-{task}", category=TASKS[task].category)
    catalog = Catalog(workspace.catalog_path)
    _, rows = catalog.query("SELECT episode_id, operator_id, status FROM episodes ORDER BY episode_id")
    return rows, {r[0] for r in catalog.query("SELECT label FROM subtasks")[1]}, catalog


def tiny_checkpoint(root: Path, mean, std) -> Path:
    """An untrained tiny checkpoint at `root/tiny` in joint space, at ABC's chunk, whose zero-initialised gates are
    perturbed (its actions depend on its inputs), with `mean` and `std` (14 each) as both the state's and the
    actions' statistics."""
    import json

    import numpy as np
    import torch

    from abc_core import layout
    from abc_core.data.norm import NormStats, Stats
    from abc_core.models.policy import ABCPolicy, preset, without_environment
    from abc_core.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    policy = ABCPolicy(without_environment(preset("tiny", action_space="joint", chunk=layout.CHUNK)))  # ABC's
    with torch.no_grad():
        for param in policy.parameters():
            param.add_(torch.randn_like(param) * 0.05)
    mean, std = np.asarray(mean, float), np.asarray(std, float)
    stats = Stats(mean, std, mean - 2 * std, mean + 2 * std)
    root.mkdir(parents=True, exist_ok=True)
    (root / "norm_stats.json").write_text(json.dumps(NormStats(stats, stats).to_json()))
    return save_checkpoint(root / "tiny", policy, {"run_id": "test", "step": 0}, root / "norm_stats.json", None)
