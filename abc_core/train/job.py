"""What a training run is (`TrainJob`): the model, the recipe, the data and where it writes. JSON-serializable, so
the same job runs in-process, under torchrun, or on a cluster."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from abc_core.data.dataset import EpisodeRef
from abc_core.models.policy import PolicyConfig
from abc_core.train.config import TrainConfig


@dataclass
class TrainJob:
    run_id: str
    run_dir: str
    policy: PolicyConfig
    train: TrainConfig
    train_episodes: list[EpisodeRef]
    val_episodes: list[EpisodeRef]
    norm_stats: str  #: norm_stats.json the run trains with (copied into every checkpoint)
    kind: str = "pretrain"
    parent: str | None = None  #: catalog id of the checkpoint the run starts from
    init_from: str | None = None  #: that checkpoint's folder (its weights initialize the policy)
    mixture: dict[str, float] | None = None  #: mixture part -> weight; None: every step equally likely
    selection: dict = field(default_factory=dict)  #: how the episodes were chosen (SQL, datasets), for the record

    def __post_init__(self):
        p = self.policy  # the settings left to the preset, made concrete; its vision stage where the policy has one
        stage = p.family == "dit" and p.conditioning in ("adaln", "estimate") and p.aux_state_weight > 0
        self.train = self.train.for_preset(p.preset, vision_stage=stage)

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

        return cls(**{**d, "policy": PolicyConfig.from_json(d["policy"]), "train": TrainConfig(**d["train"]),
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
