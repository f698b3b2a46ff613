"""Jacobi (fixed-point) decoding, PD-VLA: refine an n-token guess in parallel until an iteration changes nothing.

Each iteration feeds the guess's first n-1 tokens as one causally masked block on top of the prefix cache (the cache
is rolled back to the prefix each time) and replaces token i+1 by the argmax at position i; token 0 comes from the
prefill logits. Greedy Jacobi fixes at least one more leading token per pass, so in exact arithmetic it converges in
at most n passes (the last one confirming) to exactly the greedy AR output. Batch elements converge separately: a
converged element leaves the batch (its cache rows are dropped) and keeps its pass count.
"""
from __future__ import annotations

import torch

from .base import DecodeResult, Decoder, Option, register

INITS = ("random", "zeros")


def initial_guess(batch: int, n: int, vocab: int, init: str, seed: int) -> torch.Tensor:
    if init == "random":
        g = torch.Generator().manual_seed(seed)
        return torch.randint(0, vocab, (batch, n), generator=g)
    if init == "zeros":
        return torch.zeros(batch, n, dtype=torch.long)
    raise ValueError(f"unknown init {init!r}; valid: {', '.join(INITS)}")


def jacobi_iterate(model, prefilled, n: int, max_passes: int, init: str = "random", seed: int = 0) -> DecodeResult:
    logits, cache = prefilled
    B, start = logits.shape[0], cache.length
    guess = initial_guess(B, n, model.vocab_size, init, seed).to(logits.device)
    guess[:, 0] = logits.argmax(-1)
    passes = torch.zeros(B, dtype=torch.long)
    converged = torch.zeros(B, dtype=torch.bool)
    rows = [guess.clone()]
    active = torch.arange(B)
    cur, sub = guess, cache
    for _ in range(max_passes):
        pred = model.forward(cur[:, :-1], sub, start).argmax(-1)      # (b, n-1): tokens 1..n-1
        new = torch.cat([cur[:, :1], pred], 1)
        same = (new == cur).all(1)
        guess[active] = new
        passes[active] += 1
        rows.append(guess.clone())
        if bool(same.all()):
            converged[active] = True
            break
        if bool(same.any()):                                            # drop converged elements from the batch
            converged[active[same]] = True
            keep = (~same).nonzero().squeeze(1)
            active, sub, new = active[keep], model.select(sub, keep), new[keep]
        cur = new
    return DecodeResult(guess, passes, torch.stack(rows, 1), converged)


def decode_jacobi(model, prefilled, n: int, init: str = "random", seed: int = 0, **_) -> DecodeResult:
    # n passes suffice in exact arithmetic; one spare pass absorbs a float32 tie flipping once between iterations.
    return jacobi_iterate(model, prefilled, n, n + 1, init, seed)


INIT_OPTIONS = {
    "init": Option(str, "random", lambda v, m: v in INITS, "one of " + ", ".join(INITS),
                   "initial guess: random bins from a seeded generator, or all bin 0"),
    "seed": Option(int, 0, lambda v, m: v >= 0, "an integer >= 0", "seed of the random initial guess"),
}

JACOBI = register(Decoder("jacobi", decode_jacobi, dict(INIT_OPTIONS), iterative=True,
                          help="Jacobi fixed-point decoding to convergence (PD-VLA); equals AR"))
