"""The vision encoder shared by the three cameras: a ViT from a `tiny` preset (trainable on two CPU cores) up to
ViT-B/16, returning the normalized class token and patch tokens of each image. Two families match published
weights (`abc_core.models.weights` loads them from a local file): DINOv3 (4 storage tokens, RoPE on the patch
tokens, LayerScale, the key bias masked out) and CLIP (learned positions, a LayerNorm before the blocks,
quick-GELU)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from abc_core.models.layers import Attention, Mlp, PixelInput


@dataclass(frozen=True)
class ViTConfig:
    kind: str = "vit"
    image_size: int = 224
    patch: int = 16
    width: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    registers: int = 0  #: extra learned tokens after the class token (DINOv3's "storage" tokens)
    layerscale: float | None = None  #: initial LayerScale value; None: no LayerScale
    activation: str = "gelu"
    eps: float = 1e-6
    pre_norm: bool = False  #: a LayerNorm on the embedded tokens before the blocks (CLIP's pre_layrnorm)
    position: str = "learned"  #: "learned" (absolute, added to all tokens) or "rope" (DINOv3's 2-D RoPE)
    rope_base: float = 100.0
    patch_bias: bool = True  #: CLIP's patch embedding has no bias
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)  #: pixel standardization the weights expect
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    @property
    def tokens(self) -> int:
        return (self.image_size // self.patch) ** 2


CLIP_MEAN, CLIP_STD = (0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)
VIT_PRESETS = {
    "tiny": ViTConfig(image_size=96, patch=16, width=192, depth=4, heads=3),
    "S": ViTConfig(width=384, depth=12, heads=6),
    "B": ViTConfig(width=768, depth=12, heads=12),
    "dinov3-B": ViTConfig(width=768, depth=12, heads=12, registers=4, layerscale=1e-5, eps=1e-5, position="rope"),
    "clip-B": ViTConfig(width=768, depth=12, heads=12, eps=1e-5, pre_norm=True, activation="quick_gelu",
                        patch_bias=False, mean=CLIP_MEAN, std=CLIP_STD),
}


class Rope2D(nn.Module):
    """DINOv3's rotary position embedding: patch (row, column) centres normalized to [-1, 1] separately per axis,
    angles 2π·coordinate/period with periods base^(i/(head_dim/4)); the first half of each head's channels pairs
    with the second half (rotate-half), a quarter of the frequencies per axis. Only the patch tokens turn."""

    def __init__(self, head_dim: int, base: float, prefix: int):
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"RoPE needs a head width divisible by 4, not {head_dim}")
        self.prefix = prefix
        quarter = head_dim // 4
        self.register_buffer("periods", base ** (2 * torch.arange(quarter, dtype=torch.float32) / (head_dim // 2)))

    def angles(self, rows: int, cols: int) -> tuple[torch.Tensor, torch.Tensor]:
        device = self.periods.device
        ys = (torch.arange(rows, device=device, dtype=torch.float32) + 0.5) / rows
        xs = (torch.arange(cols, device=device, dtype=torch.float32) + 0.5) / cols
        coords = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).flatten(0, 1) * 2 - 1  # (P, 2)
        angles = 2 * torch.pi * coords[:, :, None] / self.periods  # (P, 2, quarter)
        angles = angles.flatten(1).tile(2)  # (P, head_dim)
        return torch.sin(angles), torch.cos(angles)

    def rotate(self, x: torch.Tensor, sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
        head, patches = x[..., : self.prefix, :], x[..., self.prefix:, :].float()
        half = patches.shape[-1] // 2
        turned = torch.cat([-patches[..., half:], patches[..., :half]], dim=-1)
        return torch.cat([head, (patches * cos + turned * sin).to(x.dtype)], dim=-2)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, c: ViTConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(c.width, eps=c.eps)
        self.attn = Attention(c.width, c.heads)
        self.ls1 = LayerScale(c.width, c.layerscale) if c.layerscale is not None else nn.Identity()
        self.norm2 = nn.LayerNorm(c.width, eps=c.eps)
        self.mlp = Mlp(c.width, int(c.width * c.mlp_ratio), c.activation)
        self.ls2 = LayerScale(c.width, c.layerscale) if c.layerscale is not None else nn.Identity()

    def forward(self, x: torch.Tensor, rope=None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope=rope))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, c: ViTConfig):
        super().__init__()
        self.proj = nn.Conv2d(3, c.width, kernel_size=c.patch, stride=c.patch, bias=c.patch_bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class ViT(nn.Module):
    """Images (N, 3, S, S) in [0, 1] -> (class token (N, width), patch tokens (N, P, width)), both normalized.
    Images are standardized with the statistics the weights were trained with."""

    def __init__(self, config: ViTConfig):
        super().__init__()
        c = self.config = config
        self.patch_embed = PatchEmbed(c)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c.width))
        self.storage_tokens = nn.Parameter(torch.zeros(1, c.registers, c.width)) if c.registers else None
        if c.position == "rope":
            self.pos_embed, self.rope = None, Rope2D(c.width // c.heads, c.rope_base, 1 + c.registers)
        else:
            self.pos_embed, self.rope = nn.Parameter(torch.randn(1, 1 + c.tokens, c.width) * 0.02), None
        self.pre_norm = nn.LayerNorm(c.width, eps=c.eps) if c.pre_norm else nn.Identity()
        self.blocks = nn.ModuleList(Block(c) for _ in range(c.depth))
        self.norm = nn.LayerNorm(c.width, eps=c.eps)
        self.pixels = PixelInput(c.image_size, c.mean, c.std)

    @property
    def width(self) -> int:
        return self.config.width

    @property
    def summary_width(self) -> int:
        return self.config.width

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.config
        x = self.patch_embed(self.pixels(images))
        x = torch.cat([self.cls_token.expand(len(x), -1, -1), x], dim=1)
        if self.pos_embed is not None:
            x = x + self.pos_embed
        if self.storage_tokens is not None:
            x = torch.cat([x[:, :1], self.storage_tokens.expand(len(x), -1, -1), x[:, 1:]], dim=1)
        rope = None
        if self.rope is not None:
            side = c.image_size // c.patch
            sin, cos = self.rope.angles(side, side)
            rope = lambda t: self.rope.rotate(t, sin, cos)  # noqa: E731
        x = self.pre_norm(x)
        for block in self.blocks:
            x = block(x, rope)
        x = self.norm(x)
        return x[:, 0], x[:, 1 + c.registers:]
