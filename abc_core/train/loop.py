"""The training loop: AdamW (0.9, 0.95) with a separate vision LR scale, linear warmup then constant (or a cosine or
linear decay over the step or CPU budget), grad-norm clipping, gradient accumulation, bf16 autocast where the device
has it, optional torch.compile, and DDP when launched by torchrun (gloo on CPU, NCCL on GPUs). Offline metrics every
`eval_every` steps go to TensorBoard, the run's history and a `RunRecorder` (the catalog, when a task runs it);
checkpoints every `checkpoint_every` steps and at the end keep the best k by val action error. A rerun of the same
job resumes exactly where the last checkpoint left off: weights, optimizer, scheduler, RNG states and the position
in the data order."""

from __future__ import annotations

import bisect
import json
import logging
import math
import os
import random
import shutil
import time
from collections.abc import Iterator
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file
from torch.nn.parallel import DistributedDataParallel
from torch.optim.swa_utils import AveragedModel
from torch.utils.data import ConcatDataset, DataLoader, Sampler
from tqdm import tqdm

from abc_core.cores import free_cores
from abc_core.data.augment import AugmentConfig
from abc_core.data.dataset import ChunkDataset, DataConfig, EpisodeRef, environment_stats
from abc_core.data.labels import label_vocabulary
from abc_core.data.mixture import MixtureSampler, normalize_weights
from abc_core.data.norm import STD_FLOOR, NormStats, Stats
from abc_core.models.fast import FastTokenizer
from abc_core.models.policy import FlowPolicy, build_policy, without_environment
from abc_core.models.resnet import ResNet
from abc_core.plots import pyplot, save_png
from abc_core.sim.tool_space import dimension_names
from abc_core.train.checkpoint import EMA_WEIGHTS, latest, load_checkpoint, save_checkpoint, step_dir
from abc_core.train.config import RANDOM_VISION_LR_SCALE, TrainConfig, recipe_of
from abc_core.train.job import TrainJob
from abc_core.train.placements import PlacementRenders
from abc_core.workspace import remove_stale_temps

log = logging.getLogger(__name__)
VAL_NOISE_SEED = 1234  #: the noise of every offline evaluation, so that its numbers compare across steps


class RunRecorder(Protocol):
    """Where a run reports its start, metrics, checkpoints and end (rank 0 only). `catalog.Catalog` is one."""

    def record_run(self, run_id: str, kind: str, config: dict, run_dir: str, parent: str | None,
                   selection: dict | None) -> None: ...

    def record_metrics(self, run_id: str, step: int, metrics: dict[str, float]) -> None: ...

    def record_checkpoint(self, checkpoint_id: str, run_id: str, step: int, preset: str, conditioning: str,
                          path: str, parent: str | None, mixture: dict | None, metrics: dict,
                          family: str = "dit") -> None: ...

    def prune_checkpoint(self, checkpoint_id: str) -> None: ...

    def finish_run(self, run_id: str) -> None: ...


class Mixture(ConcatDataset):
    """The training set's parts as one dataset whose samples are addressed as (epoch, index), so that a sample's
    augmentation differs from one epoch to the next."""

    def __getitem__(self, key: tuple[int, int] | int) -> dict:
        epoch, index = key if isinstance(key, tuple) else (0, key)
        part = bisect.bisect_right(self.cumulative_sizes, index)
        return self.datasets[part].sample(index - (self.cumulative_sizes[part - 1] if part else 0), epoch)


class BatchStream(Sampler[list[tuple[int, int]]]):
    """This rank's micro-batches of (epoch, index) from an endless, seeded order of samples (epoch after epoch of
    the mixture's draws), starting at global micro-batch `start`: the data position a resume continues from."""

    def __init__(self, sizes: list[int], weights: list[float], micro_batch: int, start: int, seed: int, rank: int,
                 world: int, sample_weights: list[np.ndarray] | None = None):
        self.sizes, self.weights, self.micro_batch = sizes, weights, micro_batch
        self.sample_weights = sample_weights
        self.start, self.seed, self.rank, self.world = start, seed, rank, world
        self.epoch_len = sum(sizes)

    def order(self, epoch: int) -> np.ndarray:
        sampler = MixtureSampler(self.sizes, self.weights, self.epoch_len, seed=self.seed,
                                 sample_weights=self.sample_weights)
        sampler.set_epoch(epoch)
        return sampler.global_order()[: self.epoch_len]

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        per_rank = self.micro_batch // self.world
        epoch, cache = -1, None
        g = self.start
        while True:
            first = g * self.micro_batch + self.rank * per_rank
            picks = []
            for k in range(first, first + per_rank):
                if k // self.epoch_len != epoch:
                    epoch = k // self.epoch_len
                    cache = self.order(epoch)
                picks.append((epoch, int(cache[k % self.epoch_len])))
            yield picks
            g += 1

    def __len__(self) -> int:  # endless; DataLoader only asks when it is told nothing else
        return 2**62


def distributed() -> tuple[int, int, int]:
    """(rank, local rank, world size), joining the process group torchrun set up the environment for."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")), world


def training_threads(cfg: TrainConfig) -> int:
    """Torch threads of one rank: as set, else its share of the cores, less one per DataLoader worker (see
    `abc_core.cores`). A process alone takes the cores the machine's other work leaves free; torchrun's local
    ranks, which start together and would count each other as that work, split the cores they may run on."""
    if cfg.threads:
        return cfg.threads
    ranks_here = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    cores = free_cores() if ranks_here == 1 else len(os.sched_getaffinity(0))
    return max(1, cores // ranks_here - cfg.loader_workers)


def ema_average(decay: float):
    """AveragedModel's update: ema ← d·ema + (1 − d)·w with d = min(decay, (1 + n) / (10 + n)), so that the
    average of a short run is not dominated by its random start."""

    def update(averaged: list[torch.Tensor], current: list[torch.Tensor], n: torch.Tensor) -> None:
        d = min(decay, (1 + float(n)) / (10 + float(n)))
        for a, c in zip(averaged, current, strict=True):
            a.lerp_(c.detach(), 1 - d)

    return update


def pick_device(cfg: TrainConfig, local_rank: int) -> torch.device:
    if cfg.device == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    return torch.device(cfg.device)


def bf16_step(cfg: TrainConfig, device: torch.device) -> bool:
    """bf16 autocast of the whole step: asked for, or `auto` on a CUDA device that supports it."""
    return cfg.precision == "bf16" or (
        cfg.precision == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported())


def autocast(cfg: TrainConfig, device: torch.device):
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16_step(cfg, device) else nullcontext()


def cpu_has_amx_bf16() -> bool:
    return torch.cpu._is_amx_tile_supported() and torch.cpu._is_avx512_bf16_supported()


def bf16_convolutions(cfg: TrainConfig, device: torch.device, policy: FlowPolicy) -> bool:
    """`auto` on a CPU with AMX-BF16 runs a ResNet's convolutions, and only those, in bf16: there they were
    measured 1.9× faster than fp32, where the small head's bf16 matmuls were slower than fp32 ones (bench.train)."""
    return (cfg.precision == "auto" and device.type == "cpu" and isinstance(getattr(policy, "vision", None), ResNet)
            and cpu_has_amx_bf16())


def precision_applied(cfg: TrainConfig, device: torch.device, policy: FlowPolicy) -> str:
    """What `cfg.precision` became on this device, as the run's config records it."""
    if bf16_convolutions(cfg, device, policy):
        return "bf16 convolutions"
    return "bf16" if bf16_step(cfg, device) else "fp32"


def vision_lr_scale(cfg: TrainConfig, policy: FlowPolicy) -> float:
    """The vision encoder's LR multiple: as set, else 0.1 for pretrained weights (ABC's value for DINOv3) and, for
    an encoder that starts from random weights, which has everything to learn, its recipe's (RANDOM_VISION_LR_SCALE:
    1.0, the tiny recipe's vision stage 0.3)."""
    if cfg.vision_lr_scale is not None:
        return cfg.vision_lr_scale
    return 0.1 if policy.config.vision_weights else RANDOM_VISION_LR_SCALE[recipe_of(policy.config.preset)]


def param_groups(policy: FlowPolicy, cfg: TrainConfig) -> list[dict]:
    """Vision encoder at lr × `vision_lr_scale`; no weight decay on biases, norms and embeddings (1-D tensors)."""
    groups: dict[tuple[bool, bool], list] = {}
    for name, p in policy.named_parameters():
        if p.requires_grad:
            groups.setdefault((name.startswith("vision."), p.ndim >= 2), []).append(p)
    scale = vision_lr_scale(cfg, policy)
    return [{"params": ps, "lr": cfg.lr * (scale if vision else 1.0),
             "weight_decay": cfg.weight_decay if decay else 0.0, "name": f"{'vision' if vision else 'head'}"}
            for (vision, decay), ps in groups.items()]


def fast_tokenizer(job: TrainJob, samples: int = 4096) -> FastTokenizer:
    """ABC-VLA's FAST tokenizer for a fresh xattn-fast run: its BPE trained on up to `samples` normalized action
    chunks drawn evenly from the training episodes (actions only: no frame is decoded)."""
    data = ChunkDataset(job.train_episodes, NormStats.load(Path(job.norm_stats)), DataConfig(images=False))
    picks = np.linspace(0, len(data) - 1, min(samples, len(data))).round().astype(int)
    chunks = np.stack([data[int(i)]["actions"].numpy() for i in picks])
    v = job.policy.vla
    tokenizer = FastTokenizer.train(chunks, vocab_size=v.fast_vocab, scale=v.fast_scale)
    log.info("%s: FAST tokenizer trained on %d chunks: %d tokens, %.1f per chunk", job.run_id, len(chunks),
             tokenizer.vocab_size, np.mean([len(t) for t in tokenizer.encode(chunks)]))
    return tokenizer


def augmentation(cfg: TrainConfig) -> AugmentConfig | None:
    """The training images' augmentation: ABC's, without the top view's rotation and crop unless
    `augment_geometry`."""
    if not cfg.augment:
        return None
    return AugmentConfig() if cfg.augment_geometry else AugmentConfig(max_rotation_deg=0.0, min_crop=1.0)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def datasets(episodes: list[EpisodeRef], norm: NormStats, config: DataConfig, mixture: dict[str, float] | None,
             environment: Stats | None = None, features: dict[str, np.ndarray] | None = None
             ) -> tuple[Mixture, list[int], list[float]]:
    """The training set as one dataset per mixture part (by default each source dataset is one), with the
    mixture's weights (default: by steps)."""
    names = sorted({e.mixture_part for e in episodes})
    parts = [ChunkDataset([e for e in episodes if e.mixture_part == n], norm, config, environment, features)
             for n in names]
    sizes = [len(p) for p in parts]
    if mixture:
        unknown = set(mixture) - set(names)
        if unknown:
            raise ValueError(f"mixture names parts with no selected episodes: {sorted(unknown)}")
        w = normalize_weights({n: mixture.get(n, 0.0) for n in names})
    else:
        w = normalize_weights(dict(zip(names, sizes, strict=True)))
    return Mixture(parts), sizes, [w[n] for n in names]


def sample_weights(parts: list[ChunkDataset], cfg: TrainConfig) -> list[np.ndarray] | None:
    """Per part, each sample's chance of being drawn relative to the others: 1 + keyframe_weight · its keyframe
    score over the part's mean score + start_weight · (1 in the first start_steps of its episode window) over that
    indicator's mean (None when both weights are 0: uniform)."""
    if not cfg.keyframe_weight and not cfg.start_weight:
        return None

    def relative(scores: np.ndarray) -> np.ndarray:
        return scores / max(float(scores.mean()), 1e-9)

    out = []
    for p in parts:
        w = np.ones(len(p))
        if cfg.keyframe_weight:
            w += cfg.keyframe_weight * relative(p.keyframe_scores())
        if cfg.start_weight:
            w += cfg.start_weight * relative(p.start_scores(cfg.start_steps))
        out.append(w)
    return out


@torch.no_grad()
def evaluate(policy: FlowPolicy, data: ChunkDataset, cfg: TrainConfig, device: torch.device) -> dict[str, float]:
    """val loss (the training loss on held-out steps, fixed noise) and val action error (mean L2 over the chunk
    between 10-step samples without a prefix and the true actions, in normalized units, over the action dimensions
    that move in the data: a near-constant one says nothing of the policy); with an environment-state readout,
    val state error (its mean squared error, normalized units)."""
    policy.eval()
    moving = torch.from_numpy(~data.norm.actions.near_constant).to(device)
    size = max(1, cfg.batch_size // max(1, cfg.accumulate))
    picks = np.linspace(0, len(data) - 1, min(len(data), size * cfg.val_batches)).astype(int)
    generator = torch.Generator().manual_seed(VAL_NOISE_SEED)
    losses, errors, weights, state_errors = [], [], [], []
    loader = DataLoader(torch.utils.data.Subset(data, picks.tolist()), batch_size=size)
    for batch in loader:
        batch = to_device(batch, device)
        given = {"features": batch["vision_features"]} if "vision_features" in batch else {}
        if "images" not in batch and not given:  # a head that reads no image: given the recorded state
            given = {"true_environment": batch["environment_state"]}
        with autocast(cfg, device):
            losses.append(policy.loss(batch, policy.draw(len(batch["actions"]), generator)).item())
            cond = policy.encode(batch.get("images"), batch["state"], list(batch["prompt"]), **given)
            sampled = policy.sample(cond, generator=generator).float()
        if cond.environment is not None and "environment_state" in batch:
            state_errors.append(policy.aux_state_loss(cond.environment, batch).item())
        valid = ~batch["action_is_pad"]
        l2 = ((sampled - batch["actions"]) * moving).norm(dim=-1)
        errors.append((l2 * valid).sum().item())
        weights.append(valid.sum().item())
    policy.train()
    return {"val_loss": float(np.mean(losses)), "val_action_error": float(sum(errors) / max(1, sum(weights))),
            **({"val_state_error": float(np.mean(state_errors))} if state_errors else {})}


@torch.no_grad()
def vision_features(policy: FlowPolicy, parts: list[ChunkDataset], device: torch.device, batch: int = 64,
                    progress: bool = False) -> dict[str, np.ndarray]:
    """cache_uri -> (T, cameras, summary width) float32: the (frozen) vision encoder's summaries of every frame of
    every episode in `parts`, unaugmented, as the policy computes them when it runs."""
    policy.eval()
    uris = {e.cache_uri: part for part in parts for e in part.episodes}
    out = {}
    for uri, part in tqdm(uris.items(), desc="vision features", unit="episode", disable=not progress):
        frames = part.frames(uri)
        chunks = [policy.summaries(torch.from_numpy(frames[i: i + batch]).permute(0, 1, 4, 2, 3).to(device))[0]
                  for i in range(0, len(frames), batch)]
        out[uri] = torch.cat(chunks).float().cpu().numpy()
    policy.train()
    return out


def write_curves(run_dir: Path, history: list[dict]) -> Path | None:
    """loss_curves.png: train loss, val loss and val action error against step."""
    if not history:
        return None
    fig, axes = pyplot().subplots(1, 2, figsize=(10, 3.6))
    for name, ax in (("train_loss", axes[0]), ("val_loss", axes[0]), ("val_action_error", axes[1])):
        points = [(h["step"], h[name]) for h in history if name in h]
        if points:
            ax.plot(*zip(*points, strict=True), label=name.replace("_", " "), marker="." if len(points) < 50 else None)
    for ax, title in zip(axes, ("flow-matching loss", "val action error (normalized L2)"), strict=True):
        ax.set_xlabel("step")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    return save_png(fig, Path(run_dir) / "loss_curves.png", dpi=110)


class Trainer:
    def __init__(self, job: TrainJob, progress: bool = True, recorder: RunRecorder | None = None):
        self.job, self.cfg = job, job.train
        self.rank, self.local_rank, self.world = distributed()
        self.main = self.rank == 0
        self.device = pick_device(self.cfg, self.local_rank)
        self.run_dir = Path(job.run_dir)
        self.progress = progress and self.main
        micro = self.cfg.batch_size // self.cfg.accumulate
        if micro * self.cfg.accumulate != self.cfg.batch_size or micro % self.world:
            raise ValueError(f"batch size {self.cfg.batch_size} must split into {self.cfg.accumulate} micro-batches "
                             f"divisible by {self.world} ranks")
        self.micro_batch = micro
        self.recorder = recorder if self.main else None
        self.threads = training_threads(self.cfg)
        self.vision_steps = self.cfg.vision_steps
        self.freeze_vision = False  #: the whole run trains on a frozen encoder's features (set by the job)

    # -- state --------------------------------------------------------------------------------------------------
    def _labels(self, resume: Path | None) -> dict:
        """The operators and subtasks the policy is conditioned on: a resumed run's own, else its training
        episodes' added to its parent checkpoint's."""
        if resume is not None:
            kept = json.loads((resume / "config.json").read_text()).get("labels")
            if kept is not None:
                return kept
        parent = None
        if self.job.init_from:
            config = Path(self.job.init_from) / "config.json"
            parent = json.loads(config.read_text()).get("labels") if config.is_file() else None
        return label_vocabulary(self.job.train_episodes, parent)

    def _build(self) -> None:
        cfg, job = self.cfg, self.job
        torch.manual_seed(cfg.seed)
        resume = latest(self.run_dir)
        if resume is not None:
            policy = load_checkpoint(resume, weights="trained").policy
        elif job.init_from:  # the parent's evaluated weights (its EMA where it kept one)
            parent = load_checkpoint(job.init_from)
            policy = parent.policy  # the parent's architecture and weights; this job's training knobs
            policy.config = replace(parent.policy.config, **{k: getattr(job.policy, k) for k in (
                "max_prefix", "prefix_noise", "time_alpha", "flow_draws", "p_operator", "p_subtask", "p_drop_proprio")})
        else:
            policy = build_policy(job.policy)
            if job.policy.conditioning == "xattn-fast":
                policy.fast = fast_tokenizer(job)
        self.labels = self._labels(resume)
        self.policy = policy.to(self.device)
        self.policy.prompt_encoder_trainable(not cfg.freeze_text)
        if bf16_convolutions(cfg, self.device, self.policy):
            self.policy.vision.trunk_dtype = torch.bfloat16  # the EMA copy below keeps it
        self.ema = None
        if cfg.ema_decay:
            self.ema = AveragedModel(self.policy, multi_avg_fn=ema_average(cfg.ema_decay))
        self.step, self.position, self.best = 0, 0, []
        self.cpu_s = 0.0  #: CPU time training has used so far, over every resume
        self.history: list[dict] = []
        self.optimizer = torch.optim.AdamW(param_groups(self.policy, cfg), lr=cfg.lr, betas=cfg.betas)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self._lr_factor)
        if resume is not None:
            state = torch.load(resume / "trainer.pt", map_location="cpu", weights_only=False)
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.step, self.position, self.best = state["step"], state["position"], state["best"]
            self.cpu_s = state.get("cpu_s", 0.0)
            if self.ema is not None and (resume / EMA_WEIGHTS).is_file():
                self.ema.module.load_state_dict(load_file(str(resume / EMA_WEIGHTS), device=str(self.device)))
                self.ema.n_averaged.fill_(self.step)
            self.history = [h for h in state["history"] if h["step"] <= self.step]
            rngs = state["rng"][self.rank]
            torch.set_rng_state(rngs["torch"])
            random.setstate(rngs["python"])
            np.random.set_state(rngs["numpy"])
            log.info("resuming %s from step %d (%s)", job.run_id, self.step, resume)
        self._wrap()

    def _wrap(self) -> None:
        """What the loop calls: the policy, in DDP across ranks (which then reduces the gradients of what trains
        now: in a vision stage, the encoder alone), compiled where asked."""
        self.model = self.policy
        if self.world > 1:
            self.model = DistributedDataParallel(self.policy, device_ids=[self.device] if self.device.type == "cuda"
                                                 else None, find_unused_parameters=self._in_vision_stage)
        if self.cfg.compile:
            self.model = torch.compile(self.model)

    @property
    def _in_vision_stage(self) -> bool:
        return self.step < self.vision_steps

    def _parent_environment_stats(self) -> Stats | None:
        """The environment-state normalization of the checkpoint this run starts from, where it kept one. A finetune
        or DAgger round keeps it, as it keeps the parent's action normalization: the parent's readout estimates
        in those units, and its head reads them, so stats recomputed over the round's episodes (other starts)
        would shift every estimate the head is given (by 4 cm in y, measured on a DAgger round of bottles)."""
        config = Path(self.job.init_from) / "config.json" if self.job.init_from else None
        kept = json.loads(config.read_text()).get("environment_stats") if config and config.is_file() else None
        if kept is None:
            return None
        if self.main:
            log.info("%s: keeping the environment-state normalization of %s", self.job.run_id, self.job.init_from)
        return Stats.from_json(kept)

    @property
    def _head_blind(self) -> bool:
        """Whether the head never reads the images in training: it is given the recorded environment state in
        every sample (estimate conditioning, p_true_environment 1), so only the encoder's own loss needs frames."""
        c = self.policy.config
        return c.conditioning == "estimate" and c.p_true_environment == 1

    @property
    def _renders_only(self) -> bool:
        """Whether the vision stage trains on the placement renders alone: they are first frames, and the target
        is where the objects start (environment_at start), which a demonstration's later frames may no longer
        show."""
        return self.placements is not None and self.policy.config.environment_at == "start"

    def _environment_targets(self) -> Stats | None:
        """With aux_state_weight, the stats the training episodes' environment state is normalized with; the job's
        policy gets that state's width. Where no training episode recorded one (real robots do not), the run trains
        without that target, and says so in its log and its config; a head that would read the images only through
        that estimate (estimate conditioning) reads their summaries instead (adaln)."""
        job = self.job
        if not job.policy.aux_state_weight:
            return None
        stats = self._parent_environment_stats() or environment_stats(
            job.train_episodes, job.policy.environment_target, job.policy.environment_at)
        if stats is None:
            self.job = replace(job, policy=without_environment(job.policy))
            if self.main:
                log.warning("%s: none of the %d training episodes recorded an environment state: training without "
                            "the environment-state target (aux_state_weight 0, %s conditioning)", job.run_id,
                            len(job.train_episodes), self.job.policy.conditioning)
            return None
        dim = len(stats.mean)
        if job.policy.environment_dim not in (0, dim):
            raise ValueError(f"{job.run_id}: environment_dim {job.policy.environment_dim}, the data's environment "
                             f"state is {dim} wide")
        self.job = job = replace(job, policy=replace(job.policy, environment_dim=dim))
        return stats

    @property
    def evaluated(self) -> FlowPolicy:
        """The weights evaluation uses: the moving average where the run keeps one."""
        return self.ema.module if self.ema is not None else self.policy

    def _rng_states(self) -> list[dict]:
        mine = {"torch": torch.get_rng_state(), "python": random.getstate(), "numpy": np.random.get_state()}
        if self.world == 1:
            return [mine]
        everyone = [None] * self.world
        dist.all_gather_object(everyone, mine)
        return everyone

    # -- the loop -----------------------------------------------------------------------------------------------
    def run(self) -> dict:
        """Train with this rank's share of the cores (`training_threads`), and give the process its threads back."""
        before = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            return self._run()
        finally:
            torch.set_num_threads(before)

    def _run(self) -> dict:
        cfg, job = self.cfg, self.job
        if self.main:
            for stale in remove_stale_temps([self.run_dir / "checkpoints"]):
                log.info("removed %s, left by an interrupted checkpoint write", stale)
        environment = self._environment_targets()
        job = self.job  # with the environment state's width, where the auxiliary target needs it
        self._check_vision_stage(environment)
        self._build()
        norm = NormStats.load(Path(job.norm_stats))
        space = self.policy.config.action_space
        idle = [dimension_names(space)[i] for i in np.flatnonzero(norm.actions.near_constant)]
        if idle and self.main:
            log.warning("%s: action dimensions that barely move in the data (std < %g), normalized at that "
                        "floor and left out of val action error: %s", job.run_id, STD_FLOOR, ", ".join(idle))
        applied = {"threads": self.threads, "vision_lr_scale": vision_lr_scale(cfg, self.policy),
                   "precision": precision_applied(cfg, self.device, self.policy),
                   "near_constant_actions": idle, "vision_steps": self.vision_steps,
                   "freeze_vision": self.freeze_vision}
        # validation reads the policy's chunks alike, unaugmented
        self.val_config = DataConfig(image_size=self.policy.config.image_size, chunk=self.policy.config.chunk,
                                     frame_memory_gb=cfg.frame_memory_gb, action_space=space,
                                     environment_target=self.policy.config.environment_target,
                                     environment_at=self.policy.config.environment_at)
        self.norm, self.environment = norm, environment
        self.placements = self._placements()
        # no frame is decoded for a head that reads none while the encoder trains on renders, or no longer trains
        encoder_on_frames = (self._in_vision_stage and not self._renders_only
                             or not (self.vision_steps or self.freeze_vision))
        train_set, val_set, batches = self._data(images=not self._head_blind or encoder_on_frames)
        applied["placement_renders"] = len(self.placements) if self.placements else 0
        applied["frames_in_memory_gb"] = round(sum(p.frame_bytes for p in [*train_set.datasets, val_set]
                                                   if p.keeps_frames) / 2 ** 30, 3)
        if self.main:  # the run folder says what it trains on: a DAgger round continues from it
            job.save(self.run_dir / "job.json")
        if self.recorder:
            self.recorder.record_run(job.run_id, job.kind, job.to_json() | {"train_episodes": len(
                job.train_episodes), "val_episodes": len(job.val_episodes), "applied": applied}, str(self.run_dir),
                job.parent, job.selection | {"mixture": job.mixture})
        writer = None
        if self.main:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(self.run_dir / "tensorboard"), purge_step=self.step + 1)
        bar = tqdm(total=cfg.steps, initial=self.step, desc=f"train {job.run_id}", disable=not self.progress)
        self.policy.train()
        running = []
        cpu_start, cpu_before = time.process_time(), self.cpu_s
        last = self.step >= cfg.steps or self._over_budget()
        while not last:
            if ((self.freeze_vision or self.vision_steps and self.step >= self.vision_steps)
                    and not self.policy.vision_frozen):
                train_set, val_set, batches = self._policy_stage([*train_set.datasets, val_set])
            vision_only = self._in_vision_stage
            for micro in range(cfg.accumulate):
                batch = to_device(next(batches), self.device)
                if vision_only and self.placements:
                    batch = self.placements.vision_batch(None if self._renders_only else batch, cfg.placement_batch,
                                                         np.random.default_rng([cfg.seed, self.rank, self.position]),
                                                         augmentation(cfg), self.device)
                draws = self.draws(self.position)
                sync = micro == cfg.accumulate - 1 or self.world == 1
                with (nullcontext() if sync else self.model.no_sync()), autocast(cfg, self.device):
                    loss = self.model(batch, draws, vision_only) / cfg.accumulate
                loss.backward()
                running.append(loss.item() * cfg.accumulate)
                self.position += 1
            if cfg.grad_clip_value:
                torch.nn.utils.clip_grad_value_(self.policy.parameters(), cfg.grad_clip_value)
            grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip)
            self.optimizer.step()
            if self.ema is not None:
                self.ema.update_parameters(self.policy)
            self.scheduler.step()
            self.optimizer.zero_grad(set_to_none=True)
            self.step += 1
            bar.update()
            self.cpu_s = cpu_before + time.process_time() - cpu_start
            last = self.step == cfg.steps or self._over_budget()
            if self.step % cfg.log_every == 0 or last:
                train_loss = self._mean_across_ranks(float(np.mean(running)))
                running = []
                self._log({"train_loss": train_loss, "grad_norm": float(grad_norm),
                           "lr": self.scheduler.get_last_lr()[0], "cpu_s": self.cpu_s}, writer)
                bar.set_postfix(loss=f"{train_loss:.4f}")
            if last or (cfg.eval_every and self.step % cfg.eval_every == 0):
                metrics = evaluate(self.evaluated, val_set, cfg, self.device) if self.main else {}
                self._log(metrics, writer)
            if last or (cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0):
                self._checkpoint()
        bar.close()
        summary = {"run_id": job.run_id, "step": self.step, "applied": applied,
                   "best": self.best[0]["id"] if self.best else None,
                   "last": f"{job.run_id}/step_{self.step:07d}", "metrics": self.history[-1] if self.history else {}}
        if self.main:
            writer.close()
            write_curves(self.run_dir, self.history)
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
            if self.recorder:
                self.recorder.finish_run(job.run_id)
        if self.world > 1:
            dist.barrier()
        return summary

    def _check_vision_stage(self, environment: Stats | None) -> None:
        """Whether the run has a vision stage, or trains on a frozen encoder throughout. Either needs a head that
        reads only the camera summaries (what is cached), and a vision stage the environment state to regress:
        where no training episode recorded one (real robots do not), the run trains in one stage, and says so."""
        cfg, job = self.cfg, self.job
        freeze = cfg.freeze_vision
        if freeze is None and job.init_from:  # as the parent left it
            parent = Path(job.init_from) / "config.json"
            freeze = parent.is_file() and json.loads(parent.read_text()).get("vision_frozen", False)
        self.freeze_vision = bool(freeze)
        if not self.vision_steps and not self.freeze_vision:
            return
        policy = job.policy
        if policy.family != "dit" or policy.conditioning not in ("adaln", "estimate"):
            what = f"vision_steps {self.vision_steps}" if self.vision_steps else "a frozen vision encoder"
            raise ValueError(f"{job.run_id}: {what} needs an ABC-DiT policy with adaln or estimate conditioning "
                             f"(the cached features are the camera summaries), not {policy.family} with "
                             f"{policy.conditioning}")
        if self.vision_steps and environment is None:
            if self.main:
                log.warning("%s: no environment state to train the vision stage on: training in one stage",
                            job.run_id)
            self.vision_steps = 0

    def _placements(self) -> PlacementRenders | None:
        """The vision stage's placement renders, where the run asks for them and the stage is still to run. Their
        CPU time counts in the run's as training's does."""
        cfg = self.cfg
        if not cfg.placement_renders or not self._in_vision_stage:
            return None
        start = time.process_time()
        config = self.policy.config
        renders = PlacementRenders.render(cfg.placement_task, cfg.placement_renders, config.image_size,
                                          config.environment_target, self.environment, self.progress)
        spent = time.process_time() - start
        self.cpu_s += spent
        if self.main:
            log.info("%s: %d placement renders of %s for the vision stage in %.0f CPU-s", self.job.run_id,
                     len(renders), cfg.placement_task, spent)
        return renders

    def _data(self, features: dict[str, np.ndarray] | None = None, images: bool = True
              ) -> tuple[Mixture, ChunkDataset, Iterator[dict]]:
        """The training mixture, the validation set and the batch iterator from the current data position: of
        images, of a frozen encoder's `features` of every frame, or (`images` False) of states and actions alone
        (no image decoded in either)."""
        cfg, job = self.cfg, self.job
        config = self.val_config if features is None and images else replace(self.val_config, images=False)
        train_config = replace(config, augment=augmentation(cfg), seed=cfg.seed)
        train_set, sizes, weights = datasets(job.train_episodes, self.norm, train_config, job.mixture,
                                             self.environment, features)
        val_set = ChunkDataset(job.val_episodes or job.train_episodes[:1], self.norm, config, self.environment,
                               features)
        stream = BatchStream(sizes, weights, self.micro_batch, self.position, cfg.seed, self.rank, self.world,
                             sample_weights(train_set.datasets, cfg))
        extra = {"persistent_workers": True, "multiprocessing_context": "forkserver"} if cfg.loader_workers else {}
        batches = iter(DataLoader(train_set, batch_sampler=stream, num_workers=cfg.loader_workers, **extra))
        return train_set, val_set, batches

    def _policy_stage(self, image_sets: list[ChunkDataset]) -> tuple[Mixture, ChunkDataset, Iterator[dict]]:
        """The end of the vision stage (or a resume after it): the encoder and its readout are frozen, in the
        moving average too, their features of every frame of `image_sets` are computed (from the frames they keep
        in memory, where they do), and the data becomes those features."""
        self.policy.freeze_vision()
        self.placements = None  # only the vision stage draws them
        if self.ema is not None:  # the average then holds the very encoder the features come from
            for name in ("vision", "aux_state"):
                if hasattr(self.policy, name):
                    getattr(self.ema.module, name).load_state_dict(getattr(self.policy, name).state_dict())
        self._wrap()
        if self._head_blind:
            if self.main:
                log.info("%s: vision stage over at step %d: encoder frozen; the head is given the recorded "
                         "environment state and reads no frame", self.job.run_id, self.step)
            return self._data(images=False)
        start = time.perf_counter()
        features = vision_features(self.policy, image_sets, self.device, progress=self.progress)
        if self.main:
            log.info("%s: vision stage over at step %d: encoder frozen, features of %d frames in %d episodes computed "
                     "in %.0f s", self.job.run_id, self.step, sum(len(f) for f in features.values()), len(features),
                     time.perf_counter() - start)
        return self._data(features)

    def _lr_factor(self, step: int) -> float:
        """The LR at `step` as a fraction of `lr`: linear warmup, then the schedule. A decay runs over the steps or
        the CPU budget, whichever the run has used more of, so that a budgeted run ends at 0 too."""
        cfg = self.cfg
        factor = min(1.0, (step + 1) / max(1, cfg.warmup_steps))
        if cfg.schedule == "constant":
            return factor
        done = step / cfg.steps
        if cfg.cpu_budget_s:
            done = max(done, self.cpu_s / cfg.cpu_budget_s)
        done = min(1.0, done)
        return factor * (0.5 * (1 + math.cos(math.pi * done)) if cfg.schedule == "cosine" else 1 - done)

    def draws(self, position: int):
        """This rank's rows of global micro-batch `position`'s random draws (noise, t, prefix lengths,
        conditioning dropout): the same whatever the number of ranks, and the same after a resume."""
        generator = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + position)
        per_rank = self.micro_batch // self.world
        return self.policy.draw(self.micro_batch, generator).rows(self.rank * per_rank, (self.rank + 1) * per_rank)

    def _over_budget(self) -> bool:
        """Whether the CPU budget is spent. Rank 0's clock decides for every rank, so that all stop at the same
        step and a schedule over the budget gives them the same LR."""
        if self.cfg.cpu_budget_s is None:
            return False
        if self.world > 1:
            clock = torch.tensor([self.cpu_s], dtype=torch.float64, device=self.device)
            dist.broadcast(clock, 0)
            self.cpu_s = clock.item()
        return self.cpu_s >= self.cfg.cpu_budget_s

    def _mean_across_ranks(self, value: float) -> float:
        if self.world == 1:
            return value
        t = torch.tensor([value], device=self.device)
        dist.all_reduce(t)
        return t.item() / self.world

    def _log(self, metrics: dict[str, float], writer) -> None:
        if not self.main or not metrics:
            return
        if self.history and self.history[-1]["step"] == self.step:
            self.history[-1].update(metrics)
        else:
            self.history.append({"step": self.step, **metrics})
        for name, value in metrics.items():
            writer.add_scalar(name, value, self.step)
        if self.recorder:
            self.recorder.record_metrics(self.job.run_id, self.step, metrics)

    def _checkpoint(self) -> None:
        states = self._rng_states()
        if not self.main:
            dist.barrier()
            return
        job = self.job
        metrics = {k: v for k, v in (self.history[-1] if self.history else {}).items() if k != "step"}
        folder = step_dir(self.run_dir, self.step)
        checkpoint_id = f"{job.run_id}/step_{self.step:07d}"
        error = metrics.get("val_action_error", float("inf"))
        ranked = sorted([*[b for b in self.best if b["id"] != checkpoint_id],
                         {"id": checkpoint_id, "step": self.step, "error": error}], key=lambda b: b["error"])
        keep = ranked[: self.cfg.keep_best]
        trainer = {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                   "step": self.step, "position": self.position, "best": keep, "history": self.history,
                   "rng": states, "cpu_s": self.cpu_s}
        meta = {"run_id": job.run_id, "step": self.step, "parent": job.parent, "metrics": metrics,
                "ema_decay": self.cfg.ema_decay, "vision_frozen": self.policy.vision_frozen,
                "mixture": job.mixture, "kind": job.kind, "labels": self.labels,
                **({"environment_stats": self.environment.to_json()} if self.environment is not None else {})}
        save_checkpoint(folder, self.policy, meta, Path(job.norm_stats), trainer,
                        vocabulary_from=Path(job.init_from) if job.init_from else None,
                        ema=self.ema.module if self.ema is not None else None)
        self.best = keep
        if self.recorder:
            config = self.policy.config
            self.recorder.record_checkpoint(checkpoint_id, job.run_id, self.step, config.preset, config.conditioning,
                                           str(folder), job.parent, job.mixture, metrics, config.family)
        kept = {step_dir(self.run_dir, b["step"]) for b in keep} | {folder}
        for older in (self.run_dir / "checkpoints").glob("step_*"):
            if older == folder:
                continue
            (older / "trainer.pt").unlink(missing_ok=True)  # only the newest is resumed from
            if older not in kept:  # neither among the best k nor the newest
                shutil.rmtree(older, ignore_errors=True)
                if self.recorder:
                    self.recorder.prune_checkpoint(f"{job.run_id}/{older.name}")
        if self.world > 1:
            dist.barrier()


def train(job: TrainJob, progress: bool = True, recorder: RunRecorder | None = None) -> dict:
    """Run (or resume) `job` in this process; under torchrun, every rank calls this."""
    return Trainer(job, progress, recorder).run()
