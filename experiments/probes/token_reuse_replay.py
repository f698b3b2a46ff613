"""Token reuse on real frame sequences, whatever the policy's success: replay held-out demonstrations' frames at the
policy's call cadence (every `chunk` steps) through AR and token_reuse settings, each policy carrying its own state
across the demonstration's calls, and report per setting the camera tokens reused, agreement with AR on the same
prefix (token share and whole chunks), and the median prefill and call times (1 torch thread).

    python -m experiments.probes.token_reuse_replay models/checkpoints/libero_long/teacher_pixels [DEMOS] [OUT.md]
"""
import json
import sys
import time

import h5py
import numpy as np
import torch

from bench.execution.policy import TokenPolicy
from models.checkpoint import load_checkpoint
from suites.demos import load_demos

SETTINGS = [("ar", {}), ("token_reuse", {"exact": True}), ("token_reuse", {"threshold": 0.0}),
            ("token_reuse", {"threshold": 2.0}), ("token_reuse", {"threshold": 8.0})]
ck = sys.argv[1]
n_demos = int(sys.argv[2]) if len(sys.argv) > 2 else 10
torch.set_num_threads(1)
rec = json.load(open(f"{ck}/config.json"))["record"]
model, atok, itok, _ = load_checkpoint(ck)
model.eval()
chunk = model.cfg.chunk
demos = load_demos(rec["data"], obs_keys=["proprio"])
rows = {i: {"reused": [], "agree": [], "chunk_equal": [], "prefill_ms": [], "call_ms": []} for i in range(len(SETTINGS))}
n_tok = model.cfg.n_image_tokens
task = type("Task", (), {})
for i in rec["val_demos"][:n_demos]:
    d = demos[i]
    with h5py.File(d["file"]) as f:
        o = f["data"][d["name"]]["obs"]
        t = np.arange(0, len(d["actions"]), chunk)
        frames = {k: o[k][()][t] for k in ("image", "wrist_image") if k in o}
    task.instruction, task.name = d["instruction"], d["task"]
    pols = [TokenPolicy(model, atok, itok, dec, opts) for dec, opts in SETTINGS]
    for p in pols:
        p.reset(task, 0)
    for j in range(len(t)):
        obs = {"proprio": d["obs"]["proprio"][t[j]], **{k: v[j] for k, v in frames.items()}}
        toks = []
        for s, p in enumerate(pols):
            t0 = time.perf_counter()
            p.act(obs)
            call = time.perf_counter() - t0
            toks.append(p.last["token_ids"])
            if j:                                      # the first call of a demonstration is a full prefill
                r = rows[s]
                r["reused"].append(p.last.get("reused_tokens", 0))
                r["prefill_ms"].append(1e3 * p.last["prefill_s"])
                r["call_ms"].append(1e3 * call)
        if j:
            for s in range(len(pols)):
                rows[s]["agree"].append(float(np.mean(toks[s] == toks[0])))
                rows[s]["chunk_equal"].append(bool(np.array_equal(toks[s], toks[0])))
lines = [f"Token reuse replayed on {n_demos} held-out demonstrations of `{ck}` ({len(rows[0]['agree'])} "
         f"calls after each demonstration's first; calls every {chunk} steps; {n_tok} camera tokens; 1 torch thread)",
         "", "| setting | camera tokens reused (mean) | agreement with AR (tokens) | chunks equal to AR's | "
         "prefill ms (median) | call ms (median) |", "|---|---|---|---|---|---|"]
for s, (dec, opts) in enumerate(SETTINGS):
    r = rows[s]
    name = dec + ("(" + ",".join(f"{k}={v}" for k, v in opts.items()) + ")" if opts else "")
    lines.append(f"| {name} | {np.mean(r['reused']):.1f} / {n_tok} | {np.mean(r['agree']):.3f} | "
                 f"{np.mean(r['chunk_equal']):.3f} | {np.median(r['prefill_ms']):.2f} | {np.median(r['call_ms']):.2f} |")
text = "\n".join(lines)
print(text)
if len(sys.argv) > 3:
    open(sys.argv[3], "w").write(text + "\n")
