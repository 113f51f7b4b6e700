"""The privileged-state ablation of `bench.learning`: the same ABC-DiT action head, flow loss, sampler and chunking
runner, but where the bottle starts (its centre and axis) is handed to the policy with the joint state and the
images are not looked at. What it reaches at the image policy's CPU budget says whether a failure of the image
policy is vision (this succeeds) or control (this fails too)."""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from abc_core import layout
from abc_core.data.dataset import ChunkDataset, DataConfig, EpisodeRef, make_loader
from abc_core.data.norm import NormStats, Stats
from abc_core.eval.runner import ChunkingPolicy
from abc_core.models.policy import ABCPolicy, preset, without_environment
from abc_core.models.vit import ViTConfig
from abc_core.sim.env import SimEnv, make_env
from abc_core.train.loop import ema_average

POSE_DIM = 4  #: per bottle: x, y, and the axis as (cos 2ψ, sin 2ψ) (a capsule turned by π is the same capsule)
BLANK = 8  #: side of the blank images the runner hands over (the policy never looks at them)


def bottle_pose(env: SimEnv) -> np.ndarray:
    """(POSE_DIM × bottles,): where each bottle is now."""
    pose = []
    for i in range(env.task.bottles):
        body = env.station.data.body(f"bottle{i}")
        axis = body.xmat.reshape(3, 3)[:, 2]
        psi = np.arctan2(axis[1], axis[0])
        pose += [*body.xpos[:2], np.cos(2 * psi), np.sin(2 * psi)]
    return np.array(pose)


def start_pose(task: str, seed: int, options: dict) -> np.ndarray:
    """Where the bottles of the episode recorded with `seed` start."""
    env = make_env(task, seed, render=False, **options)
    try:
        env.reset()
        return bottle_pose(env)
    finally:
        env.close()


def episode_seed(episode_id: str) -> int:
    match = re.search(r"seed(\d+)$", episode_id)
    if not match:
        raise ValueError(f"{episode_id}: expected a simulated demonstration's id, ending in seedNNNNN")
    return int(match.group(1))


class Blindfold(nn.Module):
    """Vision for a policy that does not look: one learned token per image, whatever the image shows."""

    def __init__(self, width: int):
        super().__init__()
        self.width = self.summary_width = width
        self.token = nn.Parameter(torch.randn(1, 1, width) * 0.02)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = self.token.expand(len(images), -1, -1)
        return tokens[:, 0], tokens


def privileged_policy(bottles: int, overrides: dict | None = None) -> ABCPolicy:
    """The tiny preset (with `overrides`, fields of its PolicyConfig) on blank images and the bottles' poses, which
    its head reads in the state (where the image policy's reads its estimate of them)."""
    base = without_environment(preset("tiny", **(overrides or {})))  # no images: nothing to estimate the poses from
    config = replace(base, state_dim=base.state_dim + POSE_DIM * bottles,
                     vision=ViTConfig(image_size=BLANK, patch=BLANK, width=64, depth=1, heads=1))
    return ABCPolicy(config, vision=Blindfold(64))


def with_pose(norm: NormStats, poses: np.ndarray) -> NormStats:
    """The state's stats with the pose's appended."""
    mean, std = poses.mean(0), poses.std(0)
    s = norm.state
    return replace(norm, state=Stats(*(np.concatenate([a, b]) for a, b in (
        (s.mean, mean), (s.std, std), (s.q01, poses.min(0)), (s.q99, poses.max(0))))))


@dataclass
class PrivilegedPolicy:
    """The chunking runner, with the bottle's starting pose appended to every observed state."""

    inner: ChunkingPolicy
    pose: np.ndarray

    def reset(self) -> None:
        self.inner.reset()

    def act(self, observation: dict) -> np.ndarray:
        blank = {role: np.zeros((BLANK, BLANK, 3), np.uint8) for role in layout.CAMERA_ROLES}
        return self.inner.act({"images": blank, "state": np.concatenate([observation["state"], self.pose])})


def train(episodes: list[EpisodeRef], norm: NormStats, task: str, options: dict, budget_s: float,
          fractions: tuple[float, ...], out: Path, batch_size: int = 64, lr: float = 1e-3, seed: int = 0,
          overrides: dict | None = None) -> list[dict]:
    """Train until `budget_s` of CPU time (one thread), saving the moving average at each fraction of the budget;
    `overrides` are fields of the policy's config, and `norm` is in its action space. Returns [{"path", "cpu_s",
    "step", "loss"}], as `out/saved.json` keeps them: a rerun with the same settings and episodes returns those."""
    record = out / "saved.json"
    settings = {"episodes": [e.episode_id for e in episodes], "task": task, "options": options, "budget_s": budget_s,
                "fractions": list(fractions), "batch_size": batch_size, "lr": lr, "seed": seed,
                "overrides": overrides or {}}
    kept = json.loads(record.read_text()) if record.is_file() else {}
    if kept.get("settings") == settings:
        return kept["saved"]
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    poses = {e.episode_id: start_pose(task, episode_seed(e.episode_id), options) for e in episodes}
    bottles = len(next(iter(poses.values()))) // POSE_DIM
    full = with_pose(norm, np.stack(list(poses.values())))  # what the runner normalizes observed states with
    width = len(norm.state.mean)
    normalized = {k: torch.from_numpy(full.state.normalize(np.concatenate([np.zeros(width), v]))[width:]).float()
                  for k, v in poses.items()}
    policy = privileged_policy(bottles, overrides)
    data = ChunkDataset(episodes, norm, DataConfig(chunk=policy.config.chunk, images=False, seed=seed,
                                                   action_space=policy.config.action_space))
    sampler = torch.utils.data.RandomSampler(data, replacement=True, num_samples=10 ** 9,
                                             generator=torch.Generator().manual_seed(seed))
    batches = iter(make_loader(data, batch_size=batch_size, sampler=sampler))
    policy.text.requires_grad_(False)  # its prompt embeddings are then cached, as the image policy's recipe does
    ema = torch.optim.swa_utils.AveragedModel(policy, multi_avg_fn=ema_average(0.995))
    optimizer = torch.optim.AdamW(policy.parameters(), lr=lr, betas=(0.9, 0.95), weight_decay=0.01)
    generator = torch.Generator().manual_seed(seed + 1)
    blank = torch.zeros(batch_size, len(layout.CAMERA_ROLES), 3, BLANK, BLANK, dtype=torch.uint8)
    saved, step, start = [], 0, time.process_time()
    out.mkdir(parents=True, exist_ok=True)
    while len(saved) < len(fractions):
        batch = next(batches)
        batch["state"] = torch.cat([batch["state"], torch.stack([normalized[e] for e in batch["episode_id"]])], 1)
        batch["images"] = blank
        used = time.process_time() - start
        for group in optimizer.param_groups:  # a cosine decay over the CPU budget
            group["lr"] = lr * 0.5 * (1 + np.cos(np.pi * min(used / budget_s, 1.0)))
        loss = policy.loss(batch, policy.draw(batch_size, generator))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        optimizer.step()
        ema.update_parameters(policy)
        step += 1
        if used >= fractions[len(saved)] * budget_s:
            path = out / f"privileged_{len(saved)}.pt"
            torch.save({"weights": ema.module.state_dict(), "norm": full.to_json(), "bottles": bottles,
                        "overrides": overrides or {}}, path)
            saved.append({"path": str(path), "cpu_s": used, "step": step, "loss": loss.item()})
    temp = record.with_suffix(".tmp")
    temp.write_text(json.dumps({"settings": settings, "saved": saved}))
    temp.replace(record)
    return saved


def load(path: str, prompt: str, env: SimEnv, seed: int) -> PrivilegedPolicy:
    """A saved privileged policy, run on `env` (already reset) by the chunking runner."""
    state = torch.load(path, weights_only=False)
    policy = privileged_policy(state["bottles"], state.get("overrides"))
    policy.load_state_dict(state["weights"])
    ns = state["norm"]["norm_stats"]
    norm = NormStats(Stats.from_json(ns["state"]), Stats.from_json(ns["actions"]))
    return PrivilegedPolicy(ChunkingPolicy(policy, norm, prompt, seed=seed), bottle_pose(env))
