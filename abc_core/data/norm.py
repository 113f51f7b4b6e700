"""Z-score normalization statistics of states and actions, in ABC's `norm_stats.json` (plus q01/q99)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from abc_core.sim.tool_space import in_space, widths

EPS = 1e-6
#: The smallest spread a dimension is scaled by (rad, or gripper fraction). A dimension that never moves in the
#: data (one arm idle throughout) has a std near 0: dividing by it would turn a 1e-4 drift into z = 100.
STD_FLOOR = 1e-3
#: Rows kept per episode for the quantiles, so memory stays bounded at any dataset size.
QUANTILE_ROWS = 2000


@dataclass(frozen=True)
class Stats:
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    @property
    def scale(self) -> np.ndarray:
        """What a dimension is divided by: its std, floored at STD_FLOOR."""
        return np.maximum(self.std, STD_FLOOR) + EPS

    @property
    def near_constant(self) -> np.ndarray:
        """(D,) bool: dimensions that barely move in the data (std below the floor)."""
        return self.std < STD_FLOOR

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) / self.scale

    def unnormalize(self, z: np.ndarray) -> np.ndarray:
        return z * self.scale + self.mean

    def to_json(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("mean", "std", "q01", "q99")}

    @classmethod
    def from_json(cls, d: dict) -> Stats:
        mean = np.asarray(d["mean"], dtype=np.float64)
        return cls(mean, np.asarray(d["std"], dtype=np.float64), np.asarray(d.get("q01", mean)),
                   np.asarray(d.get("q99", mean)))


@dataclass(frozen=True)
class NormStats:
    state: Stats
    actions: Stats
    num_episodes: int = 0
    num_steps: int = 0

    def to_json(self) -> dict:
        return {"norm_stats": {"state": self.state.to_json(), "actions": self.actions.to_json()},
                "num_episodes": self.num_episodes, "num_steps": self.num_steps}

    @classmethod
    def load(cls, path: Path) -> NormStats:
        d = json.loads(Path(path).read_text())
        ns = d["norm_stats"]
        return cls(Stats.from_json(ns["state"]), Stats.from_json(ns["actions"]), d.get("num_episodes", 0),
                   d.get("num_steps", 0))


def column_stats(arrays: Iterable[np.ndarray], seed: int = 0) -> tuple[Stats, int, int]:
    """(Stats, arrays, rows) of the columns of (T, D) arrays: exact mean/std from running sums, quantiles from a
    bounded sample of each array's rows."""
    rng = np.random.default_rng(seed)
    n, total, total_sq, samples, count = 0, 0.0, 0.0, [], 0
    for a in arrays:
        n += len(a)
        count += 1
        total = total + a.sum(axis=0)
        total_sq = total_sq + np.square(a).sum(axis=0)
        samples.append(a if len(a) <= QUANTILE_ROWS else a[np.sort(rng.choice(len(a), QUANTILE_ROWS, replace=False))])
    if n == 0:
        raise ValueError("no steps to compute normalization statistics from")
    mean = total / n
    std = np.sqrt(np.maximum(total_sq / n - np.square(mean), 0.0))
    q01, q99 = np.quantile(np.concatenate(samples), [0.01, 0.99], axis=0)
    return Stats(mean, std, q01, q99), count, n


def compute_norm_stats(episodes: Iterable[np.ndarray], seed: int = 0, space: str = "joint") -> NormStats:
    """Stats over ABC's (T, 28) state-action arrays as a policy acting in `space` reads them
    (abc_core.sim.tool_space.in_space; see `column_stats`)."""
    s, count, n = column_stats((in_space(a, space) for a in episodes), seed)
    d = widths(space)[0]
    return NormStats(Stats(s.mean[:d], s.std[:d], s.q01[:d], s.q99[:d]),
                     Stats(s.mean[d:], s.std[d:], s.q01[d:], s.q99[d:]), count, n)
