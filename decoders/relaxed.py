"""Relaxed convergence: Jacobi that stops once no token moves more than tau bins between two passes.

Spec-VLA accepts a draft token when its bin lies within r of the target's argmax bin; here the same tolerance is a
stop rule: when a pass leaves every token within tau bins of its input, the remaining changes are assumed too small
to matter for the action, and the latest pass is emitted. tau = 0 is Jacobi exactly (a pass that changes nothing).
Distances are in token ids, which equal bin distances for any tokenizer that maps bins to ids with unit slope (ours:
id = bin; OpenVLA: id = V - bin). A binary dimension (gripper) jumps the whole range, so it never passes for small tau.
"""
from __future__ import annotations

from .base import Decoder, Option, register
from .jacobi import INIT_OPTIONS, iterate, prefill_guess


def decode_relaxed(model, prefilled, n: int, tau: int = 1, init: str = "random", seed: int = 0, previous=None, **_):
    guess = prefill_guess(model, prefilled, n, init, seed, previous)
    return iterate(model, prefilled[1], prefilled[1].length, guess, n + 1, tol=tau)   # n + 1: as Jacobi's cap


RELAXED = register(Decoder(
    "relaxed", decode_relaxed,
    {"tau": Option(int, 1, lambda v, m: v >= 0, "an integer >= 0 (bins; 0 = Jacobi)",
                   "stop when no token moved more than tau bins in the last pass"), **INIT_OPTIONS},
    iterative=True, family="Jacobi", bins_only="its stop rule reads bin distances; FAST ids are not ordinal",
    help="Jacobi stopped when no token moves more than tau bins between passes (relaxed convergence)"))
