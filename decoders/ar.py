"""Greedy autoregressive decoding with the KV cache: one 1-token forward per token after the first.

The first action token is the argmax of the prefill logits, so a chunk of n tokens costs n-1 forward passes.
"""
from __future__ import annotations

import torch

from .base import DecodeResult, Decoder, register


def decode_ar(model, prefilled, n: int, **_) -> DecodeResult:
    logits, cache = prefilled
    start = cache.length
    tok = logits.argmax(-1, keepdim=True)                    # (B, 1)
    out = [tok]
    for i in range(n - 1):
        tok = model.forward(tok, cache, start + i)[:, -1].argmax(-1, keepdim=True)
        out.append(tok)
    B = tok.shape[0]
    return DecodeResult(torch.cat(out, 1), torch.full((B,), n - 1, dtype=torch.long))


AR = register(Decoder("ar", decode_ar, family="autoregressive",
                      help="greedy AR with the KV cache (the reference output)"))
