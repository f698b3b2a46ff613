"""Jacobi (fixed-point) decoding, PD-VLA: refine an n-token guess in parallel until an iteration changes nothing.

Each iteration feeds the guess's first n-1 tokens as one causally masked block on top of the prefix cache (the cache
is rolled back to the prefix each time) and replaces token i+1 by the argmax at position i; token 0 comes from the
prefill logits. Greedy Jacobi fixes at least one more leading token per pass, so in exact arithmetic it converges in
at most n passes (the last one confirming) to exactly the greedy AR output. Batch elements converge separately: a
converged element leaves the batch (its cache rows are dropped) and keeps its pass count.

`iterate` is the loop the other iterative decoders share (early exit caps it, relaxed loosens its stop rule, one-forward
starts it from its fused first pass).
"""
from __future__ import annotations

import torch

from .base import DecodeResult, Decoder, Option, end_token, register, stable

INITS = ("random", "zeros", "prev")


def initial_guess(batch: int, n: int, vocab: int, init: str, seed, previous: torch.Tensor | None = None,
                  step: int | None = None) -> torch.Tensor:
    """(batch, n) guess. `seed`: one int for the batch, or one per row (a batch of independent calls, e.g. the
    environments a runner steps in lockstep: row i is then the guess a batch-1 call with seed[i] makes). `prev`: the
    previous chunk's last action step (`step` tokens) repeated over the chunk, the robot going on doing what it last
    did; on a call with no previous chunk (an episode's first; in a batch, a row of -1) it is `random`."""
    if init not in INITS:
        raise ValueError(f"unknown init {init!r}; valid: {', '.join(INITS)}")
    if init == "zeros":
        return torch.zeros(batch, n, dtype=torch.long)
    missing = None
    if init == "prev" and previous is not None:
        if previous.shape != (batch, n):
            raise ValueError(f"previous chunk has shape {tuple(previous.shape)}, expected ({batch}, {n})")
        step = step if step and n % step == 0 else n
        repeated = previous[:, -step:].repeat(1, n // step)
        missing = (previous < 0).any(1, keepdim=True)
        if not bool(missing.any()):
            return repeated
    if isinstance(seed, int):
        guess = torch.randint(0, vocab, (batch, n), generator=torch.Generator().manual_seed(seed))
    else:
        if len(seed) != batch:
            raise ValueError(f"{len(seed)} seeds for a batch of {batch}; valid: one int, or one seed per row")
        guess = torch.cat([torch.randint(0, vocab, (1, n), generator=torch.Generator().manual_seed(int(s)))
                           for s in seed])
    if missing is not None:
        guess = torch.where(missing.to(guess.device), guess, repeated.to(guess.device))
    return guess


def guess_step(model) -> int | None:
    """Tokens per action step for init=prev (the last step repeated); None for variable-length chunks (FAST tokens
    stand for no step), whose guess is then the whole previous chunk."""
    return None if end_token(model) is not None else getattr(model, "action_dim", None)


def prefill_guess(model, prefilled, n: int, init: str, seed: int, previous=None) -> torch.Tensor:
    """The initial guess with token 0 set from the prefill logits (it is final: nothing before it can change)."""
    logits, _ = prefilled
    guess = initial_guess(logits.shape[0], n, model.vocab_size, init, seed, previous,
                          guess_step(model)).to(logits.device)
    guess[:, 0] = logits.argmax(-1)
    return guess


def iterate(model, cache, start: int, guess: torch.Tensor, max_passes: int, tol: int = 0,
            done: torch.Tensor | None = None) -> DecodeResult:
    """Jacobi passes on the cache from `guess` (B, n), whose token 0 is final, until a pass moves no token more
    than `tol` (0: changes nothing; up to the first end token for a variable-length chunk) or `max_passes` ran. Elements in `done` (B,) bool start stopped.

    Few tensor ops per pass on purpose (at batch 1 a model this small costs little more than its op count): while
    every element iterates there is no scatter and no per-element pass count, and one sum says whether all or some
    elements stopped."""
    B, end = guess.shape[0], end_token(model)
    stopped = torch.zeros(B, dtype=torch.bool) if done is None else done.clone()
    passes, ran = None, 0                      # passes: per element, made once some element stops early
    rows, active, cur, sub = [guess], None, guess, cache          # active None: every element still iterates
    if bool(stopped.any()):
        active, passes = (~stopped).nonzero().squeeze(1), torch.zeros(B, dtype=torch.long)
        cur, sub = guess[active], model.select(cache, active)
    state = guess
    for _ in range(max_passes):
        if cur.shape[0] == 0:
            break
        pred = model.forward(cur[:, :-1], sub, start).argmax(-1)      # (b, n-1): tokens 1..n-1
        new = torch.cat([cur[:, :1], pred], 1)
        same = stable(new, cur, end) if tol == 0 else ((new - cur).abs() <= tol).all(1)
        if active is None:                                             # the common case: no scatter needed
            state, ran = new, ran + 1
        else:
            state = state.clone()
            state[active] = new
            passes[active] += 1
        rows.append(state)
        k = int(same.sum())
        if k == len(same):
            stopped[active if active is not None else slice(None)] = True
            break
        if k:                                                          # drop stopped elements from the batch
            if active is None:
                active, passes = torch.arange(B), torch.full((B,), ran, dtype=torch.long)
            keep = (~same).nonzero().squeeze(1)
            stopped[active[same]] = True
            active, sub, new = active[keep], model.select(sub, keep), new[keep]
        cur = new
    if passes is None:
        passes = torch.full((B,), ran, dtype=torch.long)
    return DecodeResult(state, passes, torch.stack(rows, 1), stopped)


def jacobi_iterate(model, prefilled, n: int, max_passes: int, init: str = "random", seed: int = 0,
                   previous=None, tol: int = 0) -> DecodeResult:
    guess = prefill_guess(model, prefilled, n, init, seed, previous)
    return iterate(model, prefilled[1], prefilled[1].length, guess, max_passes, tol)


def decode_jacobi(model, prefilled, n: int, init: str = "random", seed: int = 0, previous=None, **_) -> DecodeResult:
    # n passes suffice in exact arithmetic; one spare pass absorbs a float32 tie flipping once between iterations.
    return jacobi_iterate(model, prefilled, n, n + 1, init, seed, previous)


INIT_OPTIONS = {
    "init": Option(str, "random", lambda v, m: v in INITS, "one of " + ", ".join(INITS),
                   "initial guess: random bins from a seeded generator, all bin 0, or the previous chunk's last "
                   "action step repeated (random at an episode's first call)"),
    "seed": Option(int, 0, lambda v, m: v >= 0, "an integer >= 0", "seed of the random initial guess"),
}

JACOBI = register(Decoder("jacobi", decode_jacobi, dict(INIT_OPTIONS), iterative=True,
                          family="Jacobi", help="Jacobi fixed-point decoding to convergence (PD-VLA); equals AR"))
