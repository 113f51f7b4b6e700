"""The demo's sizes (`DemoConfig`), declared once: the `abc demo` options and the demo flow's `settings` parameter
are made from these fields."""

from __future__ import annotations

from dataclasses import dataclass

from abc_core.train.config import setting


@dataclass(frozen=True)
class DemoConfig:
    """How much of the whole DAG the demo runs: sized for a 2-core CPU in under 20 minutes (README)."""

    episodes: int = setting(40, "expert demonstrations of bottles (one bottle)")
    pretrain_minutes: float = setting(12.0, "pretraining's CPU-time budget (the tiny recipe, with a shorter vision "
                                            "stage: 750 steps on 2000 placement renders)")
    pretrain_steps: int = setting(10_000, "pretraining's steps at most")
    finetune_steps: int = setting(100, "finetuning's steps, on the careful operator's demonstrations")
    dagger_episodes: int = setting(2, "rollouts in the DAgger round")
    dagger_steps: int = setting(60, "training steps of the DAgger round")
    trials: int = setting(10, "sim trials per checkpoint, on the held-out seeds")
    seconds: float = setting(15.0, "sim-time cap of a trial (the expert needs 3.5 to 8 s)")
    real_trials: int = setting(5, "real-robot trials queued for the first policy")
    workers: int = setting(2, "processes of the recording, data, rollout and evaluation stages")

    def __post_init__(self):
        small = [f"{name} {getattr(self, name)}" for name in ("episodes", "pretrain_steps", "trials", "workers")
                 if getattr(self, name) < 1]
        if small:
            raise ValueError(f"demo settings: {', '.join(small)}; expected at least 1")
