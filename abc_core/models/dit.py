"""The ABC-DiT action head: a diffusion transformer over the 30-step action chunk, conditioned per token by
AdaLN (conditioning vector + that token's flow timestep, so an RTC prefix can sit at t = 0) and, in the `xattn`
variant, cross-attending after every self-attention to the pooled visual tokens."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from abc_core.models.layers import Attention, CrossAttention, Mlp, TimestepEmbedding, modulate


@dataclass(frozen=True)
class HeadConfig:
    width: int
    depth: int
    heads: int
    mlp_ratio: float = 4.0


class DiTBlock(nn.Module):
    """AdaLN-zero block: each sublayer gets a shift, a scale and a gate from the token's conditioning."""

    def __init__(self, config: HeadConfig, cross: bool):
        super().__init__()
        d = config.width
        self.cross = cross
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(d, config.heads)
        if cross:
            self.norm_cross = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
            self.cross_attn = CrossAttention(d, config.heads)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(d, int(d * config.mlp_ratio), activation="gelu_tanh")
        self.ada = nn.Linear(d, (9 if cross else 6) * d)
        nn.init.zeros_(self.ada.weight)  # every block starts as the identity
        nn.init.zeros_(self.ada.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, memory: torch.Tensor | None,
                memory_mask: torch.Tensor | None = None) -> torch.Tensor:
        m = self.ada(F.silu(c)).chunk(9 if self.cross else 6, dim=-1)
        x = x + m[2] * self.attn(modulate(self.norm1(x), m[0], m[1]))
        if self.cross:
            x = x + m[5] * self.cross_attn(modulate(self.norm_cross(x), m[3], m[4]), memory, memory_mask)
        return x + m[-1] * self.mlp(modulate(self.norm2(x), m[-3], m[-2]))


class ActionHead(nn.Module):
    """Predicts the flow velocity u = ε − a for a noisy chunk x_t (B, T, action_dim) at per-token times t (B, T),
    given the conditioning vector (B, width) and, for `xattn`, the visual memory (B, M, width) with its mask of real
    tokens (B, M) where some are padding."""

    def __init__(self, config: HeadConfig, action_dim: int, chunk: int, cross: bool):
        super().__init__()
        d = config.width
        self.config, self.cross = config, cross
        self.action_in = nn.Linear(action_dim, d)
        self.position = nn.Parameter(torch.randn(1, chunk, d) * 0.02)
        self.time = TimestepEmbedding(d)
        self.blocks = nn.ModuleList(DiTBlock(config, cross) for _ in range(config.depth))
        self.norm_out = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.ada_out = nn.Linear(d, 2 * d)
        self.action_out = nn.Linear(d, action_dim)
        for layer in (self.ada_out, self.action_out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def conditioning(self, cond: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, T, width): each token's AdaLN conditioning, from the vector and the token's flow time."""
        return cond[:, None, :] + self.time(t)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor,
                memory: torch.Tensor | None = None, memory_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = self.action_in(x_t) + self.position[:, : x_t.shape[1]]
        c = self.conditioning(cond, t)
        for block in self.blocks:
            x = block(x, c, memory, memory_mask)
        shift, scale = self.ada_out(F.silu(c)).chunk(2, dim=-1)
        return self.action_out(modulate(self.norm_out(x), shift, scale))
