"""Pretrained weights from a local file (nothing is downloaded): DINOv3 (the official checkpoint layout or Hugging
Face's `DINOv3ViTModel`) and CLIP (Hugging Face's `CLIPModel` / `CLIPVisionModel` / `CLIPTextModel`) map onto
our modules. `.safetensors`, `.pt`, `.pth` and `.bin` files are read; a missing or unexpected tensor is an error
that names the file and the keys."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import torch

from abc_core.models.vit import VIT_PRESETS, ViT, ViTConfig


class WeightsError(ValueError):
    pass


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: no such weights file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    else:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - torch raises many kinds for a bad file
            raise WeightsError(f"{path}: cannot read weights ({e})") from e
    for wrapper in ("model", "state_dict", "teacher"):
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
            state = state[wrapper]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"{path}: expected a state dict of tensors")
    return state


def _strip(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def _depth(state: dict[str, torch.Tensor], pattern: str) -> int:
    found = {int(m.group(1)) for k in state if (m := re.match(pattern, k))}
    return max(found) + 1 if found else 0


def vision_family(state: dict[str, torch.Tensor]) -> str:
    keys = set(state)
    if "storage_tokens" in keys or "rope_embed.periods" in keys:
        return "dinov3"
    if any(k.endswith("embeddings.register_tokens") for k in keys):
        return "dinov3-hf"
    if any(k.startswith("vision_model.") for k in keys):
        return "clip-hf"
    raise WeightsError(f"unrecognised vision weights (keys such as {sorted(keys)[:5]}); expected DINOv3 or CLIP")


def _dinov3(state: dict[str, torch.Tensor], image_size: int) -> tuple[ViTConfig, dict[str, torch.Tensor]]:
    width, _, patch, _ = state["patch_embed.proj.weight"].shape
    config = replace(VIT_PRESETS["dinov3-B"], image_size=image_size, patch=patch, width=width, heads=width // 64,
                     depth=_depth(state, r"blocks\.(\d+)\."), registers=state["storage_tokens"].shape[1])
    ours = {}
    for key, value in state.items():
        if key == "mask_token" or key.endswith("bias_mask"):
            continue
        if key.endswith("attn.qkv.bias") and key.replace("bias", "bias_mask") in state:
            value = value * state[key.replace("bias", "bias_mask")]  # DINOv3 trains without a key bias
        ours["rope.periods" if key == "rope_embed.periods" else key] = value
    return config, ours


def _dinov3_hf(state: dict[str, torch.Tensor], image_size: int) -> tuple[ViTConfig, dict[str, torch.Tensor]]:
    prefix = next(k for k in state if k.endswith("embeddings.register_tokens")).removesuffix(
        "embeddings.register_tokens")
    s = _strip(state, prefix)
    width, _, patch, _ = s["embeddings.patch_embeddings.weight"].shape
    depth = _depth(s, r"layer\.(\d+)\.")
    config = replace(VIT_PRESETS["dinov3-B"], image_size=image_size, patch=patch, width=width, heads=width // 64,
                     depth=depth, registers=s["embeddings.register_tokens"].shape[1])
    ours = {"cls_token": s["embeddings.cls_token"], "storage_tokens": s["embeddings.register_tokens"],
            "patch_embed.proj.weight": s["embeddings.patch_embeddings.weight"],
            "patch_embed.proj.bias": s["embeddings.patch_embeddings.bias"],
            "norm.weight": s["norm.weight"], "norm.bias": s["norm.bias"]}
    for n in range(depth):
        a, b = f"layer.{n}.", f"blocks.{n}."
        ours[b + "attn.qkv.weight"] = torch.cat([s[a + f"attention.{p}_proj.weight"] for p in "qkv"])
        ours[b + "attn.qkv.bias"] = torch.cat([s[a + "attention.q_proj.bias"],
                                               torch.zeros(width), s[a + "attention.v_proj.bias"]])
        pairs = {"attention.o_proj": "attn.proj", "mlp.up_proj": "mlp.fc1", "mlp.down_proj": "mlp.fc2",
                 "norm1": "norm1", "norm2": "norm2"}
        for theirs, mine in pairs.items():
            ours[b + mine + ".weight"], ours[b + mine + ".bias"] = s[a + theirs + ".weight"], s[a + theirs + ".bias"]
        ours[b + "ls1.gamma"], ours[b + "ls2.gamma"] = s[a + "layer_scale1.lambda1"], s[a + "layer_scale2.lambda1"]
    return config, ours


def _clip_layers(s: dict[str, torch.Tensor], depth: int, src: str, dst: str) -> dict[str, torch.Tensor]:
    ours = {}
    for n in range(depth):
        a, b = f"{src}{n}.", f"{dst}{n}."
        for part in ("weight", "bias"):
            ours[b + f"attn.qkv.{part}"] = torch.cat([s[a + f"self_attn.{p}_proj.{part}"] for p in "qkv"])
            for theirs, mine in (("self_attn.out_proj", "attn.proj"), ("mlp.fc1", "mlp.fc1"), ("mlp.fc2", "mlp.fc2"),
                                 ("layer_norm1", "norm1"), ("layer_norm2", "norm2")):
                ours[b + f"{mine}.{part}"] = s[a + f"{theirs}.{part}"]
    return ours


def _clip(state: dict[str, torch.Tensor], image_size: int) -> tuple[ViTConfig, dict[str, torch.Tensor]]:
    s = _strip(state, "vision_model.")
    width, _, patch, _ = s["embeddings.patch_embedding.weight"].shape
    positions = s["embeddings.position_embedding.weight"]
    side = round((positions.shape[0] - 1) ** 0.5)
    depth = _depth(s, r"encoder\.layers\.(\d+)\.")
    config = replace(VIT_PRESETS["clip-B"], image_size=side * patch, patch=patch, width=width, heads=width // 64,
                     depth=depth)
    ours = {"cls_token": s["embeddings.class_embedding"].view(1, 1, width),
            "patch_embed.proj.weight": s["embeddings.patch_embedding.weight"], "pos_embed": positions[None],
            "pre_norm.weight": s["pre_layrnorm.weight"], "pre_norm.bias": s["pre_layrnorm.bias"],
            "norm.weight": s["post_layernorm.weight"], "norm.bias": s["post_layernorm.bias"]}
    ours.update(_clip_layers(s, depth, "encoder.layers.", "blocks."))
    return config, ours


def load_vision(path: str | Path, image_size: int = 224) -> ViT:
    """A ViT holding the DINOv3 or CLIP weights in `path` (the architecture is read from the tensors' shapes;
    CLIP's image size is the one its position embedding was trained at)."""
    state = read_state_dict(path)
    family = vision_family(state)
    config, ours = {"dinov3": _dinov3, "dinov3-hf": _dinov3_hf, "clip-hf": _clip}[family](state, image_size)
    vit = ViT(config)
    if vit.rope is not None:
        ours.setdefault("rope.periods", vit.rope.periods)  # Hugging Face recomputes them from rope_theta
    load_into(vit, ours, path)
    return vit


def load_into(module: torch.nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> None:
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        raise WeightsError(f"{path}: weights do not fit {type(module).__name__}: missing {missing[:5]}, "
                           f"unexpected {unexpected[:5]}, wrong shape {wrong[:5]}")
    module.load_state_dict(state)
