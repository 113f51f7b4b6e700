"""The one place that knows paths inside the workspace: everything the pipeline writes lives under ABC_HOME."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

DEFAULT_HOME = Path("~/.abc")


@dataclass(frozen=True)
class Workspace:
    root: Path

    @classmethod
    def from_env(cls) -> Workspace:
        """`$ABC_HOME`, or `~/.abc` when it is unset."""
        return cls(Path(os.environ.get("ABC_HOME") or DEFAULT_HOME).expanduser().resolve())

    @property
    def catalog_path(self) -> Path:
        return self.root / "catalog.duckdb"

    @property
    def cache_dir(self) -> Path:
        return self.root / "cache"

    @property
    def checkpoints_dir(self) -> Path:
        return self.root / "checkpoints"

    @property
    def runs_dir(self) -> Path:
        return self.root / "runs"

    @property
    def evals_dir(self) -> Path:
        """Rollout videos and reports of evaluations."""
        return self.root / "evals"

    @property
    def report_dir(self) -> Path:
        """`abc report`: index.html and its PNGs."""
        return self.root / "report"

    @property
    def prefect_home(self) -> Path:
        return self.root / "prefect"

    @property
    def logs_dir(self) -> Path:
        return self.root / "logs"

    @property
    def data_dir(self) -> Path:
        """Raw episodes the pipeline generates itself (demo data, sim demonstrations, DAgger rounds)."""
        return self.root / "data"

    def dataset_cache(self, dataset: str) -> Path:
        return self.cache_dir / dataset

    def episode_cache(self, dataset: str, split: str, episode_id: str) -> Path:
        return self.cache_dir / dataset / split / f"episode_{episode_id}"

    def norm_stats_path(self, dataset: str) -> Path:
        return self.cache_dir / dataset / "norm_stats.json"

    def create(self) -> Workspace:
        for d in (self.root, self.cache_dir, self.checkpoints_dir, self.runs_dir, self.prefect_home,
                  self.logs_dir, self.data_dir, self.evals_dir):
            d.mkdir(parents=True, exist_ok=True)
        return self
