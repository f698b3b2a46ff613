"""A training-only perception target for camera policies (issue 27): predict each object's pose from the image tokens.

A camera policy trained from scratch on a few hundred demonstrations must learn where the objects are from the
behaviour-cloning loss alone. The simulator knows (obs["objects"]: one row per item, kind index then its numbers, the
object-state teacher's input), so training adds a probe that reads the last layer's perception-token states and
regresses every occupied slot's numbers: one learned query per slot attends over the tokens (slot attention without
iterations), a linear map gives the numbers, the loss is their mean squared error in normalised units. The probe is
not part of the policy: its weights live in the training state only, and the shipped model sees pixels alone.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from training.data import object_stats


class ObjectProbe(nn.Module):
    def __init__(self, d: int, slots: int, cols: int, heads: int = 4):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(slots, d) * 0.02)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.out = nn.Linear(d, cols)
        self.register_buffer("mean", torch.zeros(cols))
        self.register_buffer("std", torch.ones(cols))

    @classmethod
    def fit(cls, d: int, objects: np.ndarray, heads: int = 4) -> "ObjectProbe":
        """A probe for rows shaped like `objects` (N, slots, 1 + cols), normalised over the occupied slots."""
        probe = cls(d, objects.shape[1], objects.shape[2] - 1, heads)
        mean, std = object_stats(objects)             # the object tokens' normalisation (training/data.py)
        with torch.no_grad():
            probe.mean.copy_(mean)
            probe.std.copy_(std)
        return probe

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, T, d) perception-token states -> (B, slots, cols) predictions in normalised units."""
        q = self.queries.unsqueeze(0).expand(tokens.shape[0], -1, -1)
        return self.out(self.attn(q, tokens, tokens, need_weights=False)[0])

    def loss(self, tokens: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        """Mean squared error over the occupied slots' numbers (normalised), 0 when a batch has none."""
        occupied = objects[..., 0] > 0
        target = (objects[..., 1:].to(tokens.dtype) - self.mean) / self.std
        err = ((self(tokens) - target) ** 2).mean(-1)
        return (err * occupied).sum() / occupied.sum().clamp_min(1)
