"""Speculative decoding (Spec-VLA's, on action chunks): a draft proposes the whole chunk, the target verifies it in
ONE forward over prefix + proposal fused with its prefill, accepts the longest leading run equal to its own argmax
(r = 0) or within r bins of it (Spec-VLA's relaxed acceptance, on action-bin tokens only), keeps its own token at
the first rejection, and goes on from there until every token is committed.

- The draft: `draft=MODEL`, a second model (a checkpoint name or folder, loaded and checked by the driver like the
  method's own; same action tokenizer, chunk and vocabulary), decoding as `one_forward` does: its prefix and a guess
  (`init`: the previous chunk's last step repeated by default) in one fused forward, then up to `draft_passes` - 1
  Jacobi passes of its own (stopping early once a pass changes nothing). `draft=prev` needs no second model: the
  proposal is the guess itself, the previous chunk's last action step repeated (prompt lookup).
- Going on after a rejection: `then=jacobi` iterates the target's Jacobi from the committed prefix (the guess after
  it is the target's own predictions of its last pass, as one_forward goes on from its fused pass; the rest of the
  draft as that guess needed more passes: 4.86 against 4.52 per chunk with the student draft, 5.88 against 5.36 with
  draft=prev, Meta-World, 3 tasks x 1 episode); `then=draft` asks the draft for a new continuation of the committed
  prefix (its draft_passes block passes over the chunk, committed tokens kept) and verifies that.
- Exactness: every committed token is the target's argmax given committed tokens before it (or, for r > 0, a draft
  token within r bins of it), so at r = 0 the output is the target's greedy AR token for token. Each verification
  commits at least one token, so at most n verifications; no confirming pass is needed (a verification that accepts
  everything to the end is its own confirmation).
- Counts, comparable with the other decoders: `forward_passes` = the target's verification passes, the first, fused
  with the prefill, counted as one (as `one_forward` counts its fused pass); without `prefill_block` (an optional
  capability) it is prefill + one block, two calls with the same numbers. A chunk all accepted costs 1 where AR costs
  n - 1. The draft's calls are not in it: `extra` records them per call (`draft_passes`, the fused one counted as
  one; `draft_s`, wall seconds in the draft, inside the call's latency), with `accepted` (guess tokens accepted over
  all verifications) and `accepted_first` (those of the draft's proposal in the first verification).
- Per-episode state (`carry`): the draft's instruction keys and values, computed at an episode's first call (the
  target's are computed at reset, outside the timed call), so the draft's prefill, like the target's, runs only the
  observation tokens.
- Batches: rows commit at their own pace; a pass feeds every active row from the earliest commit point (tokens a row
  already committed are fed again, unchanged, and kept), so each row decodes as it would alone.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from .base import Decoder, DecodeResult, Option, end_token, first_end, register
from .jacobi import INIT_OPTIONS, guess_step, initial_guess

THEN = ("jacobi", "draft")


@dataclass
class Proposal:
    """What the prefill step hands to the decode step besides the target's logits and cache."""
    tokens: torch.Tensor                 # (B, n) the draft's proposal (draft=prev: the guess itself)
    draft: object | None                 # the draft model, None for draft=prev
    cache: object | None                 # the draft's cache (its prefix + its last block)
    guess: torch.Tensor                  # (B, n) the guess the proposal came from (draft=prev, then=draft re-proposes it)
    seconds: float                       # wall time in the draft so far
    passes: torch.Tensor                 # (B,) the draft's forward calls so far (its fused pass counted as one)


def _sync(t: torch.Tensor) -> None:
    if t.is_cuda:                        # draft_s must time work, not kernel launches
        torch.cuda.synchronize(t.device)


def fused_pass(model, prefix: dict, tokens: torch.Tensor):
    """The prefix and tokens[:, :-1] in one forward -> (logits (B, n, V) predicting tokens 0..n-1, cache of the
    prefix + n - 1 tokens): `prefill_block` where the model has it, else prefill + forward (as one_forward)."""
    if hasattr(model, "prefill_block"):
        return model.prefill_block(prefix, tokens[:, :-1])
    first, cache = model.prefill(prefix)
    if tokens.shape[1] == 1:
        return first[:, None], cache
    return torch.cat([first[:, None], model.forward(tokens[:, :-1], cache, cache.length)], 1), cache


def _draft_prefix(draft, prefix: dict, carry) -> dict:
    """The prefix as the draft reads it: the target's cached instruction keys and values replaced by the draft's own,
    kept per episode in `carry` (one dict per batch row); without a carry the draft runs its whole prefix."""
    ikv = prefix.get("instruction_kv")
    if ikv is None:
        return prefix
    out = {k: v for k, v in prefix.items() if k != "instruction_kv"}
    if carry is None or not hasattr(draft, "encode_instruction"):
        return out
    instr = prefix["instruction"]
    have = [c.get("draft_instruction_kv") for c in carry]
    if any(h is None or not torch.equal(h.instruction, instr[i:i + 1]) for i, h in enumerate(have)):
        kv = draft.encode_instruction(instr)
        for i, c in enumerate(carry):
            c["draft_instruction_kv"] = kv if len(carry) == 1 else type(kv)(
                [k[i:i + 1] for k in kv.k], [v[i:i + 1] for v in kv.v], kv.instruction[i:i + 1])
        out["instruction_kv"] = kv
    else:
        out["instruction_kv"] = have[0] if len(have) == 1 else type(have[0])(
            [torch.cat(layer) for layer in zip(*(h.k for h in have))],
            [torch.cat(layer) for layer in zip(*(h.v for h in have))], torch.cat([h.instruction for h in have]))
    return out


def draft_passes_on(draft, cache, guess: torch.Tensor, k: torch.Tensor, passes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Up to `passes` Jacobi passes of the draft over the whole chunk (its cache rolled back to its prefix), the first
    k[b] tokens of row b kept; stops once a pass changes nothing. -> (guess, (b,) passes per row: a row counts them
    up to its first pass that changed nothing, the passes it would have run alone)."""
    pos = torch.arange(guess.shape[1], device=guess.device)
    keep = pos[None] < k[:, None]
    ran = torch.zeros(guess.shape[0], dtype=torch.long)
    moving = torch.ones(guess.shape[0], dtype=torch.bool)
    for _ in range(passes):
        pred = draft.forward(guess[:, :-1], cache, cache.prefix_len).argmax(-1)
        new = torch.where(keep, guess, torch.cat([guess[:, :1], pred], 1))
        ran += moving.long()
        moving &= ~(new == guess).all(1).cpu()
        guess = new
        if not bool(moving.any()):
            break
    return guess, ran


def prefill_speculative(model, prefix, draft="student", init: str = "prev", seed=0, previous=None,
                        draft_passes: int = 1, carry=None, **_):
    """The draft's proposal, then the target's prefill fused with its first verification.
    -> (target logits (B, n, V), target cache, Proposal)."""
    if isinstance(draft, str) and draft != "prev":
        raise ValueError(f"speculative: draft={draft!r} names a model that was not loaded; valid: the loaded model "
                         "in its place (bench.run loads it), or draft=prev")
    instr = prefix["instruction"]
    n = model.tokens_per_chunk
    guess = initial_guess(instr.shape[0], n, model.vocab_size, init, seed, previous,
                          guess_step(model)).to(instr.device)
    t0 = time.perf_counter()
    dcache, dpasses = None, torch.zeros(instr.shape[0], dtype=torch.long)
    if draft == "prev":
        proposal, draft = guess, None
    else:
        if draft.tokens_per_chunk != n or draft.vocab_size != model.vocab_size:
            raise ValueError(f"speculative: the draft decodes {draft.tokens_per_chunk} tokens over {draft.vocab_size} "
                             f"ids, the model {n} over {model.vocab_size}; valid: a draft with the model's chunk and "
                             "vocabulary")
        dlogits, dcache = fused_pass(draft, _draft_prefix(draft, prefix, carry), guess)
        proposal = dlogits.argmax(-1)
        dpasses = torch.ones(proposal.shape[0], dtype=torch.long)
        if draft_passes > 1:
            one = torch.ones(proposal.shape[0], dtype=torch.long, device=proposal.device)
            proposal, more = draft_passes_on(draft, dcache, proposal, one, draft_passes - 1)
            dpasses += more
        _sync(proposal)
    seconds = time.perf_counter() - t0
    logits, cache = fused_pass(model, prefix, proposal)
    return logits, cache, Proposal(proposal, draft, dcache, guess, seconds, dpasses)


def _bins(model, tokens: torch.Tensor):
    """-> (action bins of the tokens, mask of the tokens that are action bins, or None when all are): a model of
    bins (ours; an HF model in its bins space) has only action tokens; one decoding over a whole vocabulary
    (`to_bins` counts non-action ids) has text ids too, which relaxed acceptance must match exactly."""
    to_bins = getattr(model, "to_bins", None)
    if to_bins is None:
        return tokens, None
    bins, non_action = to_bins(tokens)
    if not non_action:
        return bins, None
    return bins, model.bins_to_ids(bins) == tokens


def accepted_mask(model, guess: torch.Tensor, pred: torch.Tensor, r: int) -> torch.Tensor:
    """(b, n) bool: guess tokens the target accepts, equal to its argmax (r = 0) or both action bins within r bins."""
    same = guess == pred
    if r == 0:
        return same
    (gb, ga), (pb, pa) = _bins(model, guess), _bins(model, pred)
    near = (gb - pb).abs() <= r
    if ga is not None or pa is not None:
        near &= (True if ga is None else ga) & (True if pa is None else pa)
    return same | near


def decode_speculative(model, prefilled, n: int, r: int = 0, then: str = "jacobi", draft_passes: int = 1,
                       **_) -> DecodeResult:
    logits, cache, prop = prefilled
    if prop.tokens.shape[1] != n:
        raise ValueError(f"speculative verifies the model's whole chunk ({prop.tokens.shape[1]} tokens), not n = {n}")
    B, dev = prop.tokens.shape[0], prop.tokens.device
    P, pos, end = cache.prefix_len, torch.arange(n, device=dev), end_token(model)
    cur, pred = prop.tokens, logits.argmax(-1)           # the guess and the target's token at every position
    k = torch.zeros(B, dtype=torch.long, device=dev)    # tokens committed per active row
    idx = torch.arange(B, device=dev)                   # the active rows' places in the batch
    state, rows = prop.tokens, [prop.tokens]
    passes = torch.ones(B, dtype=torch.long)
    accepted = torch.zeros(B, dtype=torch.long)
    first = None
    dcache, dseconds = prop.cache, prop.seconds
    dpasses = prop.passes.clone()
    for _ in range(n):                                   # each verification commits >= 1 token
        ok = accepted_mask(model, cur, pred, r) | (pos[None] < k[:, None])
        a = ok.long().cumprod(1).sum(1)                 # leading run accepted (>= k)
        # tokens accepted, the padding after an accepted end token not counted (FAST)
        got = ((a if end is None else torch.minimum(a, first_end(cur, end) + 1)) - k).clamp(min=0).cpu()
        accepted[idx.cpu()] += got
        if first is None:
            first = got.clone()
        # committed: the accepted run, then the target's token at the first rejection; after it, the next guess
        tail = pred
        if then == "draft" and prop.draft is None:
            tail = prop.guess[idx]                       # draft=prev: the lookup's tokens again
        new = torch.where(pos[None] < a[:, None], cur, torch.where(pos[None] == a[:, None], pred, tail))
        k = (a + 1).clamp(max=n)
        state = state.clone()
        state[idx] = new
        rows.append(state)
        done = k == n
        if end is not None:                              # a committed end token ends the chunk (FAST)
            done |= ((new == end) & (pos[None] < k[:, None])).any(1)
        n_done = int(done.sum())
        if n_done == len(k):
            break
        if n_done:                                       # finished rows leave the batch
            keep = (~done).nonzero().squeeze(1)
            idx, k, new = idx[keep], k[keep], new[keep]
            cache = model.select(cache, keep)
            if dcache is not None and then == "draft":
                dcache = prop.draft.select(dcache, keep)
        if then == "draft" and prop.draft is not None:
            t0 = time.perf_counter()
            new, ran = draft_passes_on(prop.draft, dcache, new, k, draft_passes)
            _sync(new)
            dseconds += time.perf_counter() - t0
            dpasses[idx.cpu()] += ran
            state = state.clone()
            state[idx] = new
            rows[-1] = state
        c = int(k.min())                                 # >= 1: feed from the earliest commit point
        out = model.forward(new[:, c - 1:n - 1], cache, P + c - 1).argmax(-1)     # tokens c..n-1
        cur, pred = new, torch.cat([new[:, :c], out], 1)
        passes[idx.cpu()] += 1
    extra = {"accepted": accepted, "accepted_first": first, "draft_passes": dpasses, "draft_s": dseconds}
    return DecodeResult(state, passes, torch.stack(rows, 1), torch.ones(B, dtype=torch.bool), extra=extra)


def _draft_ok(v, model) -> bool:
    if isinstance(v, str):
        return bool(v)
    return model is None or (v.tokens_per_chunk == model.tokens_per_chunk and v.vocab_size == model.vocab_size)


SPECULATIVE = register(Decoder(
    "speculative", decode_speculative,
    {"draft": Option(str, "student", _draft_ok, "a model of the suite (a shipped name or a checkpoint folder) with the "
                     "method's action tokenizer, chunk, vocabulary and inputs, or prev (the previous chunk's last "
                     "step repeated, no second model)", "the draft that proposes each chunk", model=True,
                     words=("prev",)),
     "r": Option(int, 0, lambda v, m: v >= 0 and (v == 0 or m is None or end_token(m) is None),
                 "an integer >= 0 (bins; 0 = exact, the target's greedy AR); 0 on FAST tokens, which are not bins",
                 "relaxed acceptance: a draft action token within r bins of the target's argmax is accepted"),
     "then": Option(str, "jacobi", lambda v, m: v in THEN, "one of " + ", ".join(THEN),
                    "after a rejection: the target's Jacobi from there, or a new continuation from the draft"),
     "draft_passes": Option(int, 1, lambda v, m: v >= 1, "a positive integer (1: the draft's fused pass only)",
                            "the draft's most block passes per proposal, its fused one included"),
     **INIT_OPTIONS, "init": Option(str, "prev", INIT_OPTIONS["init"].check, INIT_OPTIONS["init"].valid,
                                    "the guess the draft starts from (draft=prev: the proposal itself): random, "
                                    "zeros, or the previous chunk's last step repeated")},
    prefill=prefill_speculative, fused=True, iterative=True, carries=True,
    family="speculative",
    help="a draft proposes the chunk, the target verifies it in one forward fused with its prefill and goes on from "
         "the first rejection (Spec-VLA); r = 0 equals AR"))
