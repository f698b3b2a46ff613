"""Decoder contract and registry.

A decoder is two steps on a TokenModel: `prefill(model, prefix, **options) -> (first_logits, state)` (default: the
model's own prefill; FastV overrides it) and `decode(model, prefilled, n, **options) -> DecodeResult`. Options are
declared with types and checks, so an unknown decoder or a bad option fails before any work, listing what is valid.

Variable-length chunks (a model with an `end_token`, e.g. FAST tokens, models/fast.py): n is the most tokens a chunk
takes, and a chunk ends at its first end token. AR stops there; an iterative decoder stops once a pass leaves the
tokens up to and including its first end token unchanged (`stable`: greedy Jacobi's fixed point on that prefix is
AR's output, which ends there too). `Decoder.run` writes every decoder's output the same way (`finish`): end tokens
after the first, and each row's length (its tokens up to and including the first end; n where there is none).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch


@dataclass
class DecodeResult:
    tokens: torch.Tensor                       # (B, n) int64
    forward_passes: torch.Tensor               # (B,) forward passes after prefill (confirming pass included;
                                               # one_forward: block passes, its fused prefill + first pass included)
    trajectory: torch.Tensor | None = None     # (B, R+1, n): row 0 the initial guess, row r the state after pass r;
                                               # an element that stopped early repeats its last row
    converged: torch.Tensor | None = None      # (B,) bool, iterative decoders only
    prefill_logits: torch.Tensor | None = None  # the prefill's logits, set by Decoder.run after its clock stops (a
                                               # caller's check of them, e.g. for NaN, costs no decoder time)
    lengths: torch.Tensor | None = None        # (B,) tokens up to and including the first end token (n where there
                                               # is none), set by Decoder.run for a model with an end token
    extra: dict | None = None                  # a decoder's own per-call records, name -> (B,) tensor (one value per
                                               # batch row) or a number (the whole call's); the policy copies them
                                               # into each call's decode row (speculative: accepted tokens, draft time)


@dataclass(frozen=True)
class Option:
    type: type
    default: Any
    check: Callable[[Any], bool] | None = None
    valid: str = ""                            # human-readable description of valid values
    help: str = ""
    # a model-valued option: its value names a second model (a checkpoint name or folder, as after a method's @) that
    # the driver loads and checks like the method's own and the decoder receives loaded in its place (speculative's
    # draft); `words` are the values that name no model (speculative's `prev`)
    model: bool = False
    words: tuple[str, ...] = ()


@dataclass
class Decoder:
    name: str
    decode: Callable[..., DecodeResult]
    options: dict[str, Option] = field(default_factory=dict)
    prefill: Callable | None = None            # None: model.prefill(prefix)
    help: str = ""
    iterative: bool = False                    # True when it records a Jacobi trajectory
    carries: bool = False                      # True when it keeps state across an episode's calls: the policy
                                               # passes carry= (one dict per batch row, emptied at each reset)
    family: str = ""                           # the family the tables and the frontier plot group it in (FAMILIES)
    fused: bool = False                        # True when its first pass rides on the prefill (one call), so that
                                               # forward_passes counts every forward call of the chunk; otherwise
                                               # the chunk costs forward_passes + 1 (the prefill)
    attention: str = "causal"                  # the models it decodes: causal (AR's family) or chunk (discrete
                                               # diffusion, models/attention.py); the other kind is refused
    bins_only: str = ""                        # why it needs fixed-length chunks of ordinal bins (its rule reads
                                               # bin distances or time steps): a model with an end token is refused

    def check_model(self, model) -> None:
        """Refuse a model of the other attention kind: AR's rule on a diffusion model (or the reverse) would run and
        return tokens that mean nothing."""
        kind = getattr(model, "attention", "causal")
        if kind != self.attention:
            valid = sorted(n for n, d in REGISTRY.items() if d.attention == kind)
            raise ValueError(f"decoder {self.name!r} decodes {self.attention}-attention models and this one is a "
                             f"{kind}-attention ({'discrete-diffusion' if kind == 'chunk' else 'autoregressive'}) "
                             f"model; valid decoders for it: {', '.join(valid)}")
        if self.bins_only and end_token(model) is not None:
            valid = sorted(n for n, d in REGISTRY.items() if d.attention == kind and not d.bins_only)
            raise ValueError(f"decoder {self.name!r} needs fixed-length chunks of action bins ({self.bins_only}), and "
                             f"this model's chunks are variable-length tokens ending in an end token (FAST); valid "
                             f"decoders for it: {', '.join(valid)}")

    def resolve(self, model=None, **given) -> dict:
        """Validated options with defaults filled in; raises ValueError naming the problem and what is valid."""
        if model is not None:
            self.check_model(model)
        unknown = sorted(set(given) - set(self.options))
        if unknown:
            raise ValueError(f"decoder {self.name!r} has no option(s) {unknown}; valid: "
                             f"{', '.join(self.options) or 'none'}")
        out = {}
        for key, opt in self.options.items():
            val = given.get(key, opt.default)
            if val is not None:
                if opt.model and not isinstance(val, str):     # the loaded model in place of its name
                    wrong = not hasattr(val, "prefill")
                elif opt.type is int:
                    wrong = isinstance(val, bool) or not isinstance(val, int)
                elif opt.type is float:
                    wrong = isinstance(val, bool) or not isinstance(val, (int, float))
                    val = val if wrong else float(val)
                else:
                    wrong = not isinstance(val, opt.type)
                if wrong:
                    raise ValueError(f"{self.name}: option {key}={val!r} must be "
                                     f"{'a model name' if opt.model else opt.type.__name__}; valid: {opt.valid}")
                ok = opt.check(val, model) if opt.check is not None else True
                if not ok:
                    raise ValueError(f"{self.name}: option {key}={val!r} is invalid; valid: {opt.valid}")
            out[key] = val
        return out

    def named_models(self, options: dict) -> dict[str, str]:
        """The second models `options` (resolved: defaults filled in) name: model-valued option -> model name, for
        the driver to load; {} for a decoder that needs none."""
        return {k: v for k, v in options.items() if k in self.options and self.options[k].model
                and isinstance(v, str) and v not in self.options[k].words}

    def run(self, model, prefix: dict, n: int | None = None, validate: bool = True, previous=None, carry=None,
            **options):
        """prefill + decode; returns (DecodeResult, prefill seconds, decode seconds). `validate=False` skips the
        option checks for callers that resolved the options once (a policy's hot path). `previous`: the tokens the
        caller decoded at its last call (B, n), for decoders that start from them (init=prev); None at a first call.
        `carry`: a carrying decoder's per-episode state, one dict per batch row (empty at an episode's start)."""
        opts = self.resolve(model, **options) if validate else options
        if previous is not None:
            opts = {**opts, "previous": previous}
        if carry is not None:
            opts = {**opts, "carry": carry}
        n = model.tokens_per_chunk if n is None else n
        t0 = time.perf_counter()
        pre = (self.prefill or _default_prefill)(model, prefix, **opts)
        _sync(pre[0])
        t1 = time.perf_counter()
        res = self.decode(model, pre, n, **opts)
        _sync(res.tokens)
        t2 = time.perf_counter()
        res.prefill_logits = pre[0]
        end = end_token(model)
        if end is not None:
            res.tokens, res.lengths = finish(res.tokens, end)
        return res, t1 - t0, t2 - t1


def end_token(model) -> int | None:
    """The model's end token (variable-length chunks), None for fixed-length ones."""
    return getattr(model, "end_token", None)


def first_end(tokens: torch.Tensor, end: int) -> torch.Tensor:
    """(B, n) -> (B,) index of each row's first end token, n where there is none."""
    is_end = tokens == end
    return torch.where(is_end.any(1), is_end.int().argmax(1), torch.full_like(is_end[:, 0], tokens.shape[1],
                                                                               dtype=torch.long))


def stable(new: torch.Tensor, cur: torch.Tensor, end: int | None) -> torch.Tensor:
    """(B,) bool: a pass from `cur` to `new` changed nothing that counts: no token (fixed length), or no token up to
    and including new's first end token (a variable-length chunk; the rest are padding)."""
    same = new == cur
    if end is None:
        return same.all(1)
    counted = torch.arange(new.shape[1], device=new.device)[None] <= first_end(new, end)[:, None]
    return (same | ~counted).all(1)


def finish(tokens: torch.Tensor, end: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A variable-length chunk as every decoder returns it: (tokens with every position after the first end token set
    to the end token, (B,) lengths up to and including it; n where there is none)."""
    first = first_end(tokens, end)
    n = tokens.shape[1]
    after = torch.arange(n, device=tokens.device)[None] > first[:, None]
    return torch.where(after, torch.full_like(tokens, end), tokens), torch.where(first < n, first + 1, first)


def _sync(t: torch.Tensor) -> None:
    """CUDA kernels run asynchronously: wait for them so that the prefill / decode split measures work, not launches."""
    if t.is_cuda:
        torch.cuda.synchronize(t.device)


def _default_prefill(model, prefix, **_):
    return model.prefill(prefix)


# the decoder families, in the order the frontier plot's legend lists them
FAMILIES = ("autoregressive", "visual pruning", "token reuse", "Jacobi", "consistency early exit", "speculative",
            "discrete diffusion")

REGISTRY: dict[str, Decoder] = {}


def register(dec: Decoder) -> Decoder:
    if dec.name in REGISTRY:
        raise ValueError(f"decoder {dec.name!r} registered twice")
    if dec.family not in FAMILIES:
        raise ValueError(f"decoder {dec.name!r}: family {dec.family!r}; valid: {', '.join(FAMILIES)}")
    REGISTRY[dec.name] = dec
    return dec


def get_decoder(name: str) -> Decoder:
    if name not in REGISTRY:
        raise KeyError(f"unknown decoder {name!r}; valid: {', '.join(sorted(REGISTRY))}")
    return REGISTRY[name]
