"""What a token model reads and writes at the policy's edge: the prefix dict built from observation arrays, and
action tokens to and from actions. Shared by the policy (bench) and training, so it lives beside the models."""
from __future__ import annotations

import numpy as np
import torch

PREFIX_KEYS = ("state", "objects", "proprio", "image", "wrist_image", "prev_action")
IMAGE_KEYS = ("image", "wrist_image")      # uint8 frames, kept as bytes until the model normalises them


def pad_features(x: np.ndarray, width: int) -> np.ndarray:
    """Zero-pad the last axis to `width` (multi-task state vectors: each task lists its own objects)."""
    x = np.asarray(x)
    if x.shape[-1] > width:
        raise ValueError(f"observation has {x.shape[-1]} features, the model takes at most {width}")
    if x.shape[-1] == width:
        return x
    return np.concatenate([x, np.zeros((*x.shape[:-1], width - x.shape[-1]), dtype=x.dtype)], -1)


def to_prefix(batch: dict, device="cpu") -> dict[str, torch.Tensor]:
    """Numpy arrays of one batch -> the model's prefix dict (only the keys it knows)."""
    pre = {"instruction": torch.as_tensor(batch["instruction"], device=device)}
    for k in PREFIX_KEYS:
        if k in batch:
            v = torch.as_tensor(np.asarray(batch[k]), device=device)
            pre[k] = v if k in IMAGE_KEYS else v.float()
    return pre


def action_tokens(tok, actions: np.ndarray) -> torch.Tensor:
    """(N, chunk, A) actions -> (N, n) tokens: 256 bins step-major (all dims of step 0, then step 1, ...), n = chunk*A;
    or FAST tokens (models/fast.py), n = max_tokens, each chunk ended and padded by the end token."""
    if tok.kind == "fast":
        return torch.as_tensor(tok.encode_chunks(actions))
    return torch.as_tensor(tok.encode(actions).reshape(len(actions), -1))


def tokens_to_actions(tok, tokens: torch.Tensor | np.ndarray, action_dim: int, malformed: bool = False):
    """(N, n) tokens -> (N, chunk, A) actions; `malformed`: also what FAST could not read (models.fast.Malformed;
    None for bins, which always decode)."""
    t = tokens.cpu().numpy() if isinstance(tokens, torch.Tensor) else np.asarray(tokens)
    if tok.kind == "fast":
        actions, bad = tok.decode_chunks(t)
    else:
        actions, bad = tok.decode(t.reshape(len(t), -1, action_dim)), None
    return (actions, bad) if malformed else actions
