"""The one place that knows paths inside the workspace: everything the pipeline writes lives under ABC_HOME."""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from abc_core.episode import check_id, episode_folder

DEFAULT_HOME = Path("~/.abc")
TEMP_PREFIXES = (".tmp-", ".old-")  #: what an atomic write leaves behind when it is killed half-way
STALE_AFTER_S = 3600.0  #: a temporary older than this belongs to no write still running


def remove_stale_temps(folders: Iterable[Path], older_than_s: float = STALE_AFTER_S) -> list[Path]:
    """Remove the temporaries (`.tmp-*`, `.old-*`) that killed or failed writes left in `folders`, once they are
    older than `older_than_s` (a younger one may be another run's write in progress). Returns what went."""
    removed = []
    deadline = time.time() - older_than_s
    for folder in folders:
        if not Path(folder).is_dir():
            continue
        for entry in os.scandir(folder):
            if entry.name.startswith(TEMP_PREFIXES) and entry.stat(follow_symlinks=False).st_mtime < deadline:
                if entry.is_dir(follow_symlinks=False):
                    shutil.rmtree(entry.path, ignore_errors=True)
                else:
                    os.unlink(entry.path)
                removed.append(Path(entry.path))
    return removed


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

    def inside(self, path: Path) -> Path:
        """`path`, refused unless it lies under the workspace's root once its ".." are taken out: whatever an id
        holds, the pipeline renames and deletes nothing outside its workspace. (Lexically, so a cache folder the
        user links to another disk still works.)"""
        if not Path(os.path.normpath(path)).is_relative_to(os.path.normpath(self.root)):
            raise ValueError(f"{path}: outside the workspace {self.root}")
        return path

    def dataset_cache(self, dataset: str) -> Path:
        return self.inside(self.cache_dir / check_id("dataset", dataset))

    def episode_cache(self, dataset: str, split: str, episode_id: str) -> Path:
        return self.inside(episode_folder(self.dataset_cache(dataset) / check_id("split", split), episode_id))

    def norm_stats_path(self, dataset: str) -> Path:
        return self.dataset_cache(dataset) / "norm_stats.json"

    def run_dir(self, run_id: str) -> Path:
        return self.inside(self.runs_dir / check_id("run", run_id))

    def create(self) -> Workspace:
        for d in (self.root, self.cache_dir, self.runs_dir, self.prefect_home,
                  self.logs_dir, self.data_dir, self.evals_dir):
            d.mkdir(parents=True, exist_ok=True)
        return self
