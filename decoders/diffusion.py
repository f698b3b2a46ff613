"""Discrete-diffusion decoding of a chunk-attention model (models/attention.py): every slot of the chunk starts as
the mask token and is filled in parallel over a few forward calls, on top of the prefix's cache.

- `mask_predict(steps=K)`: K forward calls over the whole chunk. After call k the m_k least confident slots are
  masked again, m_k = floor(n cos(pi k / 2K)) (MaskGIT's cosine schedule, `schedule=linear`: n (K - k) / K, as
  Mask-Predict), so every call unmasks the slots it is most sure of, and the last leaves none masked. `remask=true`
  (Mask-Predict, the "secondary re-masking" of Discrete Diffusion VLA): a slot unmasked earlier competes again with
  the confidence it was predicted with, so an early, unsure token can be masked and predicted again; `remask=false`
  (MaskGIT): an unmasked slot stays.
- `parallel`: one call, every slot its argmax (OpenVLA-OFT's parallel decoding; mask_predict at K = 1).
- `block_diffusion(block=S, steps=K)`: the chunk in blocks of S time steps, autoregressive over blocks (each block
  sees the prefix, the finished blocks and itself: Fast-dVLA's and BlockVLA's block-causal attention) and
  mask_predict with K calls inside each block. A finished block's keys and values go into the cache in the same call
  as the next block's first step (its clean tokens fed before that block's masks), so a block costs K calls.

Counts, comparable across families: `forward_passes` is every forward call of the chunk, the first, fused with the
prefill (the prefix and the first masked block in one call, as `one_forward` fuses its first pass), counted as one:
mask_predict K, parallel 1, block_diffusion (chunk / S) K. No trajectory (its states hold mask tokens). These
decoders are approximate by construction: `--check-ar` compares them with the suite's AR teacher.
"""
from __future__ import annotations

import math

import torch

from .base import DecodeResult, Decoder, Option, register

SCHEDULES = ("cosine", "linear")


def still_masked(width: int, k: int, steps: int, schedule: str) -> int:
    """Slots of a `width`-token block left masked after call k of `steps` (0 after the last)."""
    if k >= steps:
        return 0
    frac = math.cos(math.pi / 2 * k / steps) if schedule == "cosine" else (steps - k) / steps
    return max(0, min(width - k, int(math.floor(width * frac))))   # every call unmasks at least one slot


def _width(model, block: int | None) -> int:
    n = model.tokens_per_chunk
    return n if block is None else block * model.action_dim


def _check_model(model) -> None:
    if getattr(model, "mask_id", None) is None:
        raise ValueError("discrete-diffusion decoders need a chunk-attention model with a mask token (trained with "
                         "`python -m training.train --objective mask`); valid: such a checkpoint, e.g. diffusion")


def prefill_masked(model, prefix: dict, block: int | None = None, **_):
    """The prefix and the first block's masks in one forward call -> (that call's logits of the block's slots
    (B, w, V), the cache holding the prefix and the block)."""
    _check_model(model)
    w = _width(model, block)
    batch = next(v.shape[0] for v in prefix.values() if isinstance(v, torch.Tensor))
    masks = torch.full((batch, w), model.mask_id, dtype=torch.long, device=_device(model))
    if hasattr(model, "prefill_block"):
        logits, cache = model.prefill_block(prefix, masks, block=w)
        return logits[:, 1:], cache
    _, cache = model.prefill(prefix)
    return model.forward(masks, cache, cache.length, block=w), cache


def _device(model):
    return next(model.parameters()).device


def decode_masked(model, prefilled, n: int, steps: int = 4, block: int | None = None, remask: bool = True,
                  schedule: str = "cosine", **_) -> DecodeResult:
    logits, cache = prefilled
    w, P, mask = logits.shape[1], cache.prefix_len, model.mask_id
    if n != model.tokens_per_chunk:
        raise ValueError(f"diffusion decoders fill the model's whole chunk ({model.tokens_per_chunk} tokens), "
                         f"not n = {n}")
    B, dev = logits.shape[0], logits.device
    tokens = torch.full((B, n), mask, dtype=torch.long, device=dev)
    calls = 0
    for s in range(0, n, w):
        blk = torch.full((B, w), mask, dtype=torch.long, device=dev)
        conf = torch.zeros(B, w, device=dev)
        for k in range(1, steps + 1):
            if calls:                                  # the first call of the chunk came with the prefill
                if k == 1:                             # the finished block's clean tokens go into the cache here
                    model.truncate(cache, P + s - w)
                    logits = model.forward(torch.cat([tokens[:, s - w:s], blk], 1), cache, P + s - w,
                                           block=w)[:, w:]
                else:
                    model.truncate(cache, P + s)
                    logits = model.forward(blk, cache, P + s, block=w)
            calls += 1
            p, pred = logits.float().softmax(-1).max(-1)
            hidden = blk == mask
            blk = torch.where(hidden, pred, blk)
            conf = torch.where(hidden, p, conf)
            m = still_masked(w, k, steps, schedule)
            if m:
                rank = conf if remask else torch.where(hidden, conf, torch.full_like(conf, math.inf))
                blk = blk.scatter(1, rank.topk(m, 1, largest=False).indices, mask)
        tokens[:, s:s + w] = blk
    return DecodeResult(tokens, torch.full((B,), calls, dtype=torch.long))


def _steps_ok(v, m) -> bool:
    return v >= 1


def _block_ok(v, m) -> bool:
    return v >= 1 and (m is None or getattr(m, "cfg", None) is None or m.cfg.chunk % v == 0)


STEPS = Option(int, 4, _steps_ok, "a positive integer", "forward calls per block (the fused first one included)")
REMASK = Option(bool, True, None, "true or false", "re-mask unmasked slots of low confidence (Mask-Predict)")
SCHEDULE = Option(str, "cosine", lambda v, m: v in SCHEDULES, " or ".join(SCHEDULES),
                  "how many slots stay masked after each call")

MASK_PREDICT = register(Decoder(
    "mask_predict", decode_masked, {"steps": STEPS, "remask": REMASK, "schedule": SCHEDULE},
    prefill=prefill_masked, attention="chunk", fused=True,
    family="discrete diffusion",
    help="discrete diffusion: K calls over the masked chunk, least confident slots re-masked (Mask-Predict)"))


def decode_parallel(model, prefilled, n: int, **_) -> DecodeResult:
    return decode_masked(model, prefilled, n, steps=1)


PARALLEL = register(Decoder(
    "parallel", decode_parallel, {}, prefill=prefill_masked, attention="chunk", fused=True,
    family="discrete diffusion",
    help="one forward over the masked chunk, every slot its argmax (OpenVLA-OFT's parallel decoding)"))

BLOCK_DIFFUSION = register(Decoder(
    "block_diffusion", decode_masked,
    {"block": Option(int, 1, _block_ok, "a number of time steps dividing the chunk (training covers 1, 2 and the "
                     "whole chunk)", "block width in time steps"),
     "steps": Option(int, 2, _steps_ok, "a positive integer", "forward calls per block (the fused one included)"),
     "remask": REMASK, "schedule": SCHEDULE},
    prefill=prefill_masked, attention="chunk", fused=True,
    family="discrete diffusion", bins_only="its blocks are time steps of action_dim tokens; a FAST token is no step",
    help="AR over blocks of time steps with the cache, mask_predict inside each (block diffusion)"))
