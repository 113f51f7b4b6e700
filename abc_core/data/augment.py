"""The ABC training augmentations: a small rotation and crop of the top view, and brightness, contrast and
saturation jitter on every view. Each sample draws from its own seeded generator, so a sample is the same in
any worker and on any rank."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    max_rotation_deg: float = 5.0  #: top view only
    min_crop: float = 0.9  #: top view only: the crop keeps at least this fraction of each side
    brightness: float = 0.2  #: factor drawn from [1 - b, 1 + b]
    contrast: float = 0.2
    saturation: float = 0.2


def rotate_and_crop(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    h, w = image.shape[:2]
    angle = rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg)
    scale = rng.uniform(cfg.min_crop, 1.0)
    ch, cw = int(h * scale), int(w * scale)
    y0, x0 = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    m = cv2.getRotationMatrix2D((w / 2, h / 2), angle, 1.0)
    rotated = cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return cv2.resize(rotated[y0: y0 + ch, x0: x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)


def jitter_colour(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    x = image.astype(np.float32)
    x *= rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    mean = x.mean()
    x = (x - mean) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast) + mean
    grey = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = (x - grey[..., None]) * rng.uniform(1 - cfg.saturation, 1 + cfg.saturation) + grey[..., None]
    return np.clip(x, 0, 255).astype(np.uint8)


def augment_views(views: dict[str, np.ndarray], rng: np.random.Generator, cfg: AugmentConfig) -> dict[str, np.ndarray]:
    out = {}
    for role, image in views.items():
        if role == "top" and (cfg.max_rotation_deg or cfg.min_crop < 1):
            image = rotate_and_crop(image, rng, cfg)
        out[role] = jitter_colour(image, rng, cfg)
    return out
