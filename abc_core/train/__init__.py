"""Training ABC-DiT: the recipe, the loop (single process or DDP under torchrun), checkpoints and exact resume."""

from abc_core.train.checkpoint import Checkpoint, latest, load_checkpoint
from abc_core.train.config import TrainConfig, TrainJob
from abc_core.train.loop import train

__all__ = ["Checkpoint", "TrainConfig", "TrainJob", "latest", "load_checkpoint", "train"]
