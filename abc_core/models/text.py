"""Prompt encoders: the prompt (with an operator id and a subtask when the conditioning carries them) becomes one
vector. `BuiltinText` needs no files: UTF-8 bytes, a small transformer and a mean pool. `ClipText` is CLIP's
text transformer with its BPE tokenizer, loaded from a local folder in Hugging Face's layout
(`model.safetensors` or `pytorch_model.bin`, `vocab.json`, `merges.txt`)."""

from __future__ import annotations

import html
import json
import re
from functools import cache
from pathlib import Path

import torch
from torch import nn

from abc_core.models.layers import Attention, Mlp


class ByteTokenizer:
    """UTF-8 bytes as tokens 3..258 after BOS (1) and EOS (2); 0 pads."""

    vocab_size = 259
    pad, bos, eos = 0, 1, 2

    def __init__(self, context: int = 77):
        self.context = context

    def __call__(self, texts: list[str]) -> torch.Tensor:
        """(B, L) ids, L the longest prompt's length (at most the context)."""
        rows = [[self.bos, *(b + 3 for b in text.lower().encode()[: self.context - 2]), self.eos] for text in texts]
        ids = torch.zeros(len(texts), max(map(len, rows)), dtype=torch.long)
        for i, tokens in enumerate(rows):
            ids[i, : len(tokens)] = torch.tensor(tokens)
        return ids


class TextBlock(nn.Module):
    def __init__(self, width: int, heads: int, activation: str = "gelu"):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn, self.mlp = Attention(width, heads), Mlp(width, 4 * width, activation)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), mask=mask)
        return x + self.mlp(self.norm2(x))


class BuiltinText(nn.Module):
    """Bytes -> `width`-wide transformer -> mean over the prompt's tokens -> `out_dim` vector."""

    def __init__(self, out_dim: int = 512, width: int = 128, depth: int = 2, heads: int = 4, context: int = 77):
        super().__init__()
        self.tokenizer = ByteTokenizer(context)
        self.embed = nn.Embedding(ByteTokenizer.vocab_size, width)
        self.position = nn.Parameter(torch.randn(1, context, width) * 0.02)
        self.blocks = nn.ModuleList(TextBlock(width, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(width)
        self.proj = nn.Linear(width, out_dim)
        self.out_dim = out_dim

    def forward(self, texts: list[str]) -> torch.Tensor:
        ids = self.tokenizer(texts).to(self.position.device)
        keep = ids != ByteTokenizer.pad
        x = self.embed(ids) + self.position[:, : ids.shape[1]]
        mask = keep[:, None, None, :]  # attend to the prompt's tokens only
        for block in self.blocks:
            x = block(x, mask)
        x = self.norm(x)
        pooled = (x * keep[..., None]).sum(1) / keep.sum(1, keepdim=True)
        return self.proj(pooled)


@cache
def byte_characters() -> dict[int, str]:
    """CLIP's (and GPT-2's) reversible byte -> printable character table."""
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    table = {b: chr(b) for b in printable}
    for n, b in enumerate(b for b in range(256) if b not in table):
        table[b] = chr(256 + n)
    return table


class ClipTokenizer:
    """CLIP's byte-level BPE: clean up and lower-case, split into words, merge by rank, wrap in
    <|startoftext|> ... <|endoftext|>, pad with 0 to the context length. (CLIP also runs ftfy first; plain
    prompts do not need it.)"""

    SPLIT = re.compile(r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[^\W\d_]+|\d|(?:[^\s\w]|_)+",
                       re.IGNORECASE)

    def __init__(self, vocab: dict[str, int], merges: list[tuple[str, str]], context: int = 77):
        self.encoder, self.context = vocab, context
        self.ranks = {pair: i for i, pair in enumerate(merges)}
        self.sot, self.eot = vocab["<|startoftext|>"], vocab["<|endoftext|>"]
        self._cache: dict[str, list[int]] = {}

    @classmethod
    def from_folder(cls, folder: Path, context: int = 77) -> ClipTokenizer:
        vocab = json.loads((folder / "vocab.json").read_text(encoding="utf-8"))
        lines = (folder / "merges.txt").read_text(encoding="utf-8").strip().split("\n")
        merges = [tuple(line.split()) for line in lines if line and not line.startswith("#version")]
        return cls(vocab, merges, context)

    def _bpe(self, word: str) -> list[int]:
        if word in self._cache:
            return self._cache[word]
        symbols = [*word[:-1], word[-1] + "</w>"]
        while len(symbols) > 1:
            pairs = {(a, b) for a, b in zip(symbols, symbols[1:], strict=False)}
            best = min(pairs, key=lambda p: self.ranks.get(p, float("inf")))
            if best not in self.ranks:
                break
            merged, i = [], 0
            while i < len(symbols):
                if i + 1 < len(symbols) and (symbols[i], symbols[i + 1]) == best:
                    merged.append(symbols[i] + symbols[i + 1])
                    i += 2
                else:
                    merged.append(symbols[i])
                    i += 1
            symbols = merged
        ids = self._cache[word] = [self.encoder[s] for s in symbols]
        return ids

    def encode(self, text: str) -> list[int]:
        text = re.sub(r"\s+", " ", html.unescape(html.unescape(text))).strip().lower()
        table = byte_characters()
        ids = []
        for word in self.SPLIT.findall(text):
            ids += self._bpe("".join(table[b] for b in word.encode("utf-8")))
        return ids

    def __call__(self, texts: list[str]) -> torch.Tensor:
        out = torch.zeros(len(texts), self.context, dtype=torch.long)
        for i, text in enumerate(texts):
            tokens = [self.sot, *self.encode(text)][: self.context - 1] + [self.eot]
            out[i, : len(tokens)] = torch.tensor(tokens)
        return out


class ClipText(nn.Module):
    """CLIP's text transformer: causal self-attention, the final LayerNorm, the <|endoftext|> token's features
    through the text projection."""

    def __init__(self, tokenizer: ClipTokenizer, vocab: int, width: int, depth: int, out_dim: int,
                 context: int = 77):
        super().__init__()
        self.tokenizer = tokenizer
        self.embed = nn.Embedding(vocab, width)
        self.position = nn.Parameter(torch.zeros(1, context, width))
        self.blocks = nn.ModuleList(TextBlock(width, width // 64, "quick_gelu") for _ in range(depth))
        self.norm = nn.LayerNorm(width)
        self.proj = nn.Linear(width, out_dim, bias=False)
        self.register_buffer("causal", torch.ones(context, context, dtype=torch.bool).tril(), persistent=False)
        self.out_dim = out_dim

    def forward(self, texts: list[str]) -> torch.Tensor:
        ids = self.tokenizer(texts).to(self.position.device)
        x = self.embed(ids) + self.position[:, : ids.shape[1]]
        for block in self.blocks:
            x = block(x, self.causal)
        x = self.norm(x)
        end = (ids == self.tokenizer.eot).int().argmax(dim=1)  # the first <|endoftext|>
        return self.proj(x[torch.arange(len(ids)), end])


def load_clip_text(folder: str | Path) -> ClipText:
    """CLIP's text encoder from a Hugging Face folder (`CLIPModel` or `CLIPTextModelWithProjection` weights)."""
    from abc_core.models.weights import WeightsError, _clip_layers, _depth, load_into, read_state_dict

    folder = Path(folder)
    files = [folder / n for n in ("model.safetensors", "pytorch_model.bin")] + sorted(folder.glob("*.safetensors"))
    weights = next((f for f in files if f.is_file()), None)
    if weights is None or not (folder / "vocab.json").is_file() or not (folder / "merges.txt").is_file():
        raise WeightsError(f"{folder}: expected model.safetensors (or pytorch_model.bin), vocab.json and merges.txt")
    state = read_state_dict(weights)
    s = {k.removeprefix("text_model."): v for k, v in state.items() if k.startswith("text_model.")}
    if "embeddings.token_embedding.weight" not in s or "text_projection.weight" not in state:
        raise WeightsError(f"{weights}: no CLIP text_model / text_projection tensors")
    vocab, width = s["embeddings.token_embedding.weight"].shape
    context = s["embeddings.position_embedding.weight"].shape[0]
    depth = _depth(s, r"encoder\.layers\.(\d+)\.")
    projection = state["text_projection.weight"]
    model = ClipText(ClipTokenizer.from_folder(folder, context), vocab, width, depth, projection.shape[0], context)
    ours = {"embed.weight": s["embeddings.token_embedding.weight"],
            "position": s["embeddings.position_embedding.weight"][None],
            "norm.weight": s["final_layer_norm.weight"], "norm.bias": s["final_layer_norm.bias"],
            "proj.weight": projection}
    ours.update(_clip_layers(s, depth, "encoder.layers.", "blocks."))
    load_into(model, ours, weights)
    return model
