"""A convolutional vision encoder that trains from scratch on a CPU: a ResNet-18-style stack with GroupNorm
(batch statistics are unreliable at small batches and across three cameras) and a per-camera readout, as
Diffusion Policy trains its image encoders. Convolutions bring the locality prior a small ViT lacks; the
spatial-softmax readout turns the last feature map into keypoints: where each learned feature is, and what is
there. Same interface as the ViT: images -> (summary (N, width), tokens (N, T, width)), both normalized."""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from abc_core.models.layers import PixelInput

READOUTS = ("spatial_softmax", "attention")
#: what the per-image summary is: "mean", the tokens' mean; "keypoints" (spatial softmax only), every keypoint's
#: (x, y) side by side, as robomimic and Diffusion Policy flatten theirs; "moments" (spatial softmax only), each
#: keypoint's (x, y) and the shape of its attention over the map: an elongated object's orientation (a lying
#: bottle's yaw), which a keypoint's mean position cannot say
SUMMARIES = ("mean", "keypoints", "moments")
MOMENTS = 5  #: per keypoint with summary "moments": x, y, and the attention's spread (see SpatialSoftmax)


@dataclass(frozen=True)
class ResNetConfig:
    kind: str = "resnet"
    image_size: int = 96
    stem_stride: int = 2  #: the stem's 3×3 convolution stride (ResNet-18's 7×7 conv and max-pool: 4)
    widths: tuple[int, ...] = (16, 32, 64, 128)  #: channels per stage; each stage after the first halves the map
    blocks: tuple[int, ...] = (1, 1, 1, 1)  #: basic blocks per stage (ResNet-18: 2, 2, 2, 2)
    groups: int = 8  #: GroupNorm groups
    readout: str = "spatial_softmax"  #: "spatial_softmax": keypoint tokens; "attention": one token per map cell
    keypoints: int = 32  #: spatial-softmax keypoints per image
    summary: str = "mean"  #: one of SUMMARIES
    width: int = 128  #: token width handed to the policy
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def __post_init__(self):
        if self.kind != "resnet":
            raise ValueError(f"ResNetConfig kind {self.kind!r}: expected 'resnet'")
        if self.readout not in READOUTS:
            raise ValueError(f"readout {self.readout!r}: expected one of {', '.join(READOUTS)}")
        if self.summary not in SUMMARIES or (self.summary != "mean" and self.readout != "spatial_softmax"):
            raise ValueError(f"summary {self.summary!r} with readout {self.readout!r}: expected 'mean', or "
                             f"'keypoints' or 'moments' with the spatial_softmax readout")
        if len(self.widths) != len(self.blocks) or not self.widths:
            raise ValueError(f"widths {self.widths} and blocks {self.blocks}: expected one of each per stage")
        if any(w % self.groups for w in self.widths):
            raise ValueError(f"widths {self.widths}: each must divide into {self.groups} GroupNorm groups")
        object.__setattr__(self, "widths", tuple(self.widths))  # JSON hands them over as lists
        object.__setattr__(self, "blocks", tuple(self.blocks))

    @property
    def map_size(self) -> int:
        """The side of the last feature map."""
        return self.image_size // self.stem_stride // 2 ** (len(self.widths) - 1)


RESNET_PRESETS = {
    #: two stages (a 24 × 24 map at 96 px) and the moments summary: where the bottle is and which way it lies, at
    #: 0.2 CPU-s a vision-stage step (README: learning)
    "tiny": ResNetConfig(widths=(16, 32), blocks=(1, 1), summary="moments"),
    "18": ResNetConfig(image_size=224, stem_stride=4, widths=(64, 128, 256, 512), blocks=(2, 2, 2, 2), width=512),
}


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, groups: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = nn.GroupNorm(groups, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = nn.GroupNorm(groups, cout)
        nn.init.zeros_(self.norm2.weight)  # each block starts as the identity
        self.skip = nn.Identity() if stride == 1 and cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), nn.GroupNorm(groups, cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.skip(x))


class SpatialSoftmax(nn.Module):
    """K learned keypoints per image: a 1×1 conv scores each cell, a softmax (learned temperature) over the map
    gives each keypoint's expected (x, y) in [-1, 1] and the features pooled there; a token is both, projected.
    With `moments`, a keypoint also says how its attention spreads: with s = var x + var y (in map cells²), the
    bounded ((var x − var y) / s, 2 cov xy / s) and log s. An attention spread along an object gives its axis as
    (cos 2ψ, sin 2ψ) scaled by its elongation. Returns (tokens (N, K, width), the keypoints' (x, y) and, with
    `moments`, the three spread terms (N, K, 2 or MOMENTS))."""

    def __init__(self, channels: int, keypoints: int, width: int, moments: bool = False):
        super().__init__()
        self.moments = moments
        self.score = nn.Conv2d(channels, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.proj = nn.Linear(channels + (MOMENTS if moments else 2), width)
        self.keypoint = nn.Parameter(torch.randn(keypoints, width) * 0.02)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n, c, h, w = features.shape
        attn = (self.score(features).flatten(2) / self.log_temperature.exp()).softmax(-1)  # (N, K, HW)
        ys = torch.linspace(-1, 1, h, device=features.device, dtype=features.dtype)
        xs = torch.linspace(-1, 1, w, device=features.device, dtype=features.dtype)
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1).reshape(h * w, 2)
        where = attn @ grid  # (N, K, 2)
        if self.moments:
            cell = (torch.tensor([w, h], device=grid.device, dtype=grid.dtype) - 1) / 2  # [-1, 1] -> map cells
            gx, gy = (grid * cell).unbind(-1)
            second = attn @ torch.stack([gx * gx, gy * gy, gx * gy], -1)  # (N, K, 3): E[x²], E[y²], E[xy]
            mx, my = (where * cell).unbind(-1)
            vxx, vyy, vxy = second[..., 0] - mx * mx, second[..., 1] - my * my, second[..., 2] - mx * my
            spread = (vxx + vyy).clamp_min(0) + 0.1  # a keypoint on one cell has no axis: 0.1 keeps it finite
            where = torch.cat([where, torch.stack([(vxx - vyy) / spread, 2 * vxy / spread, spread.log()], -1)], -1)
        what = attn @ features.flatten(2).transpose(1, 2)  # (N, K, C)
        return self.proj(torch.cat([where, what], -1)) + self.keypoint, where


class MapTokens(nn.Module):
    """One token per cell of the last feature map, with a learned position, for the policy's attention pool."""

    def __init__(self, channels: int, cells: int, width: int):
        super().__init__()
        self.proj = nn.Linear(channels, width)
        self.position = nn.Parameter(torch.randn(1, cells, width) * 0.02)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, None]:
        return self.proj(features.flatten(2).transpose(1, 2)) + self.position, None  # no keypoints


class ResNet(nn.Module):
    """Images (N, 3, S, S) in [0, 1] -> (summary (N, summary_width), tokens (N, T, width)). The summary is the
    normalized tokens' mean, or the keypoints' (x, y) in [-1, 1], with their spreads for "moments" (the config's
    `summary`): a mean of keypoint tokens is a linear function of the keypoints' mean position, so it cannot say
    where any one keypoint is."""

    def __init__(self, config: ResNetConfig):
        super().__init__()
        c = self.config = config
        self.stem = nn.Sequential(nn.Conv2d(3, c.widths[0], 3, c.stem_stride, 1, bias=False),
                                  nn.GroupNorm(c.groups, c.widths[0]), nn.ReLU())
        stages, cin = [], c.widths[0]
        for i, (cout, n) in enumerate(zip(c.widths, c.blocks, strict=True)):
            stages += [BasicBlock(cin if j == 0 else cout, cout, 2 if i and j == 0 else 1, c.groups)
                       for j in range(n)]
            cin = cout
        self.stages = nn.Sequential(*stages)
        self.readout = (SpatialSoftmax(cin, c.keypoints, c.width, c.summary == "moments")
                        if c.readout == "spatial_softmax"
                        else MapTokens(cin, c.map_size ** 2, c.width))
        self.norm = nn.LayerNorm(c.width)
        self.pixels = PixelInput(c.image_size, c.mean, c.std)
        #: a dtype to autocast the convolutions to (a setting of the run, not of the model: see
        #: `abc_core.train.loop.bf16_convolutions`); the readout always runs in fp32
        self.trunk_dtype: torch.dtype | None = None

    @property
    def width(self) -> int:
        return self.config.width

    @property
    def summary_width(self) -> int:
        per_keypoint = {"keypoints": 2, "moments": MOMENTS}.get(self.config.summary)
        return per_keypoint * self.config.keypoints if per_keypoint else self.config.width

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.pixels(images)
        with torch.autocast(x.device.type, dtype=self.trunk_dtype) if self.trunk_dtype else nullcontext():
            features = self.stages(self.stem(x))
        tokens, where = self.readout(features.float())
        tokens = self.norm(tokens)
        return (tokens.mean(1) if self.config.summary == "mean" else where.flatten(1)), tokens
