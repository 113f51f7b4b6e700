"""ABC-DiT: a shared vision encoder (a ViT, or a small ResNet that trains from scratch) over the three cameras, a
prompt encoder, a proprio MLP and the DiT action head, trained by flow matching with training-time RTC, sampled
with 10 Euler steps that keep an executed prefix pinned.

Time convention: t = 1 is noise. x_t = (1 − t)·a + t·ε and the head predicts u = ε − a, so an Euler step from t
to t − Δ is x ← x − Δ·u."""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from abc_core import layout
from abc_core.models.dit import ActionHead, HeadConfig
from abc_core.models.layers import CrossAttention
from abc_core.models.resnet import RESNET_PRESETS, ResNet, ResNetConfig
from abc_core.models.text import BuiltinText
from abc_core.models.vit import VIT_PRESETS, ViT, ViTConfig
from abc_core.sim.tool_space import widths

if TYPE_CHECKING:
    from abc_core.models.vla import VLAConfig

#: how the images reach the head: "xattn", pooled tokens its blocks cross-attend to; "adaln", camera summaries in
#: its AdaLN conditioning vector only; "both"; "estimate", only through the environment-state estimate read from
#: them (environment_input), so the head acts on a few supervised numbers and cannot fit the demonstrations' pixels
CONDITIONINGS = ("xattn", "adaln", "both", "estimate")
BACKBONES = {"vit": ViTConfig, "resnet": ResNetConfig}


#: the policy families: ABC-DiT (abc_core.models.policy) and ABC-VLA (abc_core.models.vla)
FAMILIES = ("dit", "vla")
VLA_CONNECTORS = ("adaln", "xattn", "xattn-fast")


@dataclass(frozen=True)
class PolicyConfig:
    preset: str = "tiny"
    #: ABC-DiT: one of CONDITIONINGS; ABC-VLA: its connector, one of VLA_CONNECTORS
    conditioning: str = "xattn"
    family: str = "dit"  #: one of FAMILIES
    vla: VLAConfig | None = None  #: ABC-VLA's VLM and connector settings (family vla); the vision field is unused
    vision: ViTConfig | ResNetConfig = field(default_factory=lambda: VIT_PRESETS["tiny"])
    head: HeadConfig = field(default_factory=lambda: HeadConfig(128, 4, 4))
    text_dim: int = 512
    queries_per_image: int = 12
    cameras: int = len(layout.CAMERA_ROLES)
    #: what the actions are (abc_core.sim.tool_space.ACTION_SPACES): "joint", ABC's joint targets; "tool", each
    #: tool point's pose and gripper, turned into joint targets by inverse kinematics when run. It sets the widths
    #: below (tool: the state is the joints and their tool pose, 34; the actions 20)
    action_space: str = "joint"
    state_dim: int = layout.DIM
    action_dim: int = layout.DIM
    chunk: int = layout.CHUNK
    max_prefix: int = 7  #: training-time RTC draws a prefix length from 0..max_prefix per sample
    prefix_noise: float = 0.05
    time_alpha: float = 1.0  #: flow times drawn from Beta(time_alpha, 1): 1 is uniform; above 1 favours noisy times
    flow_draws: int = 1  #: (ε, t) draws per training sample, all on one encoding of its observation (ABC-VLA's k)
    p_operator: float = 0.2  #: conditioning dropout: operator id appended to the prompt with this probability
    p_subtask: float = 0.2  #: subtask appended (where annotated)
    p_drop_proprio: float = 0.1
    #: weight of an auxiliary loss in training: the action chunk regressed from the camera summaries alone (no
    #: proprio, no prompt), which hands the vision encoder a direct gradient towards what decides the actions; 0: none
    aux_action_weight: float = 0.0
    #: weight of an auxiliary loss in training: the step's recorded environment state (in simulation, where the
    #: objects are) regressed from the camera summaries alone, where the data has one; a supervised signal that
    #: teaches the encoder to find the objects long before the action loss does (README: learning); 0: none
    aux_state_weight: float = 0.0
    #: what of the recorded environment state that loss regresses (layout.ENVIRONMENT_TARGETS): "pose", every
    #: object's position and quaternion as recorded; "position"; "position_axis", the position and an axis
    #: representation a symmetric object's look decides, where its quaternion is ambiguous (README: learning)
    environment_target: str = "pose"
    environment_dim: int = 0  #: width of that target; 0: the training loop sets it from the data
    #: the head is also conditioned on that estimate of the environment state (needs aux_state_weight), so vision
    #: reaches the actions through a few supervised numbers (where the objects are); the tiny recipe's, with
    #: estimate conditioning and the starting poses (README: learning)
    environment_input: bool = False
    #: in training, the head is given the recorded state in place of the estimate with this probability (teacher
    #: forcing: it learns to act on the objects' poses before the estimate is good, and to trust the estimate after)
    p_true_environment: float = 0.5
    environment_at: str = "step"  #: one of layout.ENVIRONMENT_AT
    #: std of the Gaussian noise (normalized units) added to the recorded state where the head is given it in
    #: training, so that it learns to act on an estimate that is that far off
    environment_noise: float = 0.0
    vision_weights: str | None = None  #: DINOv3 or CLIP weights file the vision encoder starts from
    text_weights: str | None = None  #: a CLIP folder (weights, vocab.json, merges.txt); None: the built-in encoder
    text_dims: tuple[int, int, int, int] | None = None  #: CLIP text (vocab, width, depth, context), once loaded

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"model family {self.family!r}: expected one of {', '.join(FAMILIES)}")
        if (self.family == "vla") != (self.vla is not None):
            raise ValueError("an ABC-VLA config (family vla) needs its vla settings, and only it has them")
        allowed = VLA_CONNECTORS if self.family == "vla" else CONDITIONINGS
        if self.conditioning not in allowed:
            raise ValueError(f"{'connector' if self.family == 'vla' else 'conditioning'} {self.conditioning!r}: "
                             f"expected one of {', '.join(allowed)}")
        if self.family == "vla" and (self.aux_action_weight or self.aux_state_weight or self.vision_weights
                                     or self.text_weights):
            raise ValueError("ABC-VLA has no auxiliary losses and no separate vision or text weights (its VLM "
                             "folder is vla.vlm_weights)")
        if not 0 <= self.max_prefix < self.chunk:
            raise ValueError(f"max_prefix {self.max_prefix}: expected 0..{self.chunk - 1}")
        if self.family == "vla" and self.action_space != "joint":
            raise ValueError(f"action space {self.action_space!r}: ABC-VLA acts in joint space")
        state_width, action_width = widths(self.action_space)
        if self.action_dim != action_width or self.state_dim < state_width:
            raise ValueError(f"action space {self.action_space}: actions are {action_width} wide and the state at "
                             f"least {state_width}, not {self.action_dim} and {self.state_dim} (preset() sets them)")
        if self.time_alpha <= 0:
            raise ValueError(f"time_alpha {self.time_alpha}: expected > 0")
        if self.flow_draws < 1:
            raise ValueError(f"flow_draws {self.flow_draws}: expected >= 1")
        if self.aux_action_weight < 0 or self.aux_state_weight < 0:
            raise ValueError(f"aux_action_weight {self.aux_action_weight}, aux_state_weight {self.aux_state_weight}:"
                             " expected >= 0")
        if self.environment_input and not self.aux_state_weight:
            raise ValueError("environment_input needs aux_state_weight > 0: the estimate it conditions on is trained "
                             "by that loss")
        layout.check_environment_target(self.environment_target)
        if self.conditioning == "estimate" and not self.environment_input:
            raise ValueError("conditioning 'estimate' needs environment_input: the head reads the images only "
                             "through the environment-state estimate")
        layout.check_environment_at(self.environment_at)
        if self.environment_at == "start" and self.environment_input and self.p_true_environment != 1:
            raise ValueError(f"environment_at start with environment_input: p_true_environment "
                             f"{self.p_true_environment}, expected 1 (the head is trained on the recorded start, and "
                             "run on the estimate a runner holds from the episode's first observation)")
        if self.environment_noise < 0:
            raise ValueError(f"environment_noise {self.environment_noise}: expected >= 0")
        if not 0 <= self.p_true_environment <= 1:
            raise ValueError(f"p_true_environment {self.p_true_environment}: expected a probability")
        if self.vision_weights and self.vision.kind != "vit":
            raise ValueError(f"vision_weights {self.vision_weights}: pretrained weights are for a ViT backbone, "
                             f"not {self.vision.kind}")

    @property
    def holds_start(self) -> bool:
        """Whether a runner estimates the environment state once per episode, from its first observation, and
        gives the head that estimate from then on (environment_at start, with environment_input)."""
        return self.environment_input and self.environment_at == "start"

    @property
    def image_size(self) -> int:
        """The square size every camera image is given to the policy at."""
        return self.vla.image_size if self.vla is not None else self.vision.image_size

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> PolicyConfig:
        vision = {k: tuple(v) if isinstance(v, list) else v for k, v in d["vision"].items()}  # JSON has no tuples
        dims = tuple(d["text_dims"]) if d.get("text_dims") else None
        backbone = BACKBONES[vision.get("kind", "vit")]  # checkpoints from before the ResNet have ViTs
        vla = None
        if d.get("vla"):
            from abc_core.models.vla import VLAConfig

            vla = VLAConfig(**d["vla"])
        return cls(**{**d, "vision": backbone(**vision), "head": HeadConfig(**d["head"]), "text_dims": dims,
                      "vla": vla})


#: Action-head sizes; with the ViT-B backbone these are the paper's S, B, L and xL (see README: model sizes).
HEAD_PRESETS = {
    "tiny": HeadConfig(128, 4, 4),
    "S": HeadConfig(768, 10, 12),
    "B": HeadConfig(1024, 11, 16),
    "L": HeadConfig(1280, 18, 20),
    "xL": HeadConfig(1536, 32, 24),
}


#: each preset's vision encoder by backbone; the paper's sizes use ViT-B
VISION_PRESETS = {
    "vit": lambda name: VIT_PRESETS["tiny" if name == "tiny" else "B"],
    "resnet": lambda name: RESNET_PRESETS["tiny" if name == "tiny" else "18"],
}
DEFAULT_BACKBONE = {"tiny": "resnet"}  #: presets not named here default to the paper's ViT
#: the tiny preset's own choices for training from scratch on a CPU (README: learning); the paper's sizes keep ABC's.
#: The head acts in tool space on the objects' starting poses, which the vision encoder reads from the first frame
#: (estimate conditioning); where the data records no environment state (real robots), the run trains without that
#: target and the head reads the camera summaries instead (adaln)
TINY_RECIPE = {"time_alpha": 3.0, "conditioning": "estimate", "aux_state_weight": 1.0, "environment_input": True,
               "p_true_environment": 1.0, "environment_at": "start", "environment_target": "position_axis",
               "environment_noise": 0.1, "chunk": 16, "action_space": "tool"}


#: ABC-VLA's presets (abc_core.models.vla.VLA_PRESETS): a narrow VLM for tests and CPUs, and the paper's 4B
VLA_PRESETS = ("vla-tiny", "vla-4b")


def preset(name: str, backbone: str | None = None, **overrides) -> PolicyConfig:
    """The `name` preset with a `backbone` (vit or resnet; None: the preset's default); `overrides` are fields of
    its PolicyConfig, where a dict under "vision" changes fields of the backbone's config and None keeps the
    preset's value. An ABC-VLA preset (VLA_PRESETS) takes `vlm_weights` (a local folder) and no backbone."""
    if name in VLA_PRESETS:
        from abc_core.models.vla import vla_preset

        if backbone:
            raise ValueError(f"--backbone {backbone}: ABC-VLA's vision encoder is its VLM's SigLIP")
        return vla_preset(name, **overrides)
    if overrides.pop("vlm_weights", None):
        raise ValueError(f"--vlm-weights is ABC-VLA's; preset {name!r} is ABC-DiT's")
    if name not in HEAD_PRESETS:
        raise ValueError(f"unknown model preset {name!r}; available: {', '.join([*HEAD_PRESETS, *VLA_PRESETS])}")
    backbone = backbone or DEFAULT_BACKBONE.get(name, "vit")
    if backbone not in VISION_PRESETS:
        raise ValueError(f"unknown backbone {backbone!r}; available: {', '.join(VISION_PRESETS)}")
    vision = VISION_PRESETS[backbone](name)
    if isinstance(overrides.get("vision"), dict):  # e.g. {"summary": "keypoints"} from a CLI's JSON
        vision = replace(vision, **overrides.pop("vision"))
    recipe = TINY_RECIPE if name == "tiny" else {}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    state_dim, action_dim = widths(overrides.get("action_space", recipe.get("action_space", "joint")))
    overrides = {"state_dim": state_dim, "action_dim": action_dim, **overrides}
    return PolicyConfig(**{"preset": name, "vision": vision, "head": HEAD_PRESETS[name], **recipe, **overrides})


def without_environment(config: PolicyConfig) -> PolicyConfig:
    """`config` as it trains on data that records no environment state (a real robot's): no target to regress, no
    estimate of it for the head, which reads the camera summaries instead where it would have read only that
    estimate (estimate conditioning becomes adaln)."""
    conditioning = "adaln" if config.conditioning == "estimate" else config.conditioning
    return replace(config, aux_state_weight=0.0, environment_input=False, conditioning=conditioning)


def vision_encoder(config: ViTConfig | ResNetConfig) -> nn.Module:
    return ResNet(config) if config.kind == "resnet" else ViT(config)


class AttentionPool(nn.Module):
    """`queries` learned latent tokens per image attend to that image's patch tokens."""

    def __init__(self, width: int, vision_width: int, heads: int, queries: int, cameras: int):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(1, queries, width) * 0.02)
        self.camera = nn.Parameter(torch.randn(cameras, 1, width) * 0.02)
        self.attn = CrossAttention(width, heads, memory_dim=vision_width)
        self.norm = nn.LayerNorm(width)

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        """(B, cameras, P, vision_width) -> (B, cameras·queries, width)."""
        b, cams, p, w = patches.shape
        q = (self.queries + self.camera[None]).expand(b, -1, -1, -1).reshape(b * cams, -1, self.queries.shape[-1])
        pooled = self.attn(q, patches.reshape(b * cams, p, w)) + q
        return self.norm(pooled).reshape(b, cams * self.queries.shape[1], -1)


@dataclass
class Conditioning:
    """What the head needs besides the noisy chunk; computed once per observation, reused by every Euler step."""

    vector: torch.Tensor  # (B, width)
    memory: torch.Tensor | None  # (B, M, width) for xattn
    images: torch.Tensor | None = None  # (B, cameras · summary width): the vision encoder's per-camera summaries
    environment: torch.Tensor | None = None  # (B, environment_dim): the state estimated from them (normalized)
    memory_mask: torch.Tensor | None = None  # (B, M) bool: which memory tokens are real (None: all)
    extra: torch.Tensor | None = None  # what a family's training loss needs from the encoder pass (ABC-VLA: FAST)

    def repeat(self, k: int) -> Conditioning:
        """What the head reads for k flow draws per sample: the vector k times over; the memory once per sample,
        which the head's cross-attention shares among that sample's k draws."""
        return Conditioning(self.vector.repeat_interleave(k, 0), self.memory, memory_mask=self.memory_mask)


def compose_prompt(prompt: str, operator: str = "", subtask: str = "") -> str:
    """The prompt, with the operator id and the subtask appended when given. Training passes each one with its
    probability (conditioning dropout: the subtask only where annotated), so the policy runs with or without."""
    parts = [prompt]
    if operator:
        parts.append(f"operator: {operator}")
    if subtask:
        parts.append(f"subtask: {subtask}")
    return "; ".join(parts)


@dataclass
class Draws:
    """A training batch's random choices (rows = samples; k = the config's flow draws per sample)."""

    noise: torch.Tensor  # (B, k, chunk, A) ε
    t: torch.Tensor  # (B, k) flow time of the postfix
    prefix_len: torch.Tensor  # (B, k) d in 0..max_prefix
    jitter: torch.Tensor  # (B, k, chunk, A) prefix_noise · N(0, 1)
    drop_proprio: torch.Tensor  # (B,) bool
    operator: torch.Tensor  # (B,) bool: append the operator id
    subtask: torch.Tensor  # (B,) bool: append the subtask
    true_environment: torch.Tensor  # (B,) bool: condition on the recorded environment state, not the estimate
    environment_jitter: torch.Tensor  # (B, environment_dim): noise added to that recorded state (environment_noise)

    def rows(self, start: int, stop: int) -> Draws:
        return Draws(*(getattr(self, f)[start:stop] for f in self.__dataclass_fields__))


class FlowPolicy(nn.Module):
    """What both policy families share: an observation is encoded once (`encode`, the family's own) into a
    `Conditioning`, and the action head is trained on it by flow matching with training-time RTC and sampled from
    it by Euler steps."""

    config: PolicyConfig
    head: ActionHead

    def encode(self, images: torch.Tensor, state: torch.Tensor, prompts: list[str],
               drop_proprio: torch.Tensor | None = None, true_environment: torch.Tensor | None = None
               ) -> Conditioning:
        raise NotImplementedError

    def condition_batch(self, batch: dict, prompts: list[str], draws: Draws
                        ) -> tuple[Conditioning, torch.Tensor | None]:
        """A training batch's conditioning, and the family's weighted auxiliary loss on it (None: none)."""
        raise NotImplementedError

    def prompt_encoder_trainable(self, trainable: bool) -> None:
        """Train the prompt encoder, or keep it as it starts (where the family has a separate one)."""

    @property
    def vision_frozen(self) -> bool:
        """Whether the vision encoder has stopped training (after a vision stage), so its features of a frame are
        fixed and can be computed once."""
        return False

    def write_files(self, folder: Path, vocabulary_from: Path | None = None) -> None:
        """Files a checkpoint folder needs besides the weights (tokenizers)."""

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        return self.head(x_t, t, cond.vector, cond.memory, cond.memory_mask)

    # -- training -----------------------------------------------------------------------------------------------
    def draw(self, batch_size: int, generator: torch.Generator | None = None) -> Draws:
        """The random choices of one training batch. A function of the generator alone, so DDP ranks can each
        take their rows of one global draw, and a resumed run draws what the uninterrupted one would have."""
        c, b = self.config, batch_size
        k, shape = c.flow_draws, (batch_size, c.flow_draws, c.chunk, c.action_dim)
        # Beta(α, 1) by its inverse CDF: near t = 1 the chunk can only come from the observation, so more draws
        # there teach the conditioning sooner
        t = torch.rand(b, k, generator=generator) ** (1 / c.time_alpha)
        return Draws(noise=torch.randn(shape, generator=generator), t=t,
                     prefix_len=torch.randint(0, c.max_prefix + 1, (b, k), generator=generator),
                     jitter=c.prefix_noise * torch.randn(shape, generator=generator),
                     drop_proprio=torch.rand(b, generator=generator) < c.p_drop_proprio,
                     operator=torch.rand(b, generator=generator) < c.p_operator,
                     subtask=torch.rand(b, generator=generator) < c.p_subtask,
                     true_environment=torch.rand(b, generator=generator) < c.p_true_environment
                     if c.environment_input else torch.zeros(b, dtype=torch.bool),
                     environment_jitter=c.environment_noise * torch.randn(b, c.environment_dim, generator=generator)
                     if c.environment_input and c.environment_noise else torch.zeros(b, c.environment_dim))

    def flow_inputs(self, actions: torch.Tensor, draws: Draws) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                                                          torch.Tensor]:
        """(x_t, per-token t, target u = ε − a, in-prefix mask) for clean chunks `actions` (B, T, A), with B·k rows:
        sample i's k draws are rows i·k .. i·k + k − 1. The first d actions of a draw are given clean (t = 0, plus
        the small jitter), the rest at that draw's t."""
        k, horizon = draws.t.shape[1], actions.shape[1]
        device = actions.device
        actions = actions.repeat_interleave(k, 0)
        noise = draws.noise[:, :, :horizon].flatten(0, 1).to(device)
        jitter = draws.jitter[:, :, :horizon].flatten(0, 1).to(device)
        in_prefix = torch.arange(horizon, device=device)[None] < draws.prefix_len.flatten().to(device)[:, None]
        t_tok = torch.where(in_prefix, 0.0, draws.t.flatten().to(device)[:, None].expand(len(actions), horizon))
        x_t = (1 - t_tok[..., None]) * actions + t_tok[..., None] * noise
        x_t = torch.where(in_prefix[..., None], actions + jitter, x_t)
        return x_t, t_tok, noise - actions, in_prefix

    def forward(self, batch: dict, draws: Draws, vision_only: bool = False) -> torch.Tensor:
        """The training loss (what DistributedDataParallel wraps); `vision_only`: the vision stage's
        (`vision_loss`)."""
        return self.vision_loss(batch) if vision_only else self.loss(batch, draws)

    def vision_loss(self, batch: dict) -> torch.Tensor:
        """The loss of a run's vision stage, which trains the encoder alone before the policy (TrainConfig
        vision_steps); a family without one cannot run that stage."""
        raise ValueError(f"{type(self).__name__} has no vision stage (vision_steps): it needs an ABC-DiT policy "
                         "with aux_state_weight")

    def loss(self, batch: dict, draws: Draws | None = None) -> torch.Tensor:
        """Flow-matching loss with training-time RTC on a batch from `ChunkDataset`: the squared error of the
        predicted velocity on each draw's postfix (inside the episode), averaged per draw, then over draws and
        samples (so equal DDP shards average to the global batch's loss). The observation is encoded once for
        its k draws: the head sees k noisy chunks per encoder pass, where the encoder is most of the cost."""
        actions = batch["actions"]
        draws = draws or self.draw(len(actions))
        prompts = [compose_prompt(p, o if op else "", s if sub else "")
                   for p, o, s, op, sub in zip(batch["prompt"], batch["operator_id"], batch["subtask"],
                                               draws.operator.tolist(), draws.subtask.tolist(), strict=True)]
        cond, aux = self.condition_batch(batch, prompts, draws)
        x_t, t_tok, target, in_prefix = self.flow_inputs(actions, draws)
        k = draws.t.shape[1]
        if k > 1:
            cond = cond.repeat(k)
        error = F.mse_loss(self.velocity(x_t, t_tok, cond), target, reduction="none").mean(-1)
        weight = (~in_prefix & ~batch["action_is_pad"].to(actions.device).repeat_interleave(k, 0)).float()
        loss = ((error * weight).sum(1) / weight.sum(1).clamp(min=1.0)).mean()
        return loss if aux is None else loss + aux

    # -- inference ----------------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, cond: Conditioning, prefix: torch.Tensor | None = None, steps: int = 10,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """A normalized action chunk (B, chunk, action_dim) by `steps` Euler steps from noise; `prefix`
        (B, d, action_dim), the actions already executed, is pinned after every step (inference-time RTC)."""
        c = self.config
        b = cond.vector.shape[0]
        device = cond.vector.device
        x = torch.randn(b, c.chunk, c.action_dim, generator=generator).to(device)
        d = 0 if prefix is None else prefix.shape[1]
        in_prefix = torch.arange(c.chunk, device=device)[None].expand(b, -1) < d
        for i in range(steps):
            t = 1.0 - i / steps
            if d:
                x[:, :d] = prefix
            t_tok = torch.where(in_prefix, torch.zeros(b, c.chunk, device=device),
                                torch.full((b, c.chunk), t, device=device))
            x = x - (1.0 / steps) * self.velocity(x, t_tok, cond)
        if d:
            x[:, :d] = prefix
        return x


class ABCPolicy(FlowPolicy):
    def __init__(self, config: PolicyConfig, vision: nn.Module | None = None, text: nn.Module | None = None):
        super().__init__()
        c = self.config = config
        if c.aux_state_weight and c.environment_dim < 1:
            raise ValueError(f"aux_state_weight {c.aux_state_weight} with environment_dim {c.environment_dim}: "
                             "expected the width of the data's environment state")
        d = c.head.width
        self.vision = vision or vision_encoder(c.vision)
        self.text = text or BuiltinText(out_dim=c.text_dim)
        vw = self.vision.width
        self.text_proj = nn.Linear(c.text_dim, d)
        self.proprio = nn.Sequential(nn.Linear(c.state_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.no_proprio = nn.Parameter(torch.zeros(d))  # stands in for a dropped state
        inputs = 2 * d + (d if c.environment_input else 0)
        if c.conditioning in ("xattn", "both"):
            self.pool = AttentionPool(d, vw, c.head.heads, c.queries_per_image, c.cameras)
        if c.conditioning in ("adaln", "both"):
            self.summary = nn.Linear(self.vision.summary_width, d)
            self.camera = nn.Parameter(torch.randn(c.cameras, d) * 0.02)
            inputs += c.cameras * d
        self.cond = nn.Sequential(nn.Linear(inputs, d), nn.SiLU(), nn.Linear(d, d))
        if c.aux_action_weight:
            self.aux = nn.Sequential(nn.Linear(c.cameras * self.vision.summary_width, d), nn.SiLU(),
                                     nn.Linear(d, c.chunk * c.action_dim))
        if c.aux_state_weight:
            self.aux_state = nn.Sequential(nn.Linear(c.cameras * self.vision.summary_width, d), nn.SiLU(),
                                           nn.Linear(d, c.environment_dim))
        if c.environment_input:
            self.environment = nn.Sequential(nn.Linear(c.environment_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.head = ActionHead(c.head, c.action_dim, c.chunk, cross=c.conditioning in ("xattn", "both"))
        self._prompt_cache: dict[str, torch.Tensor] = {}

    def prompt_embeddings(self, prompts: list[str]) -> torch.Tensor:
        """(B, text_dim): the prompt encoder's output, computed once per distinct prompt while the encoder is
        frozen (no trainable weight), since a training run sees the same few prompts at every step."""
        if any(p.requires_grad for p in self.text.parameters()):
            self._prompt_cache.clear()
            return self.text(prompts)
        with torch.no_grad():  # one prompt at a time: its embedding must not depend on what it was batched with
            for p in dict.fromkeys(prompts):
                if p not in self._prompt_cache:
                    self._prompt_cache[p] = self.text([p])[0]
        return torch.stack([self._prompt_cache[p] for p in prompts])

    def _load_from_state_dict(self, *args, **kwargs):
        self._prompt_cache.clear()  # embeddings of the weights being replaced
        super()._load_from_state_dict(*args, **kwargs)

    # -- conditioning -------------------------------------------------------------------------------------------
    def summaries(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """images (B, cameras, 3, H, W) uint8 or float in [0, 1] -> the vision encoder's per-image summaries
        (B, cameras, summary width) and tokens (B · cameras, T, width)."""
        b, cams = images.shape[:2]
        x = images.flatten(0, 1)
        x = x.float() / 255.0 if not x.is_floating_point() else x
        cls, patches = self.vision(x)
        return cls.reshape(b, cams, -1), patches

    def encode(self, images: torch.Tensor | None, state: torch.Tensor, prompts: list[str],
               drop_proprio: torch.Tensor | None = None, true_environment: torch.Tensor | None = None,
               features: torch.Tensor | None = None) -> Conditioning:
        """images (B, cameras, 3, H, W) uint8 or float in [0, 1]; state (B, state_dim) normalized;
        `true_environment` (B, environment_dim): the state the head is given in place of the estimate, in the rows
        where it is not NaN (in training the recorded one; a runner's estimate held since the episode's start);
        `features` (B, cameras, summary width): the summaries of a frozen encoder, computed beforehand, in place of
        the images (no tokens: adaln or estimate conditioning). With `estimate` conditioning and the state given
        in every row, no images are needed (None)."""
        c = self.config
        if features is not None:
            if c.conditioning in ("xattn", "both"):
                raise ValueError(f"precomputed vision features carry the summaries only: conditioning "
                                 f"{c.conditioning!r} needs the images")
            cls, patches = features, None
        elif images is not None:
            cls, patches = self.summaries(images)
        elif c.conditioning == "estimate" and true_environment is not None and not true_environment.isnan().any():
            cls = patches = None
        else:
            raise ValueError(f"no images: only a policy with estimate conditioning, given the environment state in "
                             f"every row, acts without them (conditioning {c.conditioning!r})")
        flat = None if cls is None else cls.flatten(1)  # (B, cameras · summary width)
        parts = [self.text_proj(self.prompt_embeddings(prompts))]
        proprio = self.proprio(state)
        if drop_proprio is not None:
            proprio = torch.where(drop_proprio[:, None], self.no_proprio.expand_as(proprio), proprio)
        parts.append(proprio)
        estimate = self.aux_state(flat) if c.aux_state_weight and flat is not None else None
        if c.environment_input:
            given = estimate
            if true_environment is not None:
                given = true_environment if estimate is None else torch.where(true_environment.isnan(), estimate,
                                                                               true_environment)
            parts.append(self.environment(given))
        memory = None
        if c.conditioning in ("xattn", "both"):
            memory = self.pool(patches.reshape(*cls.shape[:2], *patches.shape[1:]))
        if c.conditioning in ("adaln", "both"):
            summaries = self.summary(cls) + self.camera
            parts = [summaries.flatten(1), *parts]
        return Conditioning(self.cond(torch.cat(parts, dim=-1)), memory, flat, estimate)

    def condition_batch(self, batch: dict, prompts: list[str], draws: Draws
                        ) -> tuple[Conditioning, torch.Tensor | None]:
        cond = self.encode(batch.get("images"), batch["state"], prompts,
                           draws.drop_proprio.to(batch["actions"].device), self.teacher_environment(batch, draws),
                           batch.get("vision_features"))
        return cond, self.aux_terms(cond, batch) if self.training else None

    def vision_loss(self, batch: dict) -> torch.Tensor:
        """The vision stage's loss: the environment-state error of the readout on the camera summaries alone
        (`aux_state_loss`), which trains only the encoder and that readout."""
        if not self.config.aux_state_weight or "environment_state" not in batch:
            raise ValueError("the vision stage (vision_steps) regresses the recorded environment state: it needs "
                             "aux_state_weight > 0 and data that records one")
        cls, _ = self.summaries(batch["images"])
        return self.aux_state_loss(self.aux_state(cls.flatten(1)), batch)

    def freeze_vision(self) -> None:
        """Keep the vision encoder and its environment-state readout as they are from now on (after a vision
        stage): their features can then be computed once per frame."""
        self.vision.requires_grad_(False)
        if self.config.aux_state_weight:
            self.aux_state.requires_grad_(False)

    @property
    def vision_frozen(self) -> bool:
        return not any(p.requires_grad for p in self.vision.parameters())

    def prompt_encoder_trainable(self, trainable: bool) -> None:
        self.text.requires_grad_(trainable)

    def write_files(self, folder: Path, vocabulary_from: Path | None = None) -> None:
        """A CLIP text encoder's vocabulary, from its weights folder, or from `vocabulary_from` (the parent
        checkpoint, for a run continued where that folder is gone)."""
        if self.config.text_weights:
            for name in ("vocab.json", "merges.txt"):
                source = Path(self.config.text_weights) / name
                shutil.copyfile(source if source.is_file() else Path(vocabulary_from) / name, folder / name)

    def teacher_environment(self, batch: dict, draws: Draws) -> torch.Tensor | None:
        """(B, environment_dim): the recorded environment state, plus its draw's environment_noise, where the head
        is to be given it in place of the estimate (its draw says so and the sample has one), NaN elsewhere; None
        without environment_input."""
        if not self.config.environment_input or "environment_state" not in batch:
            return None
        target = batch["environment_state"] + draws.environment_jitter.to(batch["environment_state"].device)
        use = draws.true_environment.to(target.device) & batch["has_environment_state"].to(target.device)
        return torch.where(use[:, None], target, torch.full_like(target, float("nan")))

    def aux_terms(self, cond: Conditioning, batch: dict) -> torch.Tensor | None:
        """The weighted auxiliary losses of a training batch (None: none configured)."""
        c, terms = self.config, []
        if c.aux_action_weight:
            terms.append(c.aux_action_weight * self.aux_loss(cond, batch).mean())
        if cond.environment is not None and "environment_state" in batch and not self.vision_frozen:
            terms.append(c.aux_state_weight * self.aux_state_loss(cond.environment, batch))
        return sum(terms) if terms else None

    def aux_state_loss(self, estimate: torch.Tensor, batch: dict) -> torch.Tensor:
        """Squared error of the environment state `estimate` (B, environment_dim), regressed from the camera
        summaries, over the samples that have one (normalized units)."""
        target = batch["environment_state"].to(estimate.device)
        has = batch["has_environment_state"].to(estimate.device).float()
        error = F.mse_loss(estimate, target, reduction="none").mean(-1)
        return (error * has).sum() / has.sum().clamp(min=1.0)

    def aux_loss(self, cond: Conditioning, batch: dict) -> torch.Tensor:
        """(B,) squared error of the chunk regressed from the camera summaries alone, over the steps inside the
        episode (normalized units)."""
        actions = batch["actions"]
        predicted = self.aux(cond.images).view(len(actions), self.config.chunk, -1)[:, : actions.shape[1]]
        inside = (~batch["action_is_pad"].to(actions.device)).float()
        error = F.mse_loss(predicted, actions, reduction="none").mean(-1)
        return (error * inside).sum(1) / inside.sum(1).clamp(min=1.0)


def build_policy(config: PolicyConfig, tokenizer_dir: str | None = None) -> FlowPolicy:
    """A policy for `config`. Fresh (no `tokenizer_dir`): the vision and text encoders start from their weight
    files when named, and the returned policy's config records the architecture read from them. From a
    checkpoint (`tokenizer_dir`, its folder, holds its tokenizers): the same architecture, weights loaded by the
    caller. An ABC-VLA config builds that family (abc_core.models.vla.build_vla)."""
    if config.family == "vla":
        from abc_core.models.vla import build_vla

        return build_vla(config, tokenizer_dir)
    from abc_core.models.text import ClipText, ClipTokenizer, load_clip_text
    from abc_core.models.weights import load_vision

    vision = text = None
    if tokenizer_dir is None:
        if config.vision_weights:
            vision = load_vision(config.vision_weights, config.vision.image_size)
            config = replace(config, vision=vision.config)
        if config.text_weights:
            text = load_clip_text(config.text_weights)
            config = replace(config, text_dim=text.out_dim, text_dims=(
                text.embed.num_embeddings, text.embed.embedding_dim, len(text.blocks), text.position.shape[1]))
    elif config.text_dims:
        from pathlib import Path

        vocab, width, depth, context = config.text_dims
        text = ClipText(ClipTokenizer.from_folder(Path(tokenizer_dir), context), vocab, width, depth,
                        config.text_dim, context)
    return ABCPolicy(config, vision, text)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def head_parameters(policy: ABCPolicy) -> int:
    """Everything but the vision backbone and the prompt encoder: the action head and its conditioning."""
    return count_parameters(policy) - count_parameters(policy.vision) - count_parameters(policy.text)
