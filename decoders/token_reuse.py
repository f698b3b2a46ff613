"""Token reuse (VLA-Cache's idea): greedy AR on a prefix whose camera tokens, where their patch barely changed since
the call that computed them, keep that call's keys and values instead of running through the layers again.

At each call the policy passes `carry` (one dict per batch row, kept per episode). A camera token is *unchanged* when
the mean absolute difference of its patch's pixels (0-255) from its reference patch is at most `threshold`; its
reference is the patch its keys and values were last computed on, not the previous frame, so a slow drift is caught
once it adds up to the threshold. Unchanged tokens are reused; every other prefix position (changed patches, state
and object tokens, proprioception) runs through the layers (TokenModel.prefill_reuse) and gets a new reference. With
`exact=True` only the unchanged tokens before the first recomputed one are reused: under causal attention nothing
before the first changed input can differ, so the chunk is AR's; otherwise a reused token's keys and values were
computed on the earlier inputs before it, an approximation whose cost the benchmark measures (agreement with AR on
the same prefix, success). A batch reuses the tokens unchanged in every row. The instruction's positions are reused
while the instruction stays the same (a new one, or the first call of an episode, runs the full prefill).

Optional model capabilities it needs: `cameras` (observation key -> prefix positions), `patch`, `prefill_reuse`, and
`stack` when a batch holds several episodes. A VLM (models/hf_vlm.py) adds two facts: `global_cameras` (its vision
transformer attends over the whole frame, so every camera token's input changes with any patch: the exact mode then
recomputes the whole camera when one patch changed) and `fixed_prefix` (the prefix positions that depend on the
instruction alone, reused like it: the text tokens that open its image block; default the instruction's).
"""
from __future__ import annotations

import torch

from .ar import decode_ar
from .base import Decoder, Option, register


def patch_change(frame: torch.Tensor, reference: torch.Tensor, patch: int) -> torch.Tensor:
    """(B, H, W, 3) uint8 frames -> (B, (H / patch) * (W / patch)) mean absolute pixel difference per patch, row-major
    as the camera's tokens."""
    B, H, W, _ = frame.shape
    d = (frame.to(torch.int16) - reference.to(torch.int16)).abs().float()
    return d.view(B, H // patch, patch, W // patch, patch, 3).mean((2, 4, 5)).flatten(1)


def _renew(reference: torch.Tensor, frame: torch.Tensor, changed: torch.Tensor, patch: int) -> torch.Tensor:
    """The reference frames after a call: the current pixels where the patch was recomputed (changed: (n,) bool)."""
    B, H, W, _ = frame.shape
    m = changed.view(H // patch, W // patch).repeat_interleave(patch, 0).repeat_interleave(patch, 1)
    return torch.where(m[None, :, :, None], frame, reference)


def prefill_token_reuse(model, prefix, threshold: float = 0.0, exact: bool = False, carry=None, **_):
    if carry is None:
        raise ValueError("token_reuse keeps each episode's keys and values between calls: run it through a policy "
                         "(bench.execution.policy.TokenPolicy passes carry=), not as a one-off decode")
    cams = model.cameras
    B, P = prefix["instruction"].shape[0], model.cfg.prefix_len
    if len(carry) != B:
        raise ValueError(f"carry holds {len(carry)} episodes, the prefix {B} batch rows")
    first = any("cache" not in c or not torch.equal(c["instruction"], prefix["instruction"][i:i + 1])
                for i, c in enumerate(carry))
    if first:
        logits, cache = model.prefill(prefix)
        refs, reused = {k: prefix[k].clone() for k in cams}, 0
    else:
        keep, fixed = torch.zeros(P, dtype=torch.bool), getattr(model, "fixed_prefix", model.cfg.instr_len)
        keep[:fixed] = True
        refs, changed = {}, {}
        for key, pos in cams.items():
            old = torch.cat([c["frames"][key] for c in carry])
            changed[key] = (patch_change(prefix[key], old, model.patch) > threshold).any(0).cpu()
            if exact and getattr(model, "global_cameras", False):
                changed[key] |= changed[key].any()       # any changed patch reaches every token of its camera
            keep[pos] = ~changed[key]
            refs[key] = old
        if exact:                                            # only what precedes the first recomputed position
            keep &= keep.long().cumprod(0).bool()
        for key, pos in cams.items():                        # recomputed tokens get the current patch as reference
            refs[key] = _renew(refs[key], prefix[key], ~keep[pos].to(refs[key].device), model.patch)
        reference = carry[0]["cache"] if B == 1 else model.stack([c["cache"] for c in carry])
        logits, cache = model.prefill_reuse(prefix, reference, torch.nonzero(~keep).flatten())
        reused = int(keep[fixed:].sum())
    for i, c in enumerate(carry):
        c.update(cache=cache if B == 1 else model.select(cache, torch.tensor([i], device=logits.device)),
                 frames={k: v[i:i + 1] for k, v in refs.items()}, instruction=prefix["instruction"][i:i + 1],
                 reused=reused)
    return logits, cache


def _has_cameras(model) -> bool:
    return model is None or bool(getattr(model, "cameras", None)) and hasattr(model, "prefill_reuse")


TOKEN_REUSE = register(Decoder(
    "token_reuse", lambda model, pre, n, **o: decode_ar(model, pre, n), prefill=prefill_token_reuse, carries=True,
    options={"threshold": Option(float, 0.0, lambda v, m: v >= 0 and _has_cameras(m),
                                 "a float >= 0 (mean absolute pixel change per patch, 0-255), on a model with camera "
                                 "tokens and prefill_reuse (models/transformer.py)",
                                 "a patch at most this far from its reference reuses its keys and values"),
             "exact": Option(bool, False, None, "true or false",
                             "reuse only the unchanged tokens before the first recomputed one (AR's chunk exactly)")},
    family="token reuse",
    help="AR on a prefix whose unchanged camera tokens reuse the previous call's keys and values (VLA-Cache's idea)"))
