"""Training ABC-DiT: the recipe, the loop (single process or DDP under torchrun), checkpoints and exact resume."""

from importlib import import_module

from abc_core.train.config import DaggerConfig, FinetuneConfig, TrainConfig

# The recipe is plain dataclasses; the rest imports torch, so it loads when first asked for (the CLI builds its
# options from the recipe at start-up, and most commands never train).
_LAZY = {"Checkpoint": "checkpoint", "latest": "checkpoint", "load_checkpoint": "checkpoint", "TrainJob": "job",
         "RunRecorder": "loop", "train": "loop"}

__all__ = ["DaggerConfig", "FinetuneConfig", "TrainConfig", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(f"abc_core.train.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
