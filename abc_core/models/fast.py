"""FAST action tokens (Pertsch et al., 2025), for ABC-VLA's `xattn-fast` connector. A normalized action chunk
(T, A) is rescaled per dimension so that the training chunks' 1st and 99th percentiles fall at −1 and 1 (as FAST
does; nothing is clipped there), then each dimension's orthonormal DCT over the chunk is scaled and rounded to
integers, read frequency by frequency (every dimension's lowest frequency first), and a byte-pair encoding
trained on the training set's chunks compresses that integer sequence into a few tokens. Decoding inverts each
step; the only loss is the rounding (at most 0.5 / scale per coefficient, in the rescaled units) and a
coefficient beyond the alphabet's range, which is clipped to its end.

Saved as one JSON file: the trained BPE (the `tokenizers` library's format), the rescaling, the chunk's shape and
the coefficient range."""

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
    def __init__(self, bpe, center: list[float], half_range: list[float], scale: float, low: int, high: int,
                 chunk: int):
        self.bpe, self.scale, self.chunk = bpe, scale, chunk
        self.center, self.half_range = np.asarray(center, float), np.asarray(half_range, float)
        self.low, self.high = low, high  #: the coefficient range the alphabet covers (wider ones are clipped)

    @property
    def action_dim(self) -> int:
        return len(self.center)

    @property
    def vocab_size(self) -> int:
        return self.bpe.get_vocab_size()

    # -- coefficients ------------------------------------------------------------------------------------------
    def coefficients(self, chunks: np.ndarray) -> np.ndarray:
        """(N, T, A) -> (N, T·A) integers, frequency-major."""
        scaled = (np.asarray(chunks, dtype=np.float64) - self.center) / self.half_range
        c = np.rint(dct(scaled, axis=1, norm="ortho") * self.scale).astype(np.int64)
        return c.reshape(len(c), -1)

    def _text(self, coefficients: np.ndarray) -> str:
        clipped = np.clip(coefficients, self.low, self.high) - self.low + OFFSET
        return "".join(map(chr, clipped.tolist()))

    # -- training ----------------------------------------------------------------------------------------------
    @classmethod
    def train(cls, chunks: np.ndarray, vocab_size: int = 1024, scale: float = 10.0) -> FastTokenizer:
        """A tokenizer for chunks like `chunks` (N, T, A): the rescaling from their percentiles, the BPE's merges
        (up to `vocab_size` tokens) from their coefficient sequences. The alphabet spans the coefficients seen and a
        quarter of that range on either side, at most half the vocabulary around their median (a coefficient
        beyond is clipped to the end)."""
        from tokenizers import Tokenizer, models, trainers

        chunks = np.asarray(chunks, dtype=np.float64)
        if chunks.ndim != 3 or not len(chunks):
            raise ValueError(f"FAST tokenizer: expected chunks of shape (N, T, A), got {chunks.shape}")
        q01, q99 = np.percentile(chunks.reshape(-1, chunks.shape[2]), [1, 99], axis=0)
        half = (q99 - q01) / 2
        tokenizer = cls(None, ((q01 + q99) / 2).tolist(), np.where(half > 1e-6, half, 1.0).tolist(), scale, 0, 0,
                        chunks.shape[1])
        coefficients = tokenizer.coefficients(chunks)
        low, high = int(coefficients.min()), int(coefficients.max())
        margin = (high - low) // 4
        low, high = low - margin, high + margin
        if high - low + 1 > vocab_size // 2:  # outliers: the alphabet keeps half the vocabulary for merges
            middle, keep = int(np.median(coefficients)), vocab_size // 2
            low, high = middle - keep // 2, middle - keep // 2 + keep - 1
        if high - low < 2:
            raise ValueError(f"FAST tokenizer: vocab_size {vocab_size} leaves no room for the coefficients' values")
        tokenizer.low, tokenizer.high = low, high
        alphabet = [chr(OFFSET + v) for v in range(high - low + 1)]
        tokenizer.bpe = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(vocab_size=vocab_size, initial_alphabet=alphabet, show_progress=False,
                                      limit_alphabet=len(alphabet), special_tokens=[])
        tokenizer.bpe.train_from_iterator([tokenizer._text(row) for row in coefficients], trainer=trainer)
        return tokenizer

    # -- encode / decode ---------------------------------------------------------------------------------------
    def encode(self, chunks: np.ndarray) -> list[list[int]]:
        """(N, T, A) normalized chunks -> a token id list per chunk."""
        chunks = np.asarray(chunks)
        if chunks.shape[1:] != (self.chunk, self.action_dim):
            raise ValueError(f"FAST tokenizer: expected chunks of shape (N, {self.chunk}, {self.action_dim}), got "
                             f"{chunks.shape}")
        texts = [self._text(row) for row in self.coefficients(chunks)]
        return [e.ids for e in self.bpe.encode_batch(texts)]

    def decode(self, tokens: list[list[int]]) -> np.ndarray:
        """Token id lists -> (N, T, A) chunks. A sequence that decodes to too few coefficients (a policy's
        generated tokens can) is padded with zeros, one with too many is cut."""
        out = np.zeros((len(tokens), self.chunk * self.action_dim))
        for i, ids in enumerate(tokens):
            text = "".join(self.bpe.id_to_token(t) or "" for t in ids)
            values = np.array([ord(ch) - OFFSET + self.low for ch in text], dtype=np.float64)[: out.shape[1]]
            out[i, : len(values)] = values
        scaled = idct(out.reshape(-1, self.chunk, self.action_dim) / self.scale, axis=1, norm="ortho")
        return scaled * self.half_range + self.center

    # -- files -------------------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        meta = {"center": self.center.tolist(), "half_range": self.half_range.tolist(), "scale": self.scale,
                "low": self.low, "high": self.high, "chunk": self.chunk, "bpe": json.loads(self.bpe.to_str())}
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
