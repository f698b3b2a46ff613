"""Exactness of every decoder on `transformers` LMs, counted:  python -m bench.tools.hf_check [--dtypes float64,float32]

On random-weight LMs of each family (built from configs, nothing downloaded) and random prefixes, per dtype and batch:
- AR (ours) against `model.generate(do_sample=False)` restricted to the 256 action ids by a logits processor (action
  space "bins"), and against plain `generate` over the whole vocabulary (action space "vocab", OpenVLA's decoding);
  a VLM (`--vlm-families`, models/hf_vlm.py) generates from its own inputs: input ids with the image placeholders
  and its processor's pixel values, so its vision tower and positions are the family's own, not ours;
- Jacobi against AR, and early exit's passes against sigma. `--families ours` adds our own transformer
  (models/synthetic.py, size tiny), which has no `generate`: its generate columns read "-".
Differing tokens are counted, never hidden: in float64 every count must be 0 (tests/test_hf.py asserts it); in
float32 / bfloat16 a 1-token and a k-token forward may argmax differently where two logits nearly tie (numerics).
"""
from __future__ import annotations

import argparse
import time

import torch

from common.cli import Parser, Refused, command, int_at_least, number_in, refusing
from common.provenance import environment, footer
from decoders import get_decoder
from models.device import check_device
from models.hf import ACTION_SPACES, FAMILIES, SIZES, random_hf_model
from models.hf_vlm import FAMILIES as VLM_FAMILIES
from models.hf_vlm import SIZES as VLM_SIZES
from models.hf_vlm import random_vlm_model
from models.synthetic import random_model, random_prefix

FLOAT64 = {"float64": torch.float64}


def restrict_to(ids_from: int, ids_to: int):
    """A LogitsProcessor keeping only vocabulary ids ids_from..ids_to-1 (the action ids)."""
    from transformers import LogitsProcessor  # the optional [hf] extra: imported only where it is used

    class OnlyActionIds(LogitsProcessor):
        def __call__(self, input_ids, scores):
            out = torch.full_like(scores, float("-inf"))
            out[:, ids_from:ids_to] = scores[:, ids_from:ids_to]
            return out
    return OnlyActionIds()


@torch.no_grad()
def generate_tokens(model, prefix: dict, n: int) -> torch.Tensor:
    """Greedy `generate` on the prefix embeddings (a VLM: on its own inputs), in the model's token space (bins, or ids
    for "vocab")."""
    from transformers import LogitsProcessorList  # the optional [hf] extra: imported only where it is used
    if hasattr(model, "generate_inputs"):
        inputs = model.generate_inputs(prefix)
    else:
        x = model.embed_prefix(prefix)
        inputs = {"inputs_embeds": x, "attention_mask": torch.ones(x.shape[:2], dtype=torch.long, device=x.device)}
    procs = LogitsProcessorList([restrict_to(model.V - 256, model.V)] if model.action_space == "bins" else [])
    ids = model.lm.generate(**inputs, max_new_tokens=n, min_new_tokens=n, do_sample=False, logits_processor=procs,
                            eos_token_id=None, pad_token_id=0)[:, -n:]   # input ids given: the prompt comes back too
    return model.V - 1 - ids if model.action_space == "bins" else ids


def compare(model, prefixes: list[dict], sigmas=(1, 2, 3)) -> dict:
    """Counts over `prefixes` (each a batch): tokens where AR differs from generate and Jacobi from AR, chunks with
    any difference, the most Jacobi passes, and early-exit calls that ran more than sigma passes."""
    n, hf = model.tokens_per_chunk, hasattr(model, "lm")
    c = dict(prefixes=0, tokens=0, ar_vs_generate=0 if hf else None, chunks_ar_vs_generate=0 if hf else None,
             jacobi_vs_ar=0, chunks_jacobi_vs_ar=0, jacobi_max_passes=0, early_exit_over_sigma=0, non_action=0)
    for i, pre in enumerate(prefixes):
        ar, _, _ = get_decoder("ar").run(model, pre)
        ja, _, _ = get_decoder("jacobi").run(model, pre, seed=i)
        B = ar.tokens.shape[0]
        c["prefixes"] += B
        c["tokens"] += ar.tokens.numel()
        if hf:
            gen = generate_tokens(model, pre, n)
            c["ar_vs_generate"] += int((ar.tokens != gen).sum())
            c["chunks_ar_vs_generate"] += int((ar.tokens != gen).any(1).sum())
        c["jacobi_vs_ar"] += int((ja.tokens != ar.tokens).sum())
        c["chunks_jacobi_vs_ar"] += int((ja.tokens != ar.tokens).any(1).sum())
        c["jacobi_max_passes"] = max(c["jacobi_max_passes"], int(ja.forward_passes.max()))
        c["non_action"] += model.to_bins(ar.tokens)[1] if hf else 0
        for s in sigmas:
            ee, _, _ = get_decoder("early_exit").run(model, pre, sigma=s, seed=i)
            c["early_exit_over_sigma"] += int((ee.forward_passes > s).sum())
    return c


def random_prefixes(cfg, batch: int, count: int, seed: int, device="cpu") -> list[dict]:
    return [{k: v.to(device) for k, v in random_prefix(cfg, batch, seed=seed + i).items()} for i in range(count)]


def parse_args(argv):
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", default="llama,gpt2", help="HF causal LM families (models/hf.py), and `ours`")
    ap.add_argument("--vlm-families", default="", help="VLM families (models/hf_vlm.py): " + ", ".join(VLM_FAMILIES))
    ap.add_argument("--attn", default="sdpa", help="sdpa | eager (PaliGemma's prefix-LM mask differs between them)")
    ap.add_argument("--dtypes", default="float64,float32", help="float64, float32, bfloat16, float16")
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--prefixes", type=int_at_least(1), default=120,
                    help="prefix rows per family, dtype and batch size")
    ap.add_argument("--action-spaces", default="bins,vocab")
    ap.add_argument("--chunk", type=int_at_least(1), default=2)
    ap.add_argument("--action-dim", type=int_at_least(1), default=4)
    ap.add_argument("--size", default="tiny")
    ap.add_argument("--vlm-size", default="tiny", help=", ".join(VLM_SIZES))
    ap.add_argument("--weight-std", type=number_in(0, lo_open=True), default=0.1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int_at_least(1), default=1)
    return ap.parse_args(argv)


def check(a) -> tuple[dict, torch.device, list[int]]:
    """The flags' lists, checked before any model is built: -> dtypes by name, the device, the batch sizes."""
    try:
        import transformers  # noqa: F401  (the optional [hf] extra, and slow: loaded only by this check)
    except ImportError:
        raise Refused("bench.tools.hf_check needs the `transformers` package, which is not installed",
                      "pip install -e '.[hf]'") from None
    dtypes = {d: FLOAT64[d] if d in FLOAT64 else check_device(a.device, d)[1] for d in a.dtypes.split(",")}
    device = check_device(a.device, "float32")[0]
    for f in filter(None, a.families.split(",")):
        if f not in (*FAMILIES, "ours"):
            raise Refused(f"--families: unknown family {f!r}", ", ".join((*FAMILIES, "ours")))
    for f in filter(None, a.vlm_families.split(",")):
        if f not in VLM_FAMILIES:
            raise Refused(f"--vlm-families: unknown family {f!r}", ", ".join(VLM_FAMILIES))
    if a.attn not in ("sdpa", "eager"):
        raise Refused(f"--attn {a.attn!r}", "sdpa, eager")
    for s in a.action_spaces.split(","):
        if s not in ACTION_SPACES:
            raise Refused(f"--action-spaces: unknown {s!r}", ", ".join(ACTION_SPACES))
    if a.size not in SIZES:
        raise Refused(f"--size {a.size!r} is unknown", ", ".join(SIZES))
    if a.vlm_size not in VLM_SIZES:
        raise Refused(f"--vlm-size {a.vlm_size!r} is unknown", ", ".join(VLM_SIZES))
    batches = [int(b) for b in a.batches.split(",") if b.isdigit() and int(b) > 0]
    if len(batches) != len(a.batches.split(",")):
        raise Refused(f"--batches {a.batches!r}", "comma-separated positive integers, e.g. 1,8")
    return dtypes, device, batches


@command
def main(argv=None) -> int:
    a = parse_args(argv)
    with refusing():
        dtypes, device, batches = check(a)
    torch.set_num_threads(a.threads)
    rows = []
    t0 = time.perf_counter()
    shape = dict(weight_std=a.weight_std, chunk=a.chunk, action_dim=a.action_dim)
    builds = [(f, lambda f=f: random_model("tiny", **shape) if f == "ours" else
               random_hf_model(f, a.size, attn=a.attn, **shape)) for f in filter(None, a.families.split(","))]
    builds += [(f, lambda f=f: random_vlm_model(f, a.vlm_size, attn=a.attn, device=device, **shape))
               for f in filter(None, a.vlm_families.split(","))]
    for fam, build in builds:
        for dname, dt in dtypes.items():
            model = build().to(device, dt)
            for space in a.action_spaces.split(",") if hasattr(model, "lm") else ["bins"]:
                model.action_space = space
                for B in batches:
                    pre = random_prefixes(model.cfg, B, max(1, a.prefixes // B), seed=1000 * B, device=device)
                    rows.append({"family": fam, "dtype": dname, "space": space, "batch": B, **compare(model, pre)})
    print("| family | dtype | action space | batch | prefixes | tokens | AR != generate (tokens, chunks) | "
          "Jacobi != AR (tokens, chunks) | Jacobi max passes | early exit > sigma | non-action ids |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        gen = "-" if r["ar_vs_generate"] is None else \
            f"{r['ar_vs_generate']} ({r['ar_vs_generate'] / r['tokens']:.2%}), {r['chunks_ar_vs_generate']}"
        print(f"| {r['family']} | {r['dtype']} | {r['space']} | {r['batch']} | {r['prefixes']} | {r['tokens']} | "
              f"{gen} | "
              f"{r['jacobi_vs_ar']} ({r['jacobi_vs_ar'] / r['tokens']:.2%}), {r['chunks_jacobi_vs_ar']} | "
              f"{r['jacobi_max_passes']} | {r['early_exit_over_sigma']} | {r['non_action']} |")
    n = a.chunk * a.action_dim
    print(f"\nRandom-weight {a.size} LMs (weight std {a.weight_std}, {a.attn} attention), n = {n} tokens per chunk, "
          f"early exit sigma 1, 2, 3; "
          f"{time.perf_counter() - t0:.0f} s. " + footer(environment(device=a.device)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
