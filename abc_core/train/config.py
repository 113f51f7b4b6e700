"""What a training run is: the recipe (`TrainConfig`) and the job (`TrainJob`: model, data, where it writes), both
JSON-serializable, so the same job runs in-process, under torchrun, or on a cluster."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from abc_core.data.dataset import EpisodeRef
from abc_core.models.policy import PolicyConfig


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    cpu_budget_s: float | None = None  #: stop sooner once training used this much CPU time (all threads, resumes)
    batch_size: int = 32  #: per optimizer step, over all ranks and accumulation micro-batches
    lr: float = 1e-4
    warmup_steps: int = 1000  #: linear warmup, then constant
    vision_lr_scale: float = 0.1
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = 10.0
    accumulate: int = 1  #: micro-batches per optimizer step
    precision: str = "auto"  #: "auto" (bf16 autocast where the device supports it), "bf16" or "fp32"
    compile: bool = False  #: torch.compile the policy
    eval_every: int = 100
    checkpoint_every: int = 500
    keep_best: int = 3  #: checkpoints kept by val action error (the latest is always kept, for resume)
    val_batches: int = 4
    log_every: int = 10
    workers: int = 0  #: DataLoader workers per rank
    augment: bool = True
    seed: int = 0
    device: str = "auto"  #: "auto": CUDA when available

    def __post_init__(self):
        if self.batch_size < 1 or self.steps < 1 or self.accumulate < 1:
            raise ValueError("steps, batch_size and accumulate must be >= 1")
        if self.cpu_budget_s is not None and self.cpu_budget_s <= 0:
            raise ValueError(f"cpu_budget_s {self.cpu_budget_s}: expected a positive number of seconds")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"precision {self.precision!r}: expected auto, bf16 or fp32")


@dataclass
class TrainJob:
    run_id: str
    run_dir: str
    policy: PolicyConfig
    train: TrainConfig
    train_episodes: list[EpisodeRef]
    val_episodes: list[EpisodeRef]
    norm_stats: str  #: norm_stats.json the run trains with (copied into every checkpoint)
    catalog: str | None = None  #: the catalog file to record the run, metrics and checkpoints in
    kind: str = "pretrain"
    parent: str | None = None  #: catalog id of the checkpoint the run starts from
    init_from: str | None = None  #: that checkpoint's folder (its weights initialize the policy)
    mixture: dict[str, float] | None = None  #: dataset -> weight; None: every step equally likely
    selection: dict = field(default_factory=dict)  #: how the episodes were chosen (SQL, datasets), for the record

    def to_json(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["policy"], d["train"] = self.policy.to_json(), asdict(self.train)
        d["train_episodes"] = [asdict(e) for e in self.train_episodes]
        d["val_episodes"] = [asdict(e) for e in self.val_episodes]
        return d

    @classmethod
    def from_json(cls, d: dict) -> TrainJob:
        def refs(rows):
            return [EpisodeRef(**{**r, "subtasks": tuple(map(tuple, r.get("subtasks", ())))}) for r in rows]

        train = dict(d["train"])
        train["betas"] = tuple(train["betas"])
        return cls(**{**d, "policy": PolicyConfig.from_json(d["policy"]), "train": TrainConfig(**train),
                      "train_episodes": refs(d["train_episodes"]), "val_episodes": refs(d["val_episodes"])})

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path) -> TrainJob:
        return cls.from_json(json.loads(Path(path).read_text()))
