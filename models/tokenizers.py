"""Action and instruction tokenizers.

Action tokens follow OpenVLA: each continuous dimension is normalised from its dataset [q01, q99] range to [-1, 1],
clipped, and mapped to one of 256 uniform bins; a token decodes to its bin centre. Binary dimensions (a gripper that
only opens or closes) map to the first or last bin by sign and decode to -1 / +1.
"""
from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

N_BINS = 256


@dataclass
class ActionTokenizer:
    kind: ClassVar[str] = "bins"          # the action tokens (models/fast.py's FastTokenizer: "fast")
    q01: np.ndarray                       # (D,) per-dimension low quantile
    q99: np.ndarray                       # (D,) per-dimension high quantile
    binary_dims: tuple[int, ...] = ()
    n_bins: int = N_BINS
    _edges: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        self.q01 = np.asarray(self.q01, dtype=np.float64)
        self.q99 = np.asarray(self.q99, dtype=np.float64)
        if self.q01.shape != self.q99.shape or self.q01.ndim != 1:
            raise ValueError(f"q01 and q99 must be 1-D of equal length, got {self.q01.shape} and {self.q99.shape}")
        bad = [d for d in self.binary_dims if not 0 <= d < self.action_dim]
        if bad:
            raise ValueError(f"binary dims {bad} outside 0..{self.action_dim - 1}")
        self.binary_dims = tuple(int(d) for d in self.binary_dims)
        # Degenerate dimensions (q01 == q99, e.g. a constant) get a unit range so they round-trip to their value.
        self.q99 = np.where(self.q99 - self.q01 < 1e-8, self.q01 + 1.0, self.q99)

    @property
    def action_dim(self) -> int:
        return len(self.q01)

    @property
    def bin_width(self) -> np.ndarray:
        """Width of one bin in action units, per dimension (binary dims: the full range)."""
        w = (self.q99 - self.q01) / self.n_bins
        w[list(self.binary_dims)] = 2.0
        return w

    @classmethod
    def fit(cls, actions: np.ndarray, binary_dims=(), n_bins: int = N_BINS) -> "ActionTokenizer":
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, np.shape(actions)[-1])
        return cls(np.quantile(actions, 0.01, axis=0), np.quantile(actions, 0.99, axis=0), tuple(binary_dims), n_bins)

    def encode(self, actions: np.ndarray) -> np.ndarray:
        """(..., D) float actions -> (..., D) int64 tokens in [0, n_bins)."""
        a = np.asarray(actions, dtype=np.float64)
        if a.shape[-1] != self.action_dim:
            raise ValueError(f"actions have {a.shape[-1]} dims, tokenizer expects {self.action_dim}")
        x = self.normalise(a)                 # a binary dimension's -1 / +1 lands in the first / last bin
        return np.minimum(np.floor((x + 1.0) / 2.0 * self.n_bins), self.n_bins - 1).astype(np.int64)

    def decode(self, tokens: np.ndarray) -> np.ndarray:
        """(..., D) tokens -> (..., D) float32 actions at bin centres."""
        t = np.asarray(tokens)
        if t.shape[-1] != self.action_dim:
            raise ValueError(f"tokens have {t.shape[-1]} dims, tokenizer expects {self.action_dim}")
        if t.size and (t.min() < 0 or t.max() >= self.n_bins):
            raise ValueError(f"action tokens must lie in [0, {self.n_bins}), got [{t.min()}, {t.max()}]")
        return self.denormalise((t + 0.5) / self.n_bins * 2.0 - 1.0)   # the upper half of a binary dim's bins: +1

    def normalise(self, actions: np.ndarray) -> np.ndarray:
        """(..., D) actions -> [-1, 1] from each dimension's [q01, q99], clipped; a binary dimension -1 / +1 by sign
        (what both action tokenizers quantise: these bins, and FAST's DCT, models/fast.py)."""
        a = np.asarray(actions, dtype=np.float64)
        x = np.clip(2.0 * (a - self.q01) / (self.q99 - self.q01) - 1.0, -1.0, 1.0)
        for d in self.binary_dims:
            x[..., d] = np.where(a[..., d] > 0, 1.0, -1.0)
        return x

    def denormalise(self, x: np.ndarray) -> np.ndarray:
        """The inverse of `normalise` (clipped to [-1, 1]; a binary dimension +1 where x >= 0, else -1), float32."""
        x = np.clip(x, -1.0, 1.0)
        a = (x + 1.0) / 2.0 * (self.q99 - self.q01) + self.q01
        for d in self.binary_dims:
            a[..., d] = np.where(x[..., d] >= 0, 1.0, -1.0)
        return a.astype(np.float32)

    def state_dict(self) -> dict:
        return {"q01": self.q01.tolist(), "q99": self.q99.tolist(), "binary_dims": list(self.binary_dims),
                "n_bins": self.n_bins}

    @classmethod
    def from_state_dict(cls, d: dict) -> "ActionTokenizer":
        return cls(np.array(d["q01"]), np.array(d["q99"]), tuple(d["binary_dims"]), int(d["n_bins"]))


class InstructionTokenizer:
    """Deterministic word-hash tokenizer: lower-cased words -> crc32 buckets; no vocabulary file, no download.

    Id 0 is padding; instructions are padded or cut to `max_len` words so every prefix in a batch has one length.
    """

    def __init__(self, vocab_size: int = 1024, max_len: int = 16):
        if vocab_size < 2 or max_len < 1:
            raise ValueError("vocab_size must be >= 2 and max_len >= 1")
        self.vocab_size, self.max_len = vocab_size, max_len

    def encode(self, text: str) -> np.ndarray:
        words = re.findall(r"[a-z0-9]+", text.lower())[: self.max_len]
        ids = [1 + zlib.crc32(w.encode()) % (self.vocab_size - 1) for w in words]
        return np.array(ids + [0] * (self.max_len - len(ids)), dtype=np.int64)

    def encode_batch(self, texts: list[str]) -> np.ndarray:
        return np.stack([self.encode(t) for t in texts])

    def state_dict(self) -> dict:
        return {"vocab_size": self.vocab_size, "max_len": self.max_len}
