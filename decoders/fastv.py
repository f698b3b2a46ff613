"""FastV: greedy AR on a prefix whose visual tokens were pruned once, at prefill, after layer K.

Visual tokens are the model's `visual` positions (optional in the contract; default its `perception` positions):
a model with image tokens prunes those, and keeps object tokens beside them. They are ranked by the head-averaged
attention the last prefix token pays them at layer K-1; layers >= K keep only the top (1 - ratio) share (original
positions kept). Action tokens decoded later attend to the pruned cache; nothing is re-pruned on later multi-token
blocks (a pitfall of one public implementation).
"""
from __future__ import annotations

import torch

from .ar import decode_ar
from .base import Decoder, Option, register


def prune_select(perception: slice, ratio: float):
    def select(last_attn: torch.Tensor) -> torch.Tensor:     # (B, S) -> (B, S') sorted positions to keep
        B, S = last_attn.shape
        n_perc = perception.stop - perception.start
        n_keep = n_perc - int(round(ratio * n_perc))
        top = last_attn[:, perception].topk(n_keep, dim=1).indices + perception.start
        fixed = torch.cat([torch.arange(perception.start), torch.arange(perception.stop, S)]).to(top.device)
        return torch.cat([fixed.expand(B, -1), top], 1).sort(1).values
    return select


def prefill_fastv(model, prefix, k: int = 2, ratio: float = 0.5, **_):
    return model.prefill(prefix, prune=(k, prune_select(getattr(model, "visual", model.perception), ratio)))


def _valid_layer(k, model):
    return 1 <= k <= (model.n_layers - 1 if model is not None else 10**9)


FASTV = register(Decoder(
    "fastv", lambda model, pre, n, **o: decode_ar(model, pre, n), prefill=prefill_fastv,
    options={"k": Option(int, 2, _valid_layer, "an integer layer 1..n_layers-1 (layers >= k see pruned tokens)",
                         "layer after which visual tokens are pruned"),
             "ratio": Option(float, 0.5, lambda v, m: 0.0 <= v < 1.0, "a float in [0, 1)",
                             "share of visual tokens pruned")},
    family="visual pruning", help="AR on a FastV-pruned prefix (pruned once, at prefill)"))
