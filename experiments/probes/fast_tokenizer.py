"""The tokenizer figures of issue 47: bins beside FAST at a few scales and vocabularies, fitted on the training
demonstrations and measured on the held-out ones (the split training.train makes: 10%, seed 0), so the rows are the
shipped checkpoints' own where the settings match (scale 10, vocabulary 1024: fast_teacher).

    python -m experiments.probes.fast_tokenizer [--suite metaworld] [--out results/metaworld/fast_tokenizer.md]
"""
import argparse
import time
from pathlib import Path

import numpy as np

from models.fast import FastTokenizer
from models.tokenizers import ActionTokenizer, InstructionTokenizer
from suites import get_suite
from training.data import load_samples, split_demos
from training.train import SUITE_DEFAULTS

ap = argparse.ArgumentParser()
ap.add_argument("--suite", default="metaworld")
ap.add_argument("--data")
ap.add_argument("--out")
a = ap.parse_args()
suite = get_suite(a.suite)
chunk = SUITE_DEFAULTS[a.suite]["chunk"]
data = a.data or f"data/{a.suite}_demos.hdf5"
samples, n = load_samples(data, chunk, InstructionTokenizer(), ("proprio",))
held = np.isin(samples["demo"], split_demos(n, 0.1, 0))
train, val = samples["actions"][~held], samples["actions"][held]
bins = ActionTokenizer.fit(train.reshape(-1, train.shape[-1]), binary_dims=suite.binary_action_dims)
D = train.shape[-1]
rows = [("bins (256 per dimension and step)", 256, chunk * D, chunk * D, chunk * D, chunk * D,
         np.abs(bins.decode(bins.encode(val)) - val).mean((0, 1)), 0, "")]
for scale in (5.0, 10.0, 20.0):
    for vocab in (256, 1024):
        t0 = time.perf_counter()
        tok = FastTokenizer.fit(train, scale=scale, vocab=vocab, norm=bins)
        fit_s = time.perf_counter() - t0
        ids = tok.encode_chunks(val)
        k = tok.lengths(ids)
        rec, bad = tok.decode_chunks(ids)
        rows.append((f"FAST scale {scale:g}, BPE {vocab}" + (" (fast_teacher's)" if (scale, vocab) == (10, 1024) else ""),
                     tok.vocab_size, k.mean(), np.percentile(k, 5), np.percentile(k, 95), tok.max_tokens,
                     np.abs(rec - val).mean((0, 1)), int(bad.undecodable.sum()), f"{fit_s:.1f}"))
lines = [f"## {a.suite}: action tokenizers on held-out demonstrations ({len(val)} chunks of {chunk} steps x {D} "
         f"dimensions; fitted on {len(train)})", "",
         "| tokenizer | vocabulary (with end) | tokens/chunk mean | p5 | p95 | max (training) | round-trip L1 per "
         "dimension (action units) | undecodable | fit s |", "|---|---|---|---|---|---|---|---|---|"]
for name, v, mean, p5, p95, mx, l1, bad, fit in rows:
    lines.append(f"| {name} | {v} | {mean:.2f} | {p5:.0f} | {p95:.0f} | {mx} | {' / '.join(f'{x:.4f}' for x in l1)} | "
                 f"{bad} | {fit} |")
lines += ["", "FAST tokens per chunk count the end token. Command: `python -m experiments.probes.fast_tokenizer "
          f"--suite {a.suite}` ({data}; 2-core AMD EPYC)."]
text = "\n".join(lines) + "\n"
print(text)
if a.out:
    Path(a.out).write_text(text)
