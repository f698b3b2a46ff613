"""Decoding strategies. Each sees only the TokenModel contract; a new one is one file plus an import here."""
from . import ar, diffusion, early_exit, fastv, jacobi, jacobi_commit, one_forward, relaxed, speculative, token_reuse  # noqa: F401  (registration side effects)
from .base import REGISTRY, DecodeResult, Decoder, Option, get_decoder, register

__all__ = ["REGISTRY", "DecodeResult", "Decoder", "Option", "get_decoder", "register"]
