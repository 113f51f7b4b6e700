"""The one place that knows paths inside the workspace: everything the pipeline writes lives under ABC_HOME."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from abc_core.episode import episode_folder

DEFAULT_HOME = Path("~/.abc")


class Under:
    """A path of the workspace: `name` below its root."""

    def __init__(self, name: str):
        self.name = name

    def __get__(self, workspace: Workspace | None, owner=None):
        return self if workspace is None else workspace.root / self.name


@dataclass(frozen=True)
class Workspace:
    root: Path

    catalog_path = Under("catalog.duckdb")
    cache_dir = Under("cache")  #: the training cache, one folder per dataset
    runs_dir = Under("runs")  #: training runs: checkpoints, TensorBoard, curves
    evals_dir = Under("evals")  #: rollout videos and reports of evaluations
    report_dir = Under("report")  #: `abc report`: index.html and its PNGs
    prefect_home = Under("prefect")
    logs_dir = Under("logs")
    data_dir = Under("data")  #: raw episodes the pipeline generates itself (demos, sim demonstrations, DAgger)

    @classmethod
    def from_env(cls) -> Workspace:
        """`$ABC_HOME`, or `~/.abc` when it is unset."""
        return cls(Path(os.environ.get("ABC_HOME") or DEFAULT_HOME).expanduser().resolve())

    def dataset_cache(self, dataset: str) -> Path:
        return self.cache_dir / dataset

    def episode_cache(self, dataset: str, split: str, episode_id: str) -> Path:
        return episode_folder(self.cache_dir / dataset / split, episode_id)

    def norm_stats_path(self, dataset: str) -> Path:
        return self.cache_dir / dataset / "norm_stats.json"

    def create(self) -> Workspace:
        for d in (self.root, self.cache_dir, self.runs_dir, self.prefect_home,
                  self.logs_dir, self.data_dir, self.evals_dir):
            d.mkdir(parents=True, exist_ok=True)
        return self
