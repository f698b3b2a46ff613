"""FAST-style action tokens (Pertsch et al. 2025, arXiv 2501.09747): a chunk becomes a short, variable-length token
sequence ending in an end token.

Encoding one (T, D) chunk, as FAST's published processor does:
1. normalise each dimension from its dataset [q01, q99] range to [-1, 1] and clip (our 256-bin tokenizer's rule,
   `ActionTokenizer`, so both tokenizers see the same numbers; a binary dimension becomes -1 / +1 by sign);
2. DCT-II over the T steps of each dimension (orthonormal), times `scale`, rounded to integers;
3. the coefficients flattened low frequency first: all D dimensions' coefficient 0, then all coefficient 1, ...
   (FAST's `dct.flatten()` of the (T, D) array);
4. each integer c becomes one character chr(BASE + c - lo), lo the smallest coefficient of the training chunks
   (coefficients outside the training range are clipped into it), and a BPE vocabulary trained on the training
   chunks with the `tokenizers` library compresses the string; id `vocab_size - 1` is the end token.

Decoding reverses it: the ids before the first end token back to their strings, characters to coefficients, the
inverse DCT. What FAST's decoder does with output it cannot read is kept, and counted per chunk (`Malformed`): a
sequence with no end token within the maximum length is decoded from all its tokens (`no_end`); a sequence whose
coefficients are not T x D numbers (or holds an id that is no BPE token) becomes the all-zero coefficient chunk,
i.e. the middle of every dimension's range (`undecodable`), as FAST's `decode` returns zeros on a failed reshape.

Differences from the published tokenizer, on purpose: no byte-level pre-tokenizer (FAST's ByteLevel BPE splits the
string at characters the GPT-2 regex treats as spaces or digits; here the whole chunk is one word, so a merge may span
any coefficients), and decoding concatenates token strings itself (no decoder inserting spaces).
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from scipy.fft import dct, idct
from tokenizers import Tokenizer, models, trainers

from models.tokenizers import ActionTokenizer

BASE = 0x100          # first code point of the coefficient alphabet (printable, one character per integer)
DEFAULT_SCALE = 10.0  # FAST's default
DEFAULT_VOCAB = 1024  # FAST's default BPE vocabulary


@dataclass
class Malformed:
    no_end: np.ndarray        # (B,) bool: no end token within the maximum length
    undecodable: np.ndarray   # (B,) bool: the coefficients are not T x D numbers (decoded as zeros)


class FastTokenizer:
    """DCT + scale + round + BPE over (T, D) chunks, with an end token; see the module docstring."""

    kind = "fast"

    def __init__(self, norm: ActionTokenizer, chunk: int, scale: float, lo: int, hi: int, bpe_json: str,
                 max_tokens: int):
        self.norm, self.chunk, self.scale, self.lo, self.hi = norm, int(chunk), float(scale), int(lo), int(hi)
        self.bpe_json, self.max_tokens = bpe_json, int(max_tokens)
        self.bpe = Tokenizer.from_str(bpe_json)
        self.n_bpe = self.bpe.get_vocab_size()
        self.end_token = self.n_bpe                       # the last id of the model's vocabulary
        self._strings = [self.bpe.id_to_token(i) for i in range(self.n_bpe)]

    # ---- sizes the model is built with
    @property
    def action_dim(self) -> int:
        return self.norm.action_dim

    @property
    def vocab_size(self) -> int:
        """BPE tokens + the end token."""
        return self.n_bpe + 1

    # ---- the coefficient strings
    def coefficients(self, chunks: np.ndarray) -> np.ndarray:
        """(N, T, D) actions -> (N, T * D) rounded, scaled DCT coefficients, low frequency first (unclipped)."""
        self._check(chunks)
        return coefficients(self.norm, chunks, self.scale)

    def _strings_of(self, coeffs: np.ndarray) -> list[str]:
        return strings(coeffs, self.lo, self.hi)

    # ---- encode / decode
    def encode_chunks(self, chunks: np.ndarray) -> np.ndarray:
        """(N, T, D) actions -> (N, max_tokens) int64 ids: the BPE ids, the end token, then end tokens as padding
        (what the model is trained to go on emitting). A chunk longer than max_tokens is refused."""
        out = np.full((len(chunks), self.max_tokens), self.end_token, dtype=np.int64)
        for i, enc in enumerate(self.bpe.encode_batch(self._strings_of(self.coefficients(chunks)))):
            if len(enc.ids) + 1 > self.max_tokens:
                raise ValueError(f"chunk {i} takes {len(enc.ids) + 1} FAST tokens, more than max_tokens = "
                                 f"{self.max_tokens}; valid: chunks like the tokenizer's training chunks")
            out[i, :len(enc.ids)] = enc.ids
        return out

    def lengths(self, ids: np.ndarray) -> np.ndarray:
        """(N, L) ids -> (N,) tokens up to and including the first end token (L where there is none)."""
        ids = np.asarray(ids)
        is_end = ids == self.end_token
        return np.where(is_end.any(1), is_end.argmax(1) + 1, ids.shape[1])

    def decode_chunks(self, ids) -> tuple[np.ndarray, Malformed]:
        """(N, L) ids -> ((N, T, D) float32 actions, what was malformed); never raises on model output."""
        ids = np.asarray(ids)
        T, D = self.chunk, self.action_dim
        coeffs = np.zeros((len(ids), T * D))
        ends = self.lengths(ids)
        no_end = ~(ids == self.end_token).any(1)
        bad = np.zeros(len(ids), dtype=bool)
        for i, row in enumerate(ids):
            body = row[: ends[i] - (0 if no_end[i] else 1)]
            if body.size and (body.min() < 0 or body.max() >= self.n_bpe):
                bad[i] = True
                continue
            s = "".join(self._strings[t] for t in body)
            if len(s) != T * D:
                bad[i] = True
                continue
            coeffs[i] = np.frombuffer(s.encode("utf-32-le"), dtype=np.uint32).astype(np.int64) - BASE + self.lo
        x = idct(coeffs.reshape(-1, T, D) / self.scale, type=2, axis=1, norm="ortho")
        return self.norm.denormalise(x), Malformed(no_end, bad)

    def _check(self, chunks):
        s = np.shape(chunks)
        if len(s) != 3 or s[1:] != (self.chunk, self.action_dim):
            raise ValueError(f"actions of shape {s}; valid: (N, {self.chunk}, {self.action_dim}) chunks")

    # ---- fitting and saving
    @classmethod
    def fit(cls, chunks: np.ndarray, binary_dims=(), scale: float = DEFAULT_SCALE, vocab: int = DEFAULT_VOCAB,
            norm: ActionTokenizer | None = None) -> "FastTokenizer":
        """Fit the normalisation (unless given), the coefficient range and the BPE vocabulary on (N, T, D) training
        chunks; max_tokens is the longest training chunk's length with its end token."""
        chunks = np.asarray(chunks, dtype=np.float64)
        if chunks.ndim != 3 or not len(chunks):
            raise ValueError(f"FAST is fitted on (N, T, D) action chunks, got shape {chunks.shape}")
        if scale <= 0 or vocab < 2:
            raise ValueError(f"FAST scale {scale} / vocabulary {vocab}; valid: scale > 0, vocabulary >= 2")
        norm = norm or ActionTokenizer.fit(chunks.reshape(-1, chunks.shape[-1]), binary_dims)
        coeffs = coefficients(norm, chunks, scale)
        lo, hi = int(coeffs.min()), int(coeffs.max())
        alphabet = [chr(BASE + k) for k in range(hi - lo + 1)]
        if vocab < len(alphabet):
            raise ValueError(f"FAST vocabulary {vocab} is smaller than its {len(alphabet)} coefficient values "
                             f"({lo}..{hi} at scale {scale}); valid: a vocabulary of at least {len(alphabet)}")
        bpe = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(vocab_size=vocab, min_frequency=2, show_progress=False,
                                      initial_alphabet=alphabet, max_token_length=10_000)
        text = strings(coeffs, lo, hi)
        bpe.train_from_iterator(text, trainer=trainer)
        lengths = [len(e.ids) + 1 for e in bpe.encode_batch(text)]
        return cls(norm, chunks.shape[1], scale, lo, hi, bpe.to_str(), max(lengths))

    def state_dict(self) -> dict:
        return {"kind": self.kind, "norm": self.norm.state_dict(), "chunk": self.chunk, "scale": self.scale,
                "lo": self.lo, "hi": self.hi, "max_tokens": self.max_tokens, "bpe": json.loads(self.bpe_json)}

    @classmethod
    def from_state_dict(cls, d: dict) -> "FastTokenizer":
        return cls(ActionTokenizer.from_state_dict(d["norm"]), d["chunk"], d["scale"], d["lo"], d["hi"],
                   json.dumps(d["bpe"]), d["max_tokens"])


def coefficients(norm: ActionTokenizer, chunks: np.ndarray, scale: float) -> np.ndarray:
    """(N, T, D) actions -> (N, T * D) integers: the normalised chunk's DCT-II over its steps (orthonormal), times
    `scale`, rounded, flattened low frequency first (all dimensions' coefficient 0, then 1, ...)."""
    c = dct(norm.normalise(chunks), type=2, axis=1, norm="ortho") * scale
    return np.rint(c).astype(np.int64).reshape(len(chunks), -1)


def strings(coeffs: np.ndarray, lo: int, hi: int) -> list[str]:
    """Coefficient rows -> one character per coefficient (clipped into lo..hi), what the BPE vocabulary compresses."""
    c = np.clip(coeffs, lo, hi) - lo + BASE
    return ["".join(map(chr, row)) for row in c]


def token_figures(tok, actions: np.ndarray, train_idx, val_idx) -> dict:
    """Tokens per chunk (end token included: mean, 5th / 95th percentile, max) of the training and held-out chunks,
    and the held-out round-trip error (mean absolute, per dimension, in action units), for a checkpoint's record."""
    out = {"bpe_tokens": tok.n_bpe, "vocab_size": tok.vocab_size, "max_tokens": tok.max_tokens, "scale": tok.scale}
    for name, idx in (("train", train_idx), ("val", val_idx)):
        if not len(idx):
            continue
        chunks = actions[idx]
        ids = tok.encode_chunks(chunks)
        n = tok.lengths(ids)
        rec, bad = tok.decode_chunks(ids)
        out[name] = {"chunks": int(len(idx)), "tokens_mean": float(n.mean()), "tokens_p5": float(np.percentile(n, 5)),
                     "tokens_p95": float(np.percentile(n, 95)), "tokens_max": int(n.max()),
                     "l1_per_dim": np.abs(rec - chunks).mean((0, 1)).round(5).tolist(),
                     "undecodable": int(bad.undecodable.sum())}
    return out


def load_action_tokenizer(d: dict):
    """A checkpoint's action tokenizer from its state: FAST's (kind "fast") or the 256-bin one."""
    return FastTokenizer.from_state_dict(d) if d.get("kind") == "fast" else ActionTokenizer.from_state_dict(d)
