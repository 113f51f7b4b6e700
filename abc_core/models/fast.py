"""FAST action tokens (Pertsch et al., 2025), for ABC-VLA's `xattn-fast` connector: a normalized action chunk
(T, A) becomes the DCT of each dimension over the chunk, scaled and rounded to integers, read frequency by
frequency (every dimension's lowest frequency first), and a byte-pair encoding trained on the training set's
chunks compresses that integer sequence into a few tokens. Decoding inverts each step; the only loss is the
rounding (at most 0.5 / scale per coefficient).

Saved as one JSON file: the trained BPE (the `tokenizers` library's format) and the chunk's shape and scale."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct

FILE = "fast_tokenizer.json"
#: integer coefficient v is the character chr(OFFSET + v − low): past the ASCII range, so no character is special
OFFSET = 0x100


class FastTokenizer:
    def __init__(self, bpe, chunk: int, action_dim: int, scale: float, low: int, high: int):
        self.bpe, self.chunk, self.action_dim, self.scale = bpe, chunk, action_dim, scale
        self.low, self.high = low, high  #: the coefficient range the alphabet covers (wider ones are clipped)

    @property
    def vocab_size(self) -> int:
        return self.bpe.get_vocab_size()

    # -- coefficients ------------------------------------------------------------------------------------------
    @staticmethod
    def coefficients(chunks: np.ndarray, scale: float) -> np.ndarray:
        """(N, T, A) -> (N, T·A) integers, frequency-major."""
        c = np.rint(dct(np.asarray(chunks, dtype=np.float64), axis=1, norm="ortho") * scale).astype(np.int64)
        return c.reshape(len(c), -1)

    def _text(self, coefficients: np.ndarray) -> str:
        clipped = np.clip(coefficients, self.low, self.high) - self.low + OFFSET
        return "".join(map(chr, clipped.tolist()))

    # -- training ----------------------------------------------------------------------------------------------
    @classmethod
    def train(cls, chunks: np.ndarray, vocab_size: int = 1024, scale: float = 10.0) -> FastTokenizer:
        """A tokenizer for chunks like `chunks` (N, T, A): the BPE is trained on their coefficient sequences. The
        alphabet spans every coefficient seen and a quarter of that range on either side (a coefficient beyond is
        clipped to its end); the merges grow the vocabulary up to `vocab_size`."""
        from tokenizers import Tokenizer, models, trainers

        chunks = np.asarray(chunks)
        if chunks.ndim != 3 or not len(chunks):
            raise ValueError(f"FAST tokenizer: expected chunks of shape (N, T, A), got {chunks.shape}")
        coefficients = cls.coefficients(chunks, scale)
        low, high = int(coefficients.min()), int(coefficients.max())
        margin = (high - low) // 4  # room for chunks a little beyond the training set's; further ones are clipped
        low, high = low - margin, high + margin
        alphabet = [chr(OFFSET + v) for v in range(high - low + 1)]
        if vocab_size < len(alphabet):
            raise ValueError(f"FAST tokenizer: vocab_size {vocab_size} is smaller than the {len(alphabet)} "
                             "coefficient values of the data (raise it, or lower the scale)")
        bpe = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(vocab_size=vocab_size, initial_alphabet=alphabet, show_progress=False,
                                      limit_alphabet=len(alphabet), special_tokens=[])
        tokenizer = cls(bpe, chunks.shape[1], chunks.shape[2], scale, low, high)
        bpe.train_from_iterator([tokenizer._text(row) for row in coefficients], trainer=trainer)
        return tokenizer

    # -- encode / decode ---------------------------------------------------------------------------------------
    def encode(self, chunks: np.ndarray) -> list[list[int]]:
        """(N, T, A) normalized chunks -> a token id list per chunk."""
        chunks = np.asarray(chunks)
        if chunks.shape[1:] != (self.chunk, self.action_dim):
            raise ValueError(f"FAST tokenizer: expected chunks of shape (N, {self.chunk}, {self.action_dim}), got "
                             f"{chunks.shape}")
        texts = [self._text(row) for row in self.coefficients(chunks, self.scale)]
        return [e.ids for e in self.bpe.encode_batch(texts)]

    def decode(self, tokens: list[list[int]]) -> np.ndarray:
        """Token id lists -> (N, T, A) chunks. A sequence that decodes to too few coefficients (a policy's
        generated tokens can) is padded with zeros, one with too many is cut."""
        out = np.zeros((len(tokens), self.chunk * self.action_dim))
        for i, ids in enumerate(tokens):
            text = "".join(self.bpe.id_to_token(t) or "" for t in ids)
            values = np.array([ord(ch) - OFFSET + self.low for ch in text], dtype=np.float64)[: out.shape[1]]
            out[i, : len(values)] = values
        return idct(out.reshape(-1, self.chunk, self.action_dim) / self.scale, axis=1, norm="ortho")

    # -- files -------------------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        meta = {"chunk": self.chunk, "action_dim": self.action_dim, "scale": self.scale, "low": self.low,
                "high": self.high, "bpe": json.loads(self.bpe.to_str())}
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", dir=path.parent)
        with os.fdopen(fd, "w") as f:
            json.dump(meta, f)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> FastTokenizer:
        from tokenizers import Tokenizer

        path = Path(path)
        try:
            meta = json.loads(path.read_text())
            bpe = Tokenizer.from_str(json.dumps(meta.pop("bpe")))
            return cls(bpe, **meta)
        except Exception as e:  # noqa: BLE001 - a missing file, bad JSON, or tokenizers' own errors
            raise ValueError(f"{path}: not a FAST tokenizer file ({e})") from e
