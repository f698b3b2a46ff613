"""Early-exit Jacobi (CEED-VLA's inference): stop after at most sigma passes and emit the current guess."""
from __future__ import annotations

from .base import Decoder, Option, register
from .jacobi import INIT_OPTIONS, jacobi_iterate


def decode_early_exit(model, prefilled, n: int, sigma: int = 16, init: str = "random", seed: int = 0,
                      previous=None, **_):
    return jacobi_iterate(model, prefilled, n, sigma, init, seed, previous)


EARLY_EXIT = register(Decoder(
    "early_exit", decode_early_exit,
    {"sigma": Option(int, 16, lambda v, m: v >= 1, "a positive integer (the seed sweeps 4, 8, 12, 16; ours bind at "
                     "1, 2, 3)", "exit point: the most forward passes after prefill"), **INIT_OPTIONS},
    iterative=True, family="consistency early exit", help="Jacobi capped at sigma passes (CEED-VLA early exit)"))
