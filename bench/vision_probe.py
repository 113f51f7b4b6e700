"""Can the backbone learn where the bottle is? `python -m bench.vision_probe --home DIR [--steps 300]`.

A supervised probe of the vision encoder alone, on the training pipeline's own images (the cache of a
`bench.learning --home DIR` workspace, decoded, resized and augmented as training does). The label is the arm the
expert moves first (the one whose joints move further over the first 40 steps): at a trial's start it is what
only the top view can tell. A fresh backbone of the tiny preset and a linear layer on its summary token are
trained by cross-entropy on the first 10 frames of each training episode, under each augmentation setting, and
scored on the first frames of episodes it never trained on (the validation split and every fourth training
episode; never augmented). Printed: the accuracy after each block of steps and the CPU time, per setting, beside
the majority class. A policy can only learn the first move from its images as fast as this, and more slowly:
there the side is a small part of the flow loss.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from bench.looking import arm
from bench.machine import use_workspace

DATASET = "sim-bottles1"
FIRST_FRAMES = 10
SETTINGS = {  # AugmentConfig fields per setting; None: no augmentation
    "none": None,
    "colour jitter": {"max_rotation_deg": 0.0, "min_crop": 1.0},
    "top-view rotation and crop": {"brightness": 0.0, "contrast": 0.0, "saturation": 0.0},
    "both (the paper recipe's)": {},
}


def first_arm(states_actions: np.ndarray) -> int:
    """0: the left arm moves further over the first 40 steps; 1: the right (as bench.looking reads a chunk)."""
    states = states_actions[:41, :14]
    return int(arm(states, states[0]) == "R")


def held_out(catalog) -> dict[str, list]:
    """The probe's own split: every fourth training episode is scored with the validation split, not trained on."""
    from abc_core.data.dataset import EpisodeRef

    train = [EpisodeRef(**r) for r in catalog.select_episodes(datasets=[DATASET], split="train")]
    val = [EpisodeRef(**r) for r in catalog.select_episodes(datasets=[DATASET], split="val")]
    return {"train": [e for i, e in enumerate(train) if i % 4], "val": val + train[::4]}


def probe(job: tuple[dict | None, str, int, int, float]) -> list[tuple[int, float, float]]:
    """(step, CPU seconds, held-out accuracy) every `every` steps of the probe under one augmentation setting."""
    import torch

    from abc_core.data.augment import AugmentConfig
    from abc_core.data.dataset import ChunkDataset, DataConfig
    from abc_core.data.norm import compute_norm_stats
    from abc_core.models.resnet import RESNET_PRESETS, ResNet
    from abc_core.video.cache import CacheEpisode
    from abc_core.workspace import Workspace
    from catalog import Catalog

    fields, home, steps, every, lr = job
    use_workspace(Path(home))
    torch.set_num_threads(1)
    torch.manual_seed(0)
    catalog = Catalog(Workspace.from_env().catalog_path)
    splits = held_out(catalog)
    arrays = {e.episode_id: CacheEpisode(e.cache_uri).states_actions() for eps in splits.values() for e in eps}
    norm = compute_norm_stats(arrays.values())
    config = RESNET_PRESETS["tiny"]

    def frames(split: str, augment) -> tuple[ChunkDataset, np.ndarray, torch.Tensor]:
        eps = splits[split]
        data = ChunkDataset(eps, norm, DataConfig(image_size=config.image_size, augment=augment, frame_memory_gb=1))
        first = FIRST_FRAMES if split == "train" else 1
        starts = np.cumsum([0] + [e.steps for e in eps])[:-1]  # each episode's first sample
        index = np.array([s + k for s, e in zip(starts, eps, strict=True) for k in range(min(first, e.steps))])
        labels = torch.tensor([first_arm(arrays[e.episode_id]) for e in eps for _ in range(min(first, e.steps))])
        return data, index, labels

    train, train_index, train_labels = frames("train", None if fields is None else AugmentConfig(**fields))
    val, val_index, val_labels = frames("val", None)
    net, head = ResNet(config), torch.nn.Linear(config.width, 2)
    optimizer = torch.optim.AdamW([*net.parameters(), *head.parameters()], lr=lr)

    def logits(data: ChunkDataset, index: np.ndarray, epoch: int) -> torch.Tensor:
        top = torch.stack([data.sample(int(i), epoch)["images"][0] for i in index])  # the top view
        return head(net(top)[0])

    rng, cpu, out = np.random.default_rng(0), time.process_time(), []
    for step in range(1, steps + 1):
        pick = rng.integers(0, len(train_index), 32)
        loss = torch.nn.functional.cross_entropy(logits(train, train_index[pick], step), train_labels[pick])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % every == 0:
            with torch.no_grad():
                accuracy = (logits(val, val_index, 0).argmax(1) == val_labels).float().mean().item()
            out.append((step, time.process_time() - cpu, accuracy))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--home", type=Path, required=True, help="a bench.learning workspace (its prepared data)")
    parser.add_argument("--steps", type=int, default=300, help="probe steps of 32 frames")
    parser.add_argument("--every", type=int, default=50, help="steps between validation scores")
    parser.add_argument("--lr", type=float, default=3e-4, help="AdamW learning rate (the tiny recipe's)")
    args = parser.parse_args()
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("forkserver")) as pool:
        results = dict(zip(SETTINGS, pool.map(probe, [(f, str(args.home), args.steps, args.every, args.lr)
                                                      for f in SETTINGS.values()]), strict=True))
    use_workspace(args.home)
    from abc_core.video.cache import CacheEpisode
    from abc_core.workspace import Workspace
    from catalog import Catalog

    val = held_out(Catalog(Workspace.from_env().catalog_path))["val"]
    labels = [first_arm(CacheEpisode(e.cache_uri).states_actions()) for e in val]
    majority = max(np.mean(labels), 1 - np.mean(labels))
    table = Table(title=f"tiny ResNet + linear layer learning the expert's first arm from the top view "
                        f"({len(val)} held-out episodes, majority class {majority:.0%}, LR {args.lr:g})")
    table.add_column("augmentation")
    steps = [s for s, _, _ in next(iter(results.values()))]
    for s in steps:
        table.add_column(f"step {s}")
    table.add_column("CPU s")
    for name, rows in results.items():
        table.add_row(name, *(f"{a:.0%}" for _, _, a in rows), f"{rows[-1][1]:.0f}")
    Console(width=200).print(table)


if __name__ == "__main__":
    main()
