"""Placement renders for a vision stage (TrainConfig placement_renders): first frames of the sim task the data was
recorded from, rendered at placements that no demonstration or evaluation trial uses (seeds from PLACEMENT_SEED),
each with the objects' poses as its environment-state target. A hundred demonstrations hold a hundred placements,
and an encoder trained on them alone learns those; at the first frame, where only the images say where to reach,
the renders add as many more as asked for, at about 22 ms each with their encodes (3000 in 66 s here)."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from abc_core import layout
from abc_core.data.augment import AugmentConfig, augment_views
from abc_core.data.dataset import resized
from abc_core.data.norm import Stats
from abc_core.formats import recorder
from abc_core.video.decode import iter_video
from abc_core.video.encode import EncoderSettings, encode_video

CHUNK = 500  #: placements rendered (at the simulator's size) and encoded at a time


def through_codec(frames: np.ndarray, settings: EncoderSettings, path: Path) -> np.ndarray:
    """(N, H, W, 3) frames as they come back from an MP4 written with `settings` at `path`."""
    encode_video(frames, path, settings)
    return np.stack(list(iter_video(path)))


def as_cached(views: dict[str, np.ndarray], folder: Path) -> dict[str, np.ndarray]:
    """Per camera role (N, S, S, 3) renders after the two encodes a demonstration's frames go through: the
    recorder's MP4 per camera, then the training cache's one stacked MP4 of the three (ABC's settings)."""
    recorded = {role: through_codec(frames, recorder.ENCODER, folder / f"{role}.mp4") for role, frames in views.items()}
    stacked = through_codec(np.concatenate([recorded[r] for r in layout.CAMERA_ROLES], axis=1),
                            EncoderSettings(threads=1), folder / "stacked.mp4")
    size = stacked.shape[1] // len(layout.CAMERA_ROLES)
    return {r: stacked[:, i * size:(i + 1) * size] for i, r in enumerate(layout.CAMERA_ROLES)}


@dataclass(frozen=True)
class PlacementRenders:
    views: dict[str, np.ndarray]  #: per camera role, (N, S, S, 3) uint8 at the model's image size
    targets: np.ndarray  #: (N, environment width) float32, normalized with the run's environment stats

    @classmethod
    def render(cls, task: str, count: int, image_size: int, target: str, stats: Stats, progress: bool = False,
               first_seed: int | None = None) -> PlacementRenders:
        """`count` renders of `task` (a sim-eval spec, "bottles:bottles=1") from seed `first_seed` on
        (PLACEMENT_SEED by default), resized to `image_size` as the training cache's frames are, their poses as
        `target` (layout.ENVIRONMENT_TARGETS) normalized by `stats`."""
        from abc_core.sim import PLACEMENT_SEED
        from abc_core.sim.demos import render_placements
        from abc_core.sim.tasks import parse_task

        name, options = parse_task(task)
        first = PLACEMENT_SEED if first_seed is None else first_seed
        parts, targets = {role: [] for role in layout.CAMERA_ROLES}, []
        with tempfile.TemporaryDirectory() as tmp, tqdm(total=count, desc=f"placement renders ({task})",
                                                         unit="frame", disable=not progress) as bar:
            for start in range(0, count, CHUNK):
                seeds = range(first + start, first + min(count, start + CHUNK))
                views, poses = render_placements(name, seeds, **options)
                env = layout.environment_target(poses, target)
                if env.shape[1] != len(stats.mean):
                    raise ValueError(f"placement renders of {task}: environment state {env.shape[1]} wide as "
                                     f"{target!r}, the training data's is {len(stats.mean)}: is {task} the task it "
                                     "was recorded from?")
                for role, frames in as_cached(views, Path(tmp)).items():
                    parts[role].append(resized(frames, image_size))
                targets.append(stats.normalize(env).astype(np.float32))
                bar.update(len(seeds))
        return cls({role: np.concatenate(p) for role, p in parts.items()}, np.concatenate(targets))

    def __len__(self) -> int:
        return len(self.targets)

    def vision_batch(self, batch: dict | None, count: int, rng: np.random.Generator, augment: AugmentConfig | None,
                     device: torch.device | str = "cpu") -> dict:
        """A vision-stage batch: `batch`'s images and environment states (None: none), and `count` renders drawn by
        `rng` (augmented like the training images) after them, on `device`. Only what the vision stage's loss
        reads is kept."""
        picks = rng.choice(len(self), size=count, replace=count > len(self))
        renders = {"images": self.images(picks, rng, augment).to(device),
                   "environment_state": torch.from_numpy(self.targets[picks]).to(device),
                   "has_environment_state": torch.ones(count, dtype=torch.bool, device=device)}
        if batch is None:
            return renders
        return {k: torch.cat([batch[k], v]) for k, v in renders.items()}

    def images(self, picks: np.ndarray, rng: np.random.Generator | None = None,
               augment: AugmentConfig | None = None) -> torch.Tensor:
        """(len(picks), cameras, 3, S, S) uint8: the renders at `picks` as a policy takes them, augmented by `rng`
        where `augment` is given."""
        images = []
        for i in picks:
            views = {role: frames[i] for role, frames in self.views.items()}
            if augment is not None:
                views = augment_views(views, rng, augment)
            images.append(np.stack([views[r] for r in layout.CAMERA_ROLES]).transpose(0, 3, 1, 2))
        return torch.from_numpy(np.stack(images))
