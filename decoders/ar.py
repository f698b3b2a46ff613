"""Greedy autoregressive decoding with the KV cache: one 1-token forward per token after the first.

The first action token is the argmax of the prefill logits, so a chunk of n tokens costs n-1 forward passes. A model
with an end token (variable-length chunks): AR stops once every row has emitted it, and a row's passes are those its
tokens up to its end token needed (e for an end token at index e), as if it were decoded alone.
"""
from __future__ import annotations

import torch

from .base import DecodeResult, Decoder, end_token, first_end, register


def decode_ar(model, prefilled, n: int, **_) -> DecodeResult:
    logits, cache = prefilled
    start, end = cache.length, end_token(model)
    tok = logits.argmax(-1, keepdim=True)                    # (B, 1)
    out = [tok]
    ended = None if end is None else tok[:, 0] == end
    for i in range(n - 1):
        if ended is not None and bool(ended.all()):
            break
        tok = model.forward(tok, cache, start + i)[:, -1].argmax(-1, keepdim=True)
        out.append(tok)
        if ended is not None:
            ended |= tok[:, 0] == end
    B = tok.shape[0]
    tokens = torch.cat(out, 1)
    if end is None:
        return DecodeResult(tokens, torch.full((B,), n - 1, dtype=torch.long))
    tokens = torch.cat([tokens, tokens.new_full((B, n - tokens.shape[1]), end)], 1)   # Decoder.run finishes it
    return DecodeResult(tokens, first_end(tokens, end).clamp(max=n - 1).cpu())   # end at e: e passes


AR = register(Decoder("ar", decode_ar, family="autoregressive",
                      help="greedy AR with the KV cache (the reference output)"))
