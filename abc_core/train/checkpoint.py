"""Checkpoints: one folder per saved step, written atomically (temp folder, then rename):

    <run_dir>/checkpoints/step_<step>/
        model.safetensors   the policy's weights, as the optimizer trained them (what a resume continues)
        ema.safetensors     their moving average, where the run keeps one (what evaluation and serving load)
        config.json         policy config, run id, step, parent, metrics at this step, and the operator and
                            subtask vocabularies it was conditioned on ("labels": abc_core.data.labels)
        norm_stats.json     the normalization the policy was trained with (what the runner must use)
        trainer.pt          optimizer, scheduler, RNG states and data position: exact resume
        vocab.json merges.txt   the CLIP tokenizer, when the text encoder is CLIP's
        vlm_tokenizer/      ABC-VLA: its VLM folder's tokenizer, when it started from one
        fast_tokenizer.json ABC-VLA with the xattn-fast connector: the FAST tokenizer it trained with
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from abc_core.data.norm import NormStats
from abc_core.models.policy import FlowPolicy, PolicyConfig, build_policy

WEIGHTS = "model.safetensors"  #: the weights the optimizer trained
EMA_WEIGHTS = "ema.safetensors"  #: their exponential moving average, where the run kept one


def step_dir(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:07d}"


def save_checkpoint(folder: Path, policy: FlowPolicy, meta: dict, norm_stats: Path, trainer: dict | None,
                    vocabulary_from: Path | None = None, ema: FlowPolicy | None = None) -> Path:
    """Write a checkpoint folder atomically: the trained weights and, given `ema`, their moving average, and the
    policy's tokenizer files (`FlowPolicy.write_files`; `vocabulary_from`: the parent checkpoint, for a run
    continued where a CLIP weights folder is gone)."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{folder.name}-", dir=folder.parent))
    try:
        for weights, model in ((WEIGHTS, policy), (EMA_WEIGHTS, ema)):
            if model is not None:
                save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}, str(tmp / weights))
        (tmp / "config.json").write_text(json.dumps({**meta, "policy": policy.config.to_json()}, indent=1))
        shutil.copyfile(norm_stats, tmp / "norm_stats.json")
        policy.write_files(tmp, vocabulary_from)
        if trainer is not None:
            torch.save(trainer, tmp / "trainer.pt")
        if folder.exists():
            shutil.rmtree(folder)
        os.rename(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


@dataclass
class Checkpoint:
    folder: Path
    policy: FlowPolicy
    norm: NormStats
    meta: dict

    @property
    def step(self) -> int:
        return int(self.meta["step"])


def read_policy_config(folder: str | Path) -> PolicyConfig:
    """A checkpoint's policy config, without loading its weights."""
    config_path = Path(folder) / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{folder}: not a checkpoint (no config.json)")
    return PolicyConfig.from_json(json.loads(config_path.read_text())["policy"])


def load_checkpoint(folder: str | Path, map_location: str = "cpu", weights: str = "ema") -> Checkpoint:
    """The policy, its norm stats and its metadata from a checkpoint folder. `weights`: "ema", the moving average
    where the checkpoint has one (what evaluation, serving and a finetune start from), else the trained weights;
    "trained", the optimizer's own (what a resume continues)."""
    if weights not in ("ema", "trained"):
        raise ValueError(f"weights {weights!r}: expected ema or trained")
    folder = Path(folder)
    config_path = folder / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{folder}: not a checkpoint (no config.json)")
    meta = json.loads(config_path.read_text())
    policy = build_policy(PolicyConfig.from_json(meta.pop("policy")), tokenizer_dir=str(folder))
    use = EMA_WEIGHTS if weights == "ema" and (folder / EMA_WEIGHTS).is_file() else WEIGHTS
    policy.load_state_dict(load_file(str(folder / use), device=map_location))
    return Checkpoint(folder, policy, NormStats.load(folder / "norm_stats.json"), meta)


def latest(run_dir: Path) -> Path | None:
    """The newest complete checkpoint of a run that can be resumed from (it has trainer.pt)."""
    folders = sorted((Path(run_dir) / "checkpoints").glob("step_*/trainer.pt"))
    return folders[-1].parent if folders else None
