"""Jacobi with prefix commit (CLLM): the longest leading run of tokens a pass left unchanged is final, so its keys and
values are kept and the next pass re-feeds only the tokens after it. Same passes and output as `jacobi`, shorter
blocks. (The worked example of docs/adding-a-decoder.md: one file, one `register`, one import line.)"""
from __future__ import annotations

import torch

from .base import DecodeResult, Decoder, end_token, register, stable
from .jacobi import INIT_OPTIONS, prefill_guess


def decode_jacobi_commit(model, prefilled, n: int, init: str = "random", seed: int = 0, previous=None,
                         **_) -> DecodeResult:
    logits, cache = prefilled
    B, start = logits.shape[0], cache.length
    guess = prefill_guess(model, prefilled, n, init, seed, previous)   # token 0 from the prefill, final at once
    passes = torch.zeros(B, dtype=torch.long, device=guess.device)
    done = torch.zeros(B, dtype=torch.bool, device=guess.device)
    rows, c = [guess.clone()], 0                          # c: leading tokens final in every row of the batch
    for _ in range(n + 1):                                # n passes suffice; one spare absorbs a float32 tie
        pred = model.forward(guess[:, c:n - 1], cache, start + c).argmax(-1)   # predicts tokens c+1..n-1
        new = torch.where(done[:, None], guess, torch.cat([guess[:, :c + 1], pred], 1))   # converged rows stay
        passes += (~done).long()
        done |= stable(new, guess, end_token(model))
        # the unchanged leading run of a pass is final (each of its tokens was predicted from final tokens), and so
        # is its KV, computed on those same tokens; keep >= 1 token to feed, for the confirming pass
        same = (new == guess).long().cumprod(1).sum(1)
        c = min(int(same.min()), n - 2)
        guess = new
        rows.append(guess.clone())
        if bool(done.all()):
            break
    return DecodeResult(guess, passes, torch.stack(rows, 1), done)


JACOBI_COMMIT = register(Decoder("jacobi_commit", decode_jacobi_commit, dict(INIT_OPTIONS), iterative=True,
                                 family="Jacobi",
                                 help="Jacobi keeping the KV of its converged prefix (CLLM's prefix commit); "
                                      "equals jacobi and AR"))
