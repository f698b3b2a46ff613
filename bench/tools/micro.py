"""Decoder micro-benchmark: python -m bench.tools.micro [--checkpoint PATH | --size 3m | --hf llama --size 1b |
--hf-vlm llava --size openvla] [--chunk 4]

`--hf FAMILY` benchmarks a `transformers` LM of that family with random weights (models/hf.py sizes: tiny, small,
100m, 1b); `--hf-vlm FAMILY` a `transformers` vision-language model (models/hf_vlm.py: llava, paligemma, qwen2_vl,
qwen2_5_vl, smolvlm, idefics3; sizes tiny, 1b, and openvla, OpenVLA-7B's shape, llava on a GPU only), whose prefix is
the instruction, the family's image block from a random camera frame and a separator; every call then includes the
image processor and the vision tower. `--device cuda --dtype bfloat16` on a GPU (every timing is synchronised).

For one model and a fixed set of prefixes it prints, per decoder, forward passes per chunk, tokens/s (median, min,
max over calls after explicit warm-up; no call dropped) and speedup vs AR; the cost t_T of a T-token block forward
on the prefix cache relative to a 1-token forward, T = 1..n, and the ideal speedup of a decoder that needs one block
pass, (n-1)·t_1 / t_(n-1); the cost of each AR step (does the cache work?); the share of decode time spent
outside the model's forward calls (the decode loop's own overhead); and, on a model with camera tokens, what its
prefill is made of and what token reuse's prefills cost (after an unchanged frame, and in the exact mode after a
changed one).
"""
from __future__ import annotations

import argparse
import json
import statistics as st
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bench.validate import check_micro
from common.cli import Parser, Refused, command, int_at_least, number_in, refusing
from common.provenance import environment, footer
from decoders import get_decoder
from models.checkpoint import load_checkpoint
from models.device import add_device_args, check_device, sync
from models.hf import random_hf_model
from models.hf_vlm import random_vlm_model
from models.synthetic import random_model, random_prefix


class TimedModel:
    """Wraps a TokenModel and sums the wall time of its forward calls (to measure the decode loop's overhead)."""

    def __init__(self, model):
        self.model, self.forward_s, self.calls = model, 0.0, 0

    def __getattr__(self, name):
        return getattr(self.model, name)

    def forward(self, tokens, state, start):
        t = time.perf_counter()
        out = self.model.forward(tokens, state, start)
        sync(tokens.device)
        self.forward_s += time.perf_counter() - t
        self.calls += 1
        return out


def parse_method(spec: str) -> tuple[str, str, dict]:
    """'early_exit:sigma=8' or 'early_exit:8' or 'fastv:k=2,ratio=0.5' -> (label, decoder, options)."""
    name, _, rest = spec.partition(":")
    opts = {}
    for part in filter(None, rest.split(",")):
        k, eq, v = part.partition("=")
        if not eq:
            k, v = "sigma", k
        opts[k] = int(v) if v.lstrip("-").isdigit() else (float(v) if v.replace(".", "", 1).isdigit() else v)
    return spec, name, opts


def block_costs(model, prefix, n: int, repeats: int) -> list[float]:
    """Median seconds of a T-token forward on top of the prefix cache, T = 1..n."""
    _, cache = model.prefill(prefix)
    start = cache.length
    dev = prefix["instruction"].device
    tok = torch.zeros(prefix["instruction"].shape[0], n, dtype=torch.long, device=dev)
    out = []
    for T in range(1, n + 1):
        ts = []
        for _ in range(repeats + 2):
            sync(dev)
            t = time.perf_counter()
            model.forward(tok[:, :T], cache, start)
            sync(dev)
            ts.append(time.perf_counter() - t)
        out.append(st.median(ts[2:]))
    return out


def ar_step_costs(model, prefix, n: int, repeats: int) -> list[float]:
    """Median seconds of AR step i (a 1-token forward at cache length prefix+i), i = 0..n-2."""
    per = [[] for _ in range(n - 1)]
    dev = prefix["instruction"].device
    for r in range(repeats + 2):
        _, cache = model.prefill(prefix)
        start, tok = cache.length, torch.zeros(prefix["instruction"].shape[0], 1, dtype=torch.long, device=dev)
        for i in range(n - 1):
            sync(dev)
            t = time.perf_counter()
            model.forward(tok, cache, start + i)
            sync(dev)
            if r >= 2:
                per[i].append(time.perf_counter() - t)
    return [st.median(p) for p in per]


def _median_s(fn, repeats: int, dev) -> float:
    ts = []
    for _ in range(repeats + 2):               # 2 warm-up calls, not timed
        sync(dev)
        t = time.perf_counter()
        fn()
        sync(dev)
        ts.append(time.perf_counter() - t)
    return st.median(ts[2:])


def prefix_costs(model, prefix, repeats: int) -> dict | None:
    """Median seconds of what a prefill is made of, on a model with camera tokens and prefill_reuse (token reuse):
    the prefix embeddings alone (a VLM: image processor + vision tower), the full prefill, and the prefills token
    reuse makes after an unchanged frame (only the positions after the camera through the LM) and in its exact mode
    after a changed one (every position after the instruction and the block's opening tokens). None elsewhere."""
    try:
        cams = getattr(model, "cameras", None)
    except ValueError:                         # a model that refuses token reuse (PaliGemma's bidirectional prefix)
        return None
    if not cams or not hasattr(model, "prefill_reuse"):
        return None
    dev, P = prefix["instruction"].device, model.cfg.prefix_len
    fixed = getattr(model, "fixed_prefix", model.cfg.instr_len)
    keep = torch.zeros(P, dtype=torch.bool)
    keep[:fixed] = True
    for pos in cams.values():
        keep[pos] = True
    _, ref = model.prefill(prefix)
    with torch.no_grad():
        out = {"embed_s": _median_s(lambda: model.embed_prefix(prefix), repeats, dev),
               "prefill_s": _median_s(lambda: model.prefill(prefix), repeats, dev)}
        for name, rows in (("reuse_unchanged_s", torch.nonzero(~keep).flatten()),
                           ("reuse_changed_exact_s", torch.arange(fixed, P))):
            out[name] = _median_s(lambda rows=rows: model.prefill_reuse(prefix, ref, rows), repeats, dev)
            out[name.replace("_s", "_rows")] = len(rows)
    out["prefix_len"] = P
    return out


def run_methods(model, prefixes, methods, warmup: int, repeats: int):
    n = model.tokens_per_chunk
    rows, ar_tokens = [], None
    for label, name, opts in methods:
        dec = get_decoder(name)
        dec.resolve(model.model if isinstance(model, TimedModel) else model, **opts)
        for w in range(warmup):
            dec.run(model, prefixes[w % len(prefixes)], **opts)
        lat, passes, fwd_share, toks = [], [], [], []
        dev = prefixes[0]["instruction"].device
        for _ in range(repeats):
            for i, pre in enumerate(prefixes):
                model.forward_s = 0.0
                sync(dev)                          # nothing queued from the last call runs on this one's clock
                t = time.perf_counter()
                res, pre_s, dec_s = dec.run(model, pre, **({"seed": i} if dec.iterative else {}), **opts)
                lat.append(time.perf_counter() - t)
                passes.append(float(res.forward_passes.float().mean()))
                fwd_share.append(model.forward_s / dec_s)
                toks.append(res.tokens)
        B = prefixes[0]["instruction"].shape[0]
        tps = [n * B / x for x in lat]
        row = {"method": label, "passes_mean": float(np.mean(passes)), "passes_max": float(np.max(passes)),
               "tok_s_median": st.median(tps), "tok_s_min": min(tps), "tok_s_max": max(tps),
               "tok_s_mean": float(np.mean(tps)), "latency_ms_median": 1e3 * st.median(lat),
               "loop_overhead": 1.0 - float(np.mean(fwd_share)), "calls": len(lat)}
        if name == "ar" and not opts:
            ar_tokens = toks
        if ar_tokens is not None:
            row["agreement_ar"] = float(np.mean([(a == b).float().mean() for a, b in zip(toks, ar_tokens)]))
        rows.append(row)
    ar_tps = next(r["tok_s_median"] for r in rows if r["method"] == "ar")
    for r in rows:
        r["speedup"] = r["tok_s_median"] / ar_tps
    return rows


def format_report(rows, blocks, steps, n, info, costs: dict | None = None) -> str:
    t1 = blocks[0]
    ideal = (n - 1) * t1 / blocks[n - 2]
    lines = ["| method | passes/chunk (mean, max) | tok/s median | min | max | speedup vs ar | agreement ar | "
             "loop overhead |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['passes_mean']:.2f}, {r['passes_max']:.0f} | {_rate(r['tok_s_median'])} | "
                     f"{_rate(r['tok_s_min'])} | {_rate(r['tok_s_max'])} | {r['speedup']:.2f}x | "
                     f"{r.get('agreement_ar', float('nan')):.3f} | {100 * r['loop_overhead']:.1f}% |")
    lines += ["", "Block forward cost on the prefix cache, t_T / t_1 (t_1 = %.3f ms):" % (1e3 * t1), "",
              "| T | " + " | ".join(str(T) for T in range(1, n + 1)) + " |",
              "|---|" + "---|" * n,
              "| t_T/t_1 | " + " | ".join(f"{b / t1:.2f}" for b in blocks) + " |", "",
              f"Ideal speedup of a one-pass decoder, (n-1)*t_1/t_(n-1): {ideal:.2f}x (n = {n}).",
              f"AR step cost: first {1e3 * steps[0]:.3f} ms, last (step {n - 1}) {1e3 * steps[-1]:.3f} ms, "
              f"ratio {steps[-1] / steps[0]:.2f} (a working cache keeps this near 1; without one, step i re-runs "
              "the whole prefix).", "", *_cost_lines(costs),
              "tokens/s = batch x n action tokens / wall time of prefill + decode, median/min/max over all timed "
              "calls after explicit warm-up (none dropped); passes = forward passes after prefill (AR n-1, the first "
              "token comes from the prefill logits; Jacobi includes the confirming pass); loop overhead = share of "
              "decode time outside the model's forward calls.", footer(info)]
    return "\n".join(lines)


def _rate(x: float) -> str:
    """tok/s to the unit from 100 (as before), with decimals below (a 1 B model on a CPU: 2.16, not 2)."""
    return f"{x:.0f}" if x >= 100 else f"{x:.1f}" if x >= 10 else f"{x:.2f}"


def _cost_lines(c: dict | None) -> list[str]:
    if c is None:
        return []
    ms = {k: f"{1e3 * v:.2f} ms" for k, v in c.items() if k.endswith("_s")}
    return [f"Prefill of {c['prefix_len']} positions: {ms['prefill_s']}, of which the prefix embeddings (a VLM: image "
            f"processor + vision tower) {ms['embed_s']}. Token reuse's prefill (prefill_reuse) after an unchanged "
            "frame "
            f"({c['reuse_unchanged_rows']} positions through the LM): {ms['reuse_unchanged_s']} "
            f"(speedup {c['prefill_s'] / c['reuse_unchanged_s']:.2f}x); in the exact mode after a changed frame "
            f"({c['reuse_changed_exact_rows']} positions): {ms['reuse_changed_exact_s']} "
            f"(speedup {c['prefill_s'] / c['reuse_changed_exact_s']:.2f}x).", ""]


@command
def main(argv=None):
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="a checkpoint folder; default: random weights of --size")
    ap.add_argument("--size", help="model size (default 3m; with --hf / --hf-vlm, tiny)")
    ap.add_argument("--hf", metavar="FAMILY", help="a `transformers` LM of this family (llama, qwen2, gpt2) with "
                                                    "random weights of --size (tiny, small, 100m, 1b)")
    ap.add_argument("--hf-vlm", metavar="FAMILY", help="a `transformers` VLM of this family (llava, paligemma, "
                    "qwen2_vl, qwen2_5_vl, smolvlm, idefics3) with random weights of --size (tiny, 1b, openvla)")
    ap.add_argument("--attn", default="sdpa", help="--hf / --hf-vlm attention: sdpa | eager (eager: FastV can run)")
    ap.add_argument("--perception-tokens", type=int_at_least(1), default=8,
                    help="--hf: perception tokens in the prefix (OpenVLA's shape: 256 image patches)")
    ap.add_argument("--block-repeats", type=int_at_least(1), default=30, help="timed repeats of each block / AR-step cost")
    ap.add_argument("--weight-std", type=number_in(0, lo_open=True), default=0.02)
    ap.add_argument("--chunk", type=int_at_least(1), default=4)
    ap.add_argument("--action-dim", type=int_at_least(1), default=7)
    ap.add_argument("--batch", type=int_at_least(1), default=1)
    ap.add_argument("--prefixes", type=int_at_least(1), default=20)
    ap.add_argument("--warmup", type=int_at_least(0), default=5)
    ap.add_argument("--repeats", type=int_at_least(1), default=3)
    ap.add_argument("--threads", type=int_at_least(1), default=1)
    ap.add_argument("--methods", help="comma-separated methods (default: ar, jacobi, jacobi:init=zeros, "
                                      "early_exit:sigma=16/8/4, fastv:k=2,ratio=0.5; no fastv on --hf without eager)")
    ap.add_argument("--out", help="write the report (Markdown) and the figures (JSON) here")
    add_device_args(ap)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    given = [f for f, v in (("--checkpoint", a.checkpoint), ("--hf", a.hf), ("--hf-vlm", a.hf_vlm)) if v]
    if len(given) > 1:
        raise Refused(f"{' and '.join(given)} name two models", "one of --checkpoint, --hf, --hf-vlm")
    a.size = a.size or ("tiny" if a.hf or a.hf_vlm else "3m")
    with refusing():
        device, dtype = check_device(a.device, a.dtype)
    with refusing("--checkpoint: " if a.checkpoint else "--size: "):
        model = _model(a, device, dtype).to(device, dtype).eval()
    methods = [parse_method(s) for s in _split_methods(a.methods or _default_methods(model))]
    check_micro(model, methods, a.out)             # before any timing: a bad method fails now, not after the others
    with refusing():
        for _, name, opts in methods:
            if name == "fastv" and getattr(model, "is_hf", False):
                model._check_fastv(opts.get("k", 2))
    prefixes = [{k: v.to(device) for k, v in random_prefix(model.cfg, a.batch, seed=i).items()}
                for i in range(a.prefixes)]
    n = model.tokens_per_chunk
    info = environment(device=a.device)
    label = a.checkpoint or (f"hf {a.hf} {a.size} ({a.attn})" if a.hf else
                             f"hf-vlm {a.hf_vlm} {a.size} ({a.attn}, random weights)" if a.hf_vlm else a.size)
    print(f"model: {label} ({model.n_params() / 1e6:.2f} M parameters), n = {n}, batch {a.batch}, prefix "
          f"{model.cfg.prefix_len} tokens, {a.prefixes} prefixes x {a.repeats} repeats, warm-up {a.warmup}; "
          f"{info['device']}, {a.dtype}, torch threads {torch.get_num_threads()}")
    timed = TimedModel(model)
    rows = run_methods(timed, prefixes, methods, a.warmup, a.repeats)
    blocks = block_costs(model, prefixes[0], n, repeats=a.block_repeats)
    steps = ar_step_costs(model, prefixes[0], n, repeats=a.block_repeats)
    costs = prefix_costs(model, prefixes[0], repeats=a.block_repeats)
    report = format_report(rows, blocks, steps, n, info, costs)
    print(report)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "micro.md").write_text(report + "\n")
        (out / "micro.json").write_text(json.dumps({"config": vars(a), "n": n, "params": model.n_params(),
                                                    "methods": rows, "block_costs_s": blocks,
                                                    "ar_step_costs_s": steps, "prefix_costs": costs,
                                                    "environment": info}, indent=2))
    return 0


def _model(a, device, dtype):
    if a.checkpoint:
        return load_checkpoint(a.checkpoint, attn=a.attn if a.attn != "sdpa" else None)[0]
    if a.hf_vlm:                                   # built on the device in its dtype: a 7 B model skips CPU memory
        return random_vlm_model(a.hf_vlm, a.size, attn=a.attn, chunk=a.chunk, action_dim=a.action_dim,
                                device=device, dtype=dtype)
    if a.hf:
        return random_hf_model(a.hf, a.size, attn=a.attn, weight_std=None, chunk=a.chunk, action_dim=a.action_dim,
                               state_tokens=a.perception_tokens)
    return random_model(a.size, a.weight_std, chunk=a.chunk, action_dim=a.action_dim)


def _default_methods(model) -> str:
    ms = "ar,jacobi,jacobi:init=zeros,early_exit:sigma=16,early_exit:sigma=8,early_exit:sigma=4"
    hf_sdpa = getattr(model, "is_hf", False) and model.lm.config._attn_implementation != "eager"
    return ms if hf_sdpa else ms + ",fastv:k=2,ratio=0.5"       # FastV needs eager attention on an HF model


def _split_methods(s: str) -> list[str]:
    """Split 'ar,fastv:k=2,ratio=0.5,jacobi' at commas that start a new method (a name, not key=value)."""
    out = []
    for part in s.split(","):
        if out and "=" in part and ":" not in part:
            out[-1] += "," + part
        else:
            out.append(part)
    return out


if __name__ == "__main__":
    sys.exit(main())
