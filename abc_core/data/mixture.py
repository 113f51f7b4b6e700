"""Weighted mixtures of datasets: a sampler over the concatenation of several datasets that draws each sample's
dataset by weight, deterministic for a seed and an epoch, and sharded by rank like DistributedSampler."""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
from torch.utils.data import ConcatDataset, Dataset, Sampler


def normalize_weights(weights: Mapping[str, float]) -> dict[str, float]:
    if not weights or any(w < 0 for w in weights.values()) or sum(weights.values()) <= 0:
        raise ValueError(f"mixture weights {dict(weights)} must be non-negative with a positive sum")
    total = sum(weights.values())
    return {k: w / total for k, w in weights.items()}


def weights_by_hours(hours: Mapping[str, float]) -> dict[str, float]:
    """Each dataset weighted by its share of the hours (what plain concatenation would give per step)."""
    return normalize_weights(hours)


class MixtureSampler(Sampler[int]):
    """Indices into `ConcatDataset(parts)`: per draw a part chosen with probability `weights[i]`, then a step of
    that part, uniformly or in proportion to `sample_weights[i]` (one non-negative weight per step of part i).
    `num_samples` draws per epoch, split across `world_size` ranks without overlap."""

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], num_samples: int, *, seed: int = 0,
                 rank: int = 0, world_size: int = 1, sample_weights: Sequence[np.ndarray] | None = None):
        if len(sizes) != len(weights) or not sizes:
            raise ValueError(f"{len(sizes)} datasets but {len(weights)} weights")
        if any(s <= 0 for s, w in zip(sizes, weights, strict=True) if w > 0):
            raise ValueError(f"a dataset with weight > 0 is empty: sizes {list(sizes)}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside [0, {world_size})")
        w = np.asarray(weights, dtype=np.float64)
        if abs(w.sum() - 1.0) > 1e-6:
            raise ValueError(f"mixture weights sum to {w.sum():.6f}, expected 1")
        self.sizes, self.weights = list(sizes), w
        self.cdfs = None
        if sample_weights is not None:
            if [len(x) for x in sample_weights] != self.sizes:
                raise ValueError(f"sample weights of lengths {[len(x) for x in sample_weights]}: expected one per "
                                 f"step of each part, {self.sizes}")
            cdfs = [np.cumsum(np.asarray(x, dtype=np.float64)) for x in sample_weights]
            if any((np.asarray(x) < 0).any() or c[-1] <= 0 for x, c in zip(sample_weights, cdfs, strict=True)):
                raise ValueError("sample weights must be non-negative with a positive sum in every part")
            self.cdfs = [c / c[-1] for c in cdfs]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)[:-1]])
        self.num_samples, self.seed, self.rank, self.world_size = num_samples, seed, rank, world_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def global_order(self) -> np.ndarray:
        """All ranks' draws of this epoch, padded to a multiple of world_size (as DistributedSampler does)."""
        total = math.ceil(self.num_samples / self.world_size) * self.world_size
        rng = np.random.default_rng([self.seed, self.epoch])
        part = rng.choice(len(self.sizes), size=total, p=self.weights)
        u = rng.random(total)
        if self.cdfs is None:
            within = (u * np.asarray(self.sizes)[part]).astype(np.int64)
        else:
            within = np.empty(total, dtype=np.int64)
            for i, cdf in enumerate(self.cdfs):
                mine = part == i
                within[mine] = np.minimum(np.searchsorted(cdf, u[mine], side="right"), len(cdf) - 1)
        return self.offsets[part] + within

    def __iter__(self) -> Iterator[int]:
        return iter(self.global_order()[self.rank:: self.world_size].tolist())

    def __len__(self) -> int:
        return math.ceil(self.num_samples / self.world_size)


def mixture(parts: Mapping[str, Dataset], weights: Mapping[str, float], num_samples: int, **sampler_kwargs
            ) -> tuple[ConcatDataset, MixtureSampler]:
    """The dataset and sampler of a named mixture; `weights` are normalized to sum to 1."""
    missing = set(weights) - set(parts)
    if missing:
        raise ValueError(f"weights name unknown datasets {sorted(missing)}; have {sorted(parts)}")
    names = [n for n in parts if weights.get(n, 0) > 0]
    w = normalize_weights({n: weights[n] for n in names})
    concat = ConcatDataset([parts[n] for n in names])
    return concat, MixtureSampler([len(parts[n]) for n in names], [w[n] for n in names], num_samples,
                                  **sampler_kwargs)
