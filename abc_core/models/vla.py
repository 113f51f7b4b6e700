"""ABC-VLA: a Gemma 3 vision-language model (SigLIP + the Gemma decoder, transformers' classes) finetuned as the
policy's backbone, with the small DiT action head of ABC-DiT behind a connector, trained by the same flow matching
and training-time RTC.

The VLM reads, in order: the three cameras through SigLIP (its projector's tokens per image), the normalized
proprio through a two-layer MLP as one token, the prompt's tokens, and a learned `<action_start>` token. Its
final-layer states of that context reach the head through one of three connectors:

- `adaln` (the paper's default): 8 learned queries attention-pool the context (QK-norm), flattened and joined
  with a linear projection of the proprio and the flow-timestep embedding; a small MLP makes that the head's AdaLN
  conditioning, one per action token (so an RTC prefix at t = 0 is conditioned as such);
- `xattn`: the context, projected to the head's width, is the memory every DiT block cross-attends to; the AdaLN
  conditioning is the proprio's projection plus the timestep embedding;
- `xattn-fast`: as `xattn` over *detached* context states (knowledge insulation), while the VLM also learns to
  continue the sequence with the chunk's FAST tokens by next-token cross-entropy (their own embedding table and
  output layer: Gemma's 262k-word head is not needed for a vocabulary of about a thousand).

Training encodes an observation once and gives the head its k flow draws (`flow_draws`, default 8), so the VLM's
cost does not grow with k. At inference the VLM runs once per chunk; only the head runs the Euler steps.

`vla-tiny` is built from configuration classes (random weights, a byte tokenizer made in code); `vla-4b` is the
paper's shape. A local Hugging Face folder (`config.json`, safetensors, tokenizer files) replaces the preset's
VLM: nothing is fetched from a hub."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from abc_core.models.dit import ActionHead, HeadConfig
from abc_core.models.fast import FILE as FAST_FILE
from abc_core.models.fast import FastTokenizer
from abc_core.models.layers import PixelInput
from abc_core.models.policy import Conditioning, FlowPolicy, PolicyConfig, count_parameters

TOKENIZER_DIR = "vlm_tokenizer"  #: where a checkpoint keeps the VLM folder's tokenizer
SIGLIP_MEAN = SIGLIP_STD = (0.5, 0.5, 0.5)


class VLMWeightsError(ValueError):
    pass


@dataclass(frozen=True)
class VLAConfig:
    vlm: dict  #: the Gemma3Config, as its to_dict()
    vlm_weights: str | None = None  #: the local Hugging Face folder the VLM starts from; None: random weights
    tokenizer: str = "bytes"  #: "bytes", the byte tokenizer made in code; "folder", the weights folder's
    image_size: int = 224  #: what each camera is resized to for SigLIP
    proprio_hidden: int = 256
    queries: int = 8  #: the adaln connector's learned queries
    fast_vocab: int = 1024  #: FAST's BPE vocabulary (the output layer has one more: end of sequence)
    fast_scale: float = 10.0
    fast_weight: float = 1.0  #: xattn-fast: the cross-entropy's weight beside the flow loss


def gemma3_config(vlm: dict):
    """transformers' Gemma3Config from its dict, set to run with torch's SDPA attention."""
    from transformers import Gemma3Config

    config = Gemma3Config.from_dict(vlm)
    config._attn_implementation = "sdpa"
    config.text_config._attn_implementation = config.vision_config._attn_implementation = "sdpa"
    return config


def tiny_vlm() -> dict:
    """A Gemma 3 a few layers deep and narrow, for tests and CPU runs: SigLIP on 8-pixel patches pooled to 16
    tokens per image, a 2-layer decoder 128 wide over the byte tokenizer's 259 ids."""
    from transformers import Gemma3Config, Gemma3TextConfig, SiglipVisionConfig

    text = Gemma3TextConfig(vocab_size=BYTE_VOCAB, hidden_size=128, intermediate_size=256, num_hidden_layers=2,
                            num_attention_heads=4, num_key_value_heads=2, head_dim=32, query_pre_attn_scalar=32,
                            sliding_window=128, layer_types=["sliding_attention", "full_attention"],
                            max_position_embeddings=1024, pad_token_id=0, bos_token_id=1, eos_token_id=2)
    vision = SiglipVisionConfig(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=2,
                                image_size=64, patch_size=8, vision_use_head=False)
    return Gemma3Config(text_config=text.to_dict(), vision_config=vision.to_dict(), mm_tokens_per_image=16,
                        image_token_index=BYTE_VOCAB - 1).to_dict()


def paper_vlm() -> dict:
    """Gemma 3 4B's shape (google/gemma-3-4b's config): a 34-layer decoder 2560 wide (5 sliding-window layers to
    each global one), and SigLIP-so400m on 14-pixel patches, here at 224 px: 256 tokens per image."""
    from transformers import Gemma3Config, Gemma3TextConfig, SiglipVisionConfig

    text = Gemma3TextConfig(vocab_size=262_208, hidden_size=2560, intermediate_size=10_240, num_hidden_layers=34,
                            num_attention_heads=8, num_key_value_heads=4, head_dim=256, query_pre_attn_scalar=256,
                            sliding_window=1024, layer_types=(["sliding_attention"] * 5 + ["full_attention"]) * 5
                            + ["sliding_attention"] * 4, max_position_embeddings=131_072,
                            rope_parameters={"sliding_attention": {"rope_type": "default", "rope_theta": 10_000.0},
                                             "full_attention": {"rope_type": "linear", "factor": 8.0,
                                                                "rope_theta": 1_000_000.0}})
    vision = SiglipVisionConfig(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27,
                                num_attention_heads=16, image_size=224, patch_size=14, vision_use_head=False)
    return Gemma3Config(text_config=text.to_dict(), vision_config=vision.to_dict(), mm_tokens_per_image=256).to_dict()


#: each of VLA_PRESETS (abc_core.models.policy) -> (its VLM, whose SigLIP image size is the preset's, its head)
VLA_SHAPES = {
    "vla-tiny": (tiny_vlm, HeadConfig(64, 2, 4)),
    "vla-4b": (paper_vlm, HeadConfig(512, 8, 8)),
}


def vla_preset(name: str, conditioning: str | None = None, vlm_weights: str | None = None,
               vision_weights: str | None = None, text_weights: str | None = None, **overrides) -> PolicyConfig:
    """The `name` ABC-VLA preset (vla-tiny, vla-4b) with a connector (default adaln) and, given `vlm_weights`, the
    VLM of that local folder in place of the preset's (its config decides the shape)."""
    if name not in VLA_SHAPES:
        raise ValueError(f"unknown ABC-VLA preset {name!r}; available: {', '.join(VLA_SHAPES)}")
    if vision_weights or text_weights:
        raise ValueError("--vision-weights and --text-weights are ABC-DiT's encoders: ABC-VLA starts from a VLM "
                         "folder (--vlm-weights)")
    shape, head = VLA_SHAPES[name]
    vlm = shape()
    overrides = {k: v for k, v in overrides.items() if v is not None}
    vla = VLAConfig(**{"vlm": vlm, "image_size": vlm["vision_config"]["image_size"], **overrides.pop("vla", {})})
    if vlm_weights:
        vla = replace(vla, vlm=read_vlm_config(vlm_weights), vlm_weights=str(vlm_weights), tokenizer="folder")
    vision = vla.vlm["vision_config"]
    vision["image_size"] = vla.image_size  # SigLIP runs at the policy's image size (a folder's is resized to it)
    side, tokens = vla.image_size // vision["patch_size"], round(vla.vlm["mm_tokens_per_image"] ** 0.5)
    if side < tokens or side % tokens:
        raise ValueError(f"{name}: {vla.image_size} px images make {side} × {side} SigLIP patches, which the "
                         f"projector cannot pool to its {tokens} × {tokens} tokens per image; use an image size "
                         f"that is a multiple of {vision['patch_size'] * tokens} px")
    return PolicyConfig(**{"preset": name, "family": "vla", "conditioning": conditioning or "adaln", "head": head,
                           "vla": vla, "flow_draws": 8, **overrides})


# -- the local folder ------------------------------------------------------------------------------------------
def read_vlm_config(folder: str | Path) -> dict:
    """The Gemma3Config dict of a local Hugging Face folder, checked: the files are there and the architecture is
    Gemma 3's (a VLM, with its SigLIP)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise VLMWeightsError(f"{folder}: no such VLM folder (expected a local Hugging Face folder: config.json, "
                              "*.safetensors, tokenizer files)")
    missing = [] if (folder / "config.json").is_file() else ["config.json"]
    if not any(folder.glob("*.safetensors")):
        missing.append("*.safetensors")
    if not any((folder / name).is_file() for name in ("tokenizer.json", "tokenizer.model")):
        missing.append("tokenizer.json or tokenizer.model")
    if missing:
        raise VLMWeightsError(f"{folder}: not a complete VLM folder: missing {', '.join(missing)}")
    try:
        config = json.loads((folder / "config.json").read_text())
    except ValueError as e:
        raise VLMWeightsError(f"{folder / 'config.json'}: not JSON ({e})") from e
    if config.get("model_type") != "gemma3":
        raise VLMWeightsError(f"{folder / 'config.json'}: model_type {config.get('model_type')!r} "
                              f"({', '.join(config.get('architectures') or ['no architectures'])}); ABC-VLA expects "
                              "a Gemma 3 VLM (model_type gemma3, with a SigLIP vision_config)")
    return gemma3_config(config).to_dict()


def load_vlm(folder: str | Path, config: dict) -> nn.Module:
    """The Gemma3Model (SigLIP, projector, decoder) of a local folder's weights, nothing fetched: its shards are
    read as Gemma3ForConditionalGeneration saves them (the LM head, tied to the embeddings, is dropped). SigLIP's
    position embedding is resized where `config` asks for another image size than the folder's."""
    from transformers import Gemma3ForConditionalGeneration

    folder = Path(folder)
    try:
        model = Gemma3ForConditionalGeneration.from_pretrained(str(folder), local_files_only=True,
                                                               attn_implementation="sdpa", dtype=torch.float32)
    except (OSError, ValueError, RuntimeError) as e:
        raise VLMWeightsError(f"{folder}: cannot load the VLM's weights ({e})") from e
    vlm = model.model
    size = config["vision_config"]["image_size"]
    if vlm.config.vision_config.image_size != size:
        resize_siglip(vlm, size)
    return vlm


def resize_siglip(vlm: nn.Module, image_size: int) -> None:
    """SigLIP at another image size: its learned position embedding is resized bicubically (as SigLIP's own
    `interpolate_pos_encoding` does), and the projector pools the new patch grid to the same tokens per image."""
    from transformers.models.gemma3.modeling_gemma3 import Gemma3MultiModalProjector

    embeddings = vlm.vision_tower.embeddings
    patch = vlm.config.vision_config.patch_size
    old = embeddings.position_embedding.weight.data
    side, new_side = round(old.shape[0] ** 0.5), image_size // patch
    grid = old.reshape(1, side, side, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=(new_side, new_side), mode="bicubic", align_corners=False)
    embeddings.position_embedding = nn.Embedding(new_side ** 2, old.shape[1])
    embeddings.position_embedding.weight.data.copy_(grid.permute(0, 2, 3, 1).reshape(new_side ** 2, -1))
    embeddings.num_patches = embeddings.num_positions = new_side ** 2
    embeddings.image_size = image_size
    embeddings.register_buffer("position_ids", torch.arange(new_side ** 2)[None], persistent=False)
    vlm.config.vision_config.image_size = image_size
    weights = vlm.multi_modal_projector.state_dict()
    vlm.multi_modal_projector = Gemma3MultiModalProjector(vlm.config)
    vlm.multi_modal_projector.load_state_dict(weights)


def save_vlm_folder(policy: VLAPolicy, folder: str | Path) -> Path:
    """The policy's VLM as a local Hugging Face folder (what `--vlm-weights` reads): Gemma3ForConditionalGeneration
    weights as safetensors, its config, and the tokenizer."""
    from transformers import Gemma3ForConditionalGeneration

    folder = Path(folder)
    model = Gemma3ForConditionalGeneration(gemma3_config(policy.config.vla.vlm))
    model.model.load_state_dict(policy.vlm.state_dict())
    model.tie_weights()
    model.save_pretrained(str(folder))
    policy.tokenizer.save_pretrained(str(folder))
    return folder


# -- the tokenizer ---------------------------------------------------------------------------------------------
BYTE_VOCAB = 259  #: <pad> 0, <bos> 1, <eos> 2, then the 256 bytes


def byte_tokenizer():
    """A Hugging Face tokenizer over the prompt's lowercased UTF-8 bytes, made in code (no files): <pad> 0, <bos> 1,
    <eos> 2, byte b is id 3 + b, as ABC-DiT's built-in text encoder reads prompts."""
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    vocab = {"<pad>": 0, "<bos>": 1, "<eos>": 2, **{ch: 3 + b for b, ch in bytes_to_unicode().items()}}
    bpe = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    bpe.normalizer = normalizers.Lowercase()
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    bpe.decoder = decoders.ByteLevel()
    bpe.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=bpe, pad_token="<pad>", bos_token="<bos>", eos_token="<eos>")


def load_tokenizer(folder: str | Path):
    from transformers import AutoTokenizer

    try:
        return AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    except (OSError, ValueError) as e:
        raise VLMWeightsError(f"{folder}: cannot load the VLM's tokenizer ({e})") from e


def padded(rows: list[list[int]], device) -> tuple[torch.Tensor, torch.Tensor]:
    """Token id lists as (B, longest) ids, zero-padded on the right, and the mask of the real ones."""
    ids = torch.zeros(len(rows), max(map(len, rows)), dtype=torch.long, device=device)
    mask = torch.zeros(ids.shape, dtype=torch.bool, device=device)
    for i, row in enumerate(rows):
        ids[i, : len(row)] = torch.tensor(row, dtype=torch.long, device=device)
        mask[i, : len(row)] = True
    return ids, mask


def attention_mask(real: torch.Tensor, image_of: torch.Tensor, window: int | None) -> torch.Tensor:
    """(B, 1, L, L) bool, True where a query may attend a key: causal (within `window` tokens back for Gemma 3's
    sliding layers) or both in the same image (`image_of`: each position's image, −1 for text), and never to
    padding (`real` (B, L) False)."""
    position = torch.arange(real.shape[1], device=real.device)
    back = position[:, None] - position[None, :]
    allowed = (back >= 0) & (back < window if window else True)
    allowed = allowed | ((image_of[:, None] == image_of[None, :]) & (image_of[:, None] >= 0))
    return (allowed[None] & real[:, None, :])[:, None]


# -- the connectors --------------------------------------------------------------------------------------------
class QueryPool(nn.Module):
    """`queries` learned queries attend to the VLM's tokens (QK-norm, padding masked): (B, queries, width)."""

    def __init__(self, width: int, memory_dim: int, heads: int, queries: int):
        super().__init__()
        self.heads = heads
        self.queries = nn.Parameter(torch.randn(1, queries, width) * 0.02)
        self.q, self.kv, self.proj = nn.Linear(width, width), nn.Linear(memory_dim, 2 * width), nn.Linear(width, width)
        self.q_norm = nn.RMSNorm(width // heads)
        self.k_norm = nn.RMSNorm(width // heads)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, n, _ = tokens.shape
        w, h = self.queries.shape[-1], self.heads
        q = self.q_norm(self.q(self.queries).view(1, -1, h, w // h).transpose(1, 2)).expand(b, -1, -1, -1)
        k, v = self.kv(tokens).view(b, n, 2, h, w // h).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, self.k_norm(k), v, attn_mask=mask[:, None, None, :])
        return self.proj(out.transpose(1, 2).reshape(b, -1, w))


class AdaLNHead(ActionHead):
    """The adaln connector's head: each action token's AdaLN conditioning is an MLP of the pooled queries, the
    proprio's projection (the conditioning vector) and that token's timestep embedding, concatenated."""

    def __init__(self, config: HeadConfig, action_dim: int, chunk: int, vector_dim: int):
        super().__init__(config, action_dim, chunk, cross=False)
        d = config.width
        self.mix = nn.Sequential(nn.Linear(vector_dim + d, d), nn.SiLU(), nn.Linear(d, d))

    def conditioning(self, cond: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        time = self.time(t)
        return self.mix(torch.cat([cond[:, None, :].expand(-1, time.shape[1], -1), time], dim=-1))


class VLAPolicy(FlowPolicy):
    def __init__(self, config: PolicyConfig, vlm: nn.Module | None = None, tokenizer=None,
                 fast: FastTokenizer | None = None):
        super().__init__()
        from transformers import Gemma3Model

        c = self.config = config
        v = c.vla
        if vlm is None:  # random weights; Gemma 3 zero-initialises the projector, which would leave images unseen
            vlm = Gemma3Model(gemma3_config(v.vlm))
            projection = vlm.multi_modal_projector.mm_input_projection_weight
            nn.init.normal_(projection, std=projection.shape[0] ** -0.5)
        self.vlm = vlm
        self.tokenizer = tokenizer if tokenizer is not None else byte_tokenizer()
        self.fast = fast
        hidden = self.vlm.config.text_config.hidden_size
        d = c.head.width
        self.pixels = PixelInput(v.image_size, SIGLIP_MEAN, SIGLIP_STD)
        self.proprio_token = nn.Sequential(nn.Linear(c.state_dim, v.proprio_hidden), nn.SiLU(),
                                           nn.Linear(v.proprio_hidden, hidden))
        self.no_proprio_token = nn.Parameter(torch.zeros(hidden))
        self.action_start = nn.Parameter(torch.randn(hidden) * 0.02)
        self.proprio = nn.Linear(c.state_dim, d)  # the head's own view of the proprio
        self.no_proprio = nn.Parameter(torch.zeros(d))
        if c.conditioning == "adaln":
            self.pool = QueryPool(d, hidden, c.head.heads, v.queries)
            self.head = AdaLNHead(c.head, c.action_dim, c.chunk, (v.queries + 1) * d)
        else:
            self.memory = nn.Linear(hidden, d)
            self.head = ActionHead(c.head, c.action_dim, c.chunk, cross=True)
        if c.conditioning == "xattn-fast":
            self.fast_embed = nn.Embedding(v.fast_vocab + 1, hidden)  # + end of sequence
            self.fast_out = nn.Linear(hidden, v.fast_vocab + 1)

    @property
    def fast_eos(self) -> int:
        return self.config.vla.fast_vocab

    # -- the VLM's sequence ------------------------------------------------------------------------------------
    def prompt_ids(self, prompts: list[str]) -> list[list[int]]:
        return self.tokenizer(list(prompts), add_special_tokens=True)["input_ids"]

    def context(self, images: torch.Tensor, state: torch.Tensor, prompts: list[str],
                drop_proprio: torch.Tensor | None = None, fast_ids: list[list[int]] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """One VLM pass: (context states (B, L, hidden), their mask (B, L), and given `fast_ids`, the FAST logits
        (B, n + 1, fast vocabulary + 1) at `<action_start>` and at each FAST token). The sequence is the images'
        tokens, the proprio token, the prompt padded to the batch's longest, `<action_start>`, then the FAST
        tokens. Attention is causal except within an image, whose tokens see each other (Gemma 3's own mask);
        padding is masked and skipped by the positions, so a sample's states do not depend on its batch."""
        b, cams = images.shape[:2]
        x = images.flatten(0, 1)
        x = x.float() / 255.0 if not x.is_floating_point() else x
        image_tokens = self.vlm.get_image_features(pixel_values=self.pixels(x)).pooler_output
        per_image = image_tokens.shape[1]
        image_tokens = image_tokens.reshape(b, -1, image_tokens.shape[-1])
        dtype, device = image_tokens.dtype, image_tokens.device
        proprio = self.proprio_token(state)
        if drop_proprio is not None:
            proprio = torch.where(drop_proprio[:, None], self.no_proprio_token.expand_as(proprio), proprio)
        prompt, prompt_mask = padded(self.prompt_ids(prompts), device)
        parts = [image_tokens, proprio[:, None].to(dtype), self.vlm.language_model.embed_tokens(prompt).to(dtype),
                 self.action_start.expand(b, 1, -1).to(dtype)]
        ones = torch.ones(b, image_tokens.shape[1] + 1, dtype=torch.bool, device=device)
        masks = [ones, prompt_mask, ones[:, :1]]
        if fast_ids is not None:
            fast, fast_mask = padded(fast_ids, device)
            parts.append(self.fast_embed(fast).to(dtype))
            masks.append(fast_mask)
        mask = torch.cat(masks, dim=1)
        image_of = torch.full((mask.shape[1],), -1, device=device)
        image_of[: cams * per_image] = torch.arange(cams, device=device).repeat_interleave(per_image)
        text = self.vlm.config.text_config
        states = self.vlm.language_model(
            inputs_embeds=torch.cat(parts, dim=1), position_ids=(mask.long().cumsum(1) - 1).clamp(min=0),
            attention_mask={kind: attention_mask(mask, image_of, text.sliding_window if kind == "sliding_attention"
                                                 else None) for kind in set(text.layer_types)}).last_hidden_state
        length = image_tokens.shape[1] + 2 + prompt.shape[1]  # the context: up to and with <action_start>
        logits = None
        if fast_ids is not None:
            logits = self.fast_out(states[:, length - 1:])  # <action_start> predicts the first FAST token
        return states[:, :length], mask[:, :length], logits

    def encode(self, images: torch.Tensor, state: torch.Tensor, prompts: list[str],
               drop_proprio: torch.Tensor | None = None, true_environment: torch.Tensor | None = None,
               fast_ids: list[list[int]] | None = None) -> Conditioning:
        """images (B, cameras, 3, H, W) uint8 or float in [0, 1]; state (B, state_dim) normalized. Given
        `fast_ids`, the FAST logits ride along in the returned conditioning's `extra`."""
        states, mask, logits = self.context(images, state, prompts, drop_proprio, fast_ids)
        proprio = self.proprio(state)
        if drop_proprio is not None:
            proprio = torch.where(drop_proprio[:, None], self.no_proprio.expand_as(proprio), proprio)
        if self.config.conditioning == "adaln":
            pooled = self.pool(states.float(), mask)
            return Conditioning(torch.cat([pooled.flatten(1), proprio], dim=-1), None, extra=logits)
        memory = states.detach() if self.config.conditioning == "xattn-fast" else states
        return Conditioning(proprio, self.memory(memory.float()), memory_mask=mask, extra=logits)

    # -- training ----------------------------------------------------------------------------------------------
    def condition_batch(self, batch: dict, prompts: list[str], draws) -> tuple[Conditioning, torch.Tensor | None]:
        fast_ids = None
        if self.config.conditioning == "xattn-fast" and self.training:
            if self.fast is None:
                raise ValueError("the xattn-fast connector needs a FAST tokenizer trained on the training set's "
                                 "chunks (the training loop trains one)")
            fast_ids = [[*row, self.fast_eos] for row in self.fast.encode(batch["actions"].detach().cpu().numpy())]
        device = batch["actions"].device
        cond = self.encode(batch["images"], batch["state"], prompts, draws.drop_proprio.to(device),
                           fast_ids=fast_ids)
        aux = None
        if fast_ids is not None:
            aux = self.config.vla.fast_weight * self.fast_loss(cond.extra, fast_ids)
        return cond, aux

    @staticmethod
    def fast_loss(logits: torch.Tensor, fast_ids: list[list[int]]) -> torch.Tensor:
        """Next-token cross-entropy of each sample's FAST tokens (and their end), padding left out."""
        ids, real = padded(fast_ids, logits.device)
        target = torch.full(logits.shape[:2], -100, dtype=torch.long, device=logits.device)
        target[:, : ids.shape[1]] = ids.masked_fill(~real, -100)
        return F.cross_entropy(logits.flatten(0, 1).float(), target.flatten(), ignore_index=-100)

    @torch.no_grad()
    def generate_fast(self, images: torch.Tensor, state: torch.Tensor, prompts: list[str],
                      max_tokens: int = 256) -> list[list[int]]:
        """The FAST tokens the VLM continues `<action_start>` with, greedily until the end token (a check of what
        the autoregressive half learned; the policy's actions come from the head)."""
        out: list[list[int]] = [[] for _ in prompts]
        for _ in range(max_tokens):
            *_, logits = self.context(images, state, prompts, fast_ids=out)
            live = [i for i, row in enumerate(out) if not row or row[-1] != self.fast_eos]
            if not live:
                break
            for i in live:
                out[i].append(int(logits[i, len(out[i])].argmax()))
        return [row[:-1] if row and row[-1] == self.fast_eos else row for row in out]

    # -- files -------------------------------------------------------------------------------------------------
    def write_files(self, folder: Path, vocabulary_from: Path | None = None) -> None:
        """What a checkpoint needs besides the weights: the folder VLM's tokenizer and the FAST tokenizer."""
        if self.config.vla.tokenizer == "folder":
            self.tokenizer.save_pretrained(str(folder / TOKENIZER_DIR))
        if self.fast is not None:
            self.fast.save(folder / FAST_FILE)


def build_vla(config: PolicyConfig, checkpoint_dir: str | None = None) -> VLAPolicy:
    """An ABC-VLA policy. Fresh (no `checkpoint_dir`): the VLM from `vlm_weights` when named, else random. From a
    checkpoint: the architecture of its config (weights loaded by the caller), its tokenizer and FAST files."""
    v = config.vla
    vlm = tokenizer = fast = None
    if checkpoint_dir is None:
        if v.vlm_weights:
            vlm, tokenizer = load_vlm(v.vlm_weights, v.vlm), load_tokenizer(v.vlm_weights)
    else:
        folder = Path(checkpoint_dir)
        if v.tokenizer == "folder":
            tokenizer = load_tokenizer(folder / TOKENIZER_DIR)
        if (folder / FAST_FILE).is_file():
            fast = FastTokenizer.load(folder / FAST_FILE)
    return VLAPolicy(config, vlm, tokenizer, fast)


def parameter_split(policy: VLAPolicy) -> dict[str, int]:
    """Parameters by part: SigLIP (with the projector), the decoder, and the head with its connector."""
    vision = count_parameters(policy.vlm.vision_tower) + count_parameters(policy.vlm.multi_modal_projector)
    decoder = count_parameters(policy.vlm.language_model)
    total = count_parameters(policy)
    return {"vision": vision, "decoder": decoder, "backbone": vision + decoder, "head": total - vision - decoder,
            "total": total}

