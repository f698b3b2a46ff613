"""One-forward decoding: the prefix and a guessed n-token block in a single forward call, then sigma - 1 Jacobi passes.

Early exit at sigma = 1 still costs a prefill and a block pass. Here the first pass rides on the prefill: the whole
chunk, its first token included, is guessed, appended to the prefix, and one causally masked forward yields the
prefix cache and a prediction for every position (token 0 from the prefix alone, so it is final; token i+1 from the
guess up to i). Further passes are Jacobi's on that cache. Iterations count the fused pass: sigma = 1 is one forward
call in all, against early exit's prefill + 1. A model without `prefill_block` (an optional capability) gets the same
numbers from prefill + forward, two calls. To convergence (sigma >= n + 1) the output equals greedy AR's.
"""
from __future__ import annotations

import torch

from .base import DecodeResult, Decoder, Option, end_token, register, stable
from .jacobi import INIT_OPTIONS, guess_step, initial_guess, iterate


def _batch(prefix: dict) -> int:
    return next(v.shape[0] for v in prefix.values() if isinstance(v, torch.Tensor))


def prefill_one_forward(model, prefix, init: str = "random", seed: int = 0, previous=None, **_):
    """-> (logits of the fused pass (B, n, V), cache rolled to the prefix's end, the guess (B, n))."""
    n = model.tokens_per_chunk
    guess = initial_guess(_batch(prefix), n, model.vocab_size, init, seed, previous, guess_step(model))
    if hasattr(model, "prefill_block"):
        logits, cache = model.prefill_block(prefix, guess[:, :-1])
    else:
        first, cache = model.prefill(prefix)
        logits = torch.cat([first[:, None], model.forward(guess[:, :-1], cache, cache.length)], 1)
    return logits, cache, guess


def decode_one_forward(model, prefilled, n: int, sigma: int = 1, **_) -> DecodeResult:
    logits, cache, guess = prefilled
    if guess.shape[1] != n:
        raise ValueError(f"one_forward guesses the model's whole chunk ({guess.shape[1]} tokens), not n = {n}")
    first = logits.argmax(-1)                                           # (B, n): the fused pass's output
    rest = iterate(model, cache, cache.prefix_len, first, sigma - 1, done=stable(first, guess, end_token(model)))
    return DecodeResult(rest.tokens, rest.forward_passes + 1, torch.cat([guess[:, None], rest.trajectory], 1),
                        rest.converged)


ONE_FORWARD = register(Decoder(
    "one_forward", decode_one_forward,
    {"sigma": Option(int, 1, lambda v, m: v >= 1, "a positive integer (1: the fused pass only)",
                     "the most block passes, the fused one included"), **INIT_OPTIONS},
    prefill=prefill_one_forward, fused=True, iterative=True,
    family="consistency early exit", help="prefix + guessed chunk in one forward, then up to sigma - 1 Jacobi passes"))
