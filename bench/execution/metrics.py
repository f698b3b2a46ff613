"""Decoder metrics, computed from any DecodeResult the same way for every decoder (DESIGN.md, metric definitions).

- iterations: forward passes after prefill for one chunk (AR: n-1, since the first token comes from the prefill
  logits; Jacobi: including the confirming pass).
- fixed tokens: positions that reach their final value at a pass when some earlier position is still wrong, and keep
  it to the end (CLLM's stationary tokens). The initial guess (row 0) does not count as reaching a value.
- fixed by input: positions that reach their final value at a pass whose *input* (the previous row) still had an
  earlier position wrong, and keep it: tokens predicted right "even if preceding tokens are incorrect" (the seed's
  Section 5 wording). For converged Jacobi a superset of the fixed tokens above (its correct prefix only grows).
  Unlike them it counts fast-forwarded tokens, and a chunk right after one pass as n-2 (the first token is in place
  from the prefill; less chance matches of the guess), where the count above gives 0.
- fast-forward: tokens gained by the correct prefix beyond one per pass, summed over passes.
- agreement with AR: share of output tokens equal to greedy AR's on the same prefix; action L1 to AR's action.
"""
from __future__ import annotations

import numpy as np
import torch


def _np(x):
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def token_masks(tr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For one trajectory (rows 0..passes, n): per row and position, whether the token equals its final value,
    whether it keeps that value to the end, and whether some earlier position is still wrong in that row."""
    correct = tr == tr[-1]
    kept = np.flip(np.cumprod(np.flip(correct, 0), 0), 0).astype(bool)
    wrong = ~correct
    earlier_wrong = np.cumsum(wrong, axis=1) - wrong > 0
    return correct, kept, earlier_wrong


def _lengths(traj: np.ndarray, lengths) -> np.ndarray:
    return np.full(len(traj), traj.shape[-1]) if lengths is None else _np(lengths)


def fixed_counts(trajectory, passes, lengths=None) -> tuple[np.ndarray, np.ndarray]:
    """(B, R+1, n) trajectory, (B,) passes -> (B,) fixed tokens and (B,) fixed by input; the final value is row
    `passes`. `lengths` (B,): count only positions before each (a variable-length chunk's tokens up to its end)."""
    traj, passes = _np(trajectory), _np(passes)
    same_row, by_input = np.zeros(len(traj), dtype=np.int64), np.zeros(len(traj), dtype=np.int64)
    for b, (tr, p, n) in enumerate(zip(traj, passes, _lengths(traj, lengths))):
        if p == 0:
            continue
        tr = tr[: p + 1, :n]
        _, kept, earlier_wrong = token_masks(tr)
        t_reach = np.argmax(kept[1:], axis=0) + 1                      # first pass from which it stays final
        pos = np.arange(tr.shape[1])
        same_row[b] = int(earlier_wrong[t_reach, pos].sum())
        by_input[b] = int(earlier_wrong[t_reach - 1, pos].sum())        # row t-1 is pass t's input
    return same_row, by_input


def fixed_tokens(trajectory, passes, by_input: bool = False) -> np.ndarray:
    """Fixed-token counts; `by_input`: look for the earlier wrong position in the pass's input row instead."""
    return fixed_counts(trajectory, passes)[int(by_input)]


def correct_prefix(trajectory, passes, lengths=None) -> list[np.ndarray]:
    """Per element, the length of the leading run equal to the final value after each row (within `lengths`)."""
    traj, passes = _np(trajectory), _np(passes)
    res = []
    for tr, p, n in zip(traj, passes, _lengths(traj, lengths)):
        tr = tr[: p + 1, :n]
        correct = tr == tr[-1]
        res.append(np.where(correct.all(1), tr.shape[1], np.argmin(correct, axis=1)))
    return res


def fast_forward(trajectory, passes, lengths=None) -> np.ndarray:
    return np.array([int(np.maximum(np.diff(c) - 1, 0).sum()) for c in correct_prefix(trajectory, passes, lengths)])


def agreement(tokens, ref_tokens) -> np.ndarray:
    return (_np(tokens) == _np(ref_tokens)).mean(axis=1)


def action_l1(actions, ref_actions) -> np.ndarray:
    """Mean absolute difference per batch element, over chunk steps and action dims."""
    a, r = _np(actions), _np(ref_actions)
    return np.abs(a - r).reshape(len(a), -1).mean(axis=1)


def decode_metrics(result) -> dict[str, np.ndarray]:
    """Per batch element: iterations, fixed_tokens, fixed_by_input, fast_forward (zeros where no trajectory was
    recorded). A variable-length chunk's counts cover its tokens up to and including its end token."""
    passes = _np(result.forward_passes)
    if result.trajectory is None:
        zeros = np.zeros_like(passes)
        return {"iterations": passes, "fixed_tokens": zeros, "fixed_by_input": zeros, "fast_forward": zeros}
    fixed, fixed_in = fixed_counts(result.trajectory, passes, result.lengths)
    return {"iterations": passes, "fixed_tokens": fixed, "fixed_by_input": fixed_in,
            "fast_forward": fast_forward(result.trajectory, passes, result.lengths)}
