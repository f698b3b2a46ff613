"""Where Jacobi decoding spends its passes: for each checkpoint, on the validation observations of its training data,
the pass after which each token position stops changing, averaged per action dimension and per chunk step, and the
share of chunks by pass count. A diagnostic for students that stall above a pass count (which tokens hold them).

    python -m experiments.probes.convergence_by_position --suite libero_long \
        --data data/libero_long_demos_v5.hdf5,data/libero_long_dart_v5.hdf5 \
        --out results/libero_long/convergence_by_position.json teacher_objects student_objects_w003 PATH ...

The validation demonstrations are those recorded in the first checkpoint's record (its `val_demos`, or its
teacher's); every 4th validation observation is used, as training.distill's validation passes do.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from decoders.jacobi import decode_jacobi
from models.checkpoint import checkpoint_path, load_checkpoint
from training.data import build_samples
from suites.demos import load_demos
from training.distill import _prefix_batch, split_samples


@torch.no_grad()
def settle_passes(model, data: dict, idx: np.ndarray, batch: int = 256, seed: int = 0):
    """-> (passes per chunk (N,), settle pass per token (N, n)): the pass after which the token never changes."""
    passes, settle = [], []
    for s in range(0, len(idx), batch):
        r = decode_jacobi(model, model.prefill(_prefix_batch(data, idx[s:s + batch])), model.tokens_per_chunk,
                          seed=seed + s)
        rows = r.trajectory                                     # (b, passes + 1, n): row 0 is the initial guess
        changed = rows[:, 1:] != rows[:, :-1]                   # (b, P, n): pass p changed the token
        p = torch.arange(1, rows.shape[1]).view(1, -1, 1)
        settle.append((changed * p).amax(1))                    # 0 = the initial guess was already final
        passes.append(r.forward_passes)
    return torch.cat(passes).numpy(), torch.cat(settle).numpy()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--data", required=True, help="comma-separated demonstration files")
    ap.add_argument("--out", required=True)
    ap.add_argument("models", nargs="+", help="checkpoint folders or names shipped for the suite")
    a = ap.parse_args(argv)
    torch.set_num_threads(2)
    paths = [checkpoint_path(a.suite, m) for m in a.models]
    first, _, itok, cfg = load_checkpoint(paths[0], suite=a.suite)
    rec = cfg["record"]
    if "val_demos" not in rec:
        rec = load_checkpoint(rec["teacher"])[3]["record"]
    obs_keys = tuple(rec["hyper"]["obs_keys"])
    data = build_samples(load_demos(a.data), first.cfg.chunk, itok, obs_keys)
    idx = split_samples(data, rec)[1]
    out = {"suite": a.suite, "data": a.data, "n_observations": int(len(idx)), "models": {}}
    for path in paths:
        model = load_checkpoint(path, suite=a.suite)[0].eval()
        passes, settle = settle_passes(model, data, idx)
        A, T = model.cfg.action_dim, model.cfg.chunk
        by_pos = settle.reshape(len(settle), T, A)               # tokens are step-major
        counts = np.bincount(passes, minlength=model.tokens_per_chunk + 2)
        out["models"][str(path)] = {
            "mean_passes": float(passes.mean()),
            "share_by_passes": {int(k): round(float(c) / len(passes), 4) for k, c in enumerate(counts) if c},
            "mean_settle_pass_by_dim": [round(float(v), 3) for v in by_pos.mean((0, 1))],
            "mean_settle_pass_by_step": [round(float(v), 3) for v in by_pos.mean((0, 2))],
            "last_settling_dim_share": [round(float(v), 4) for v in
                                        np.bincount(by_pos.max(1).argmax(1), minlength=A) / len(passes)],
        }
        print(path, json.dumps(out["models"][str(path)]))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
