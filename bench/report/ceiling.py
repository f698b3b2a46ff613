"""The one-pass ceiling, measured in every run, per model (DESIGN.md, metric definitions):

    ceiling = AR's call time / (prefill + one block pass + per-call overhead)

the most a decoder that needs one forward pass after its prefill can gain over AR on this machine and model.

Where the parts come from:
- prefill, one-token step and block: timed in the worker, by `TokenPolicy.calibrate`, at the start of every episode
  (after the warm-up, outside the episode's clock) on the episode's first observation, with the method's own model
  and prefix path (the instruction's cached keys and values included): medians of 7 repeats, stored in the episode
  rows (`calib_*_s`); the model's figure is the median over its episodes. The block is the n-1 tokens a Jacobi pass
  feeds (the first token comes from the prefill).
- per-call overhead: from the decode records, the median over every call of the model of latency - prefill - decode:
  the work outside the model that every decoder pays (observation encoding, padding, detokenizing). A decoder's own
  loop work (guesses, argmax, comparisons) is inside its decode time and counts against the decoder, not the ceiling.
- AR's call time: that of the run's reference AR row (the one every speedup divides by), as tokens / mean tok/s, so
  that a method's share of the ceiling is its speedup / the ceiling, in the same convention.
A decoder that fuses its first pass into the prefill (one_forward) needs no pass after it and can exceed the ceiling.
The table also gives AR's time modelled from the calibration (prefill + (n-1) steps + overhead) and the ceiling with
it: the calibration runs back to back, the calls after environment steps, so on a loaded machine the two can differ.
"""
from __future__ import annotations

import math

import pandas as pd

from bench.report.cells import cell

CALIB = ("calib_prefill_s", "calib_step_s", "calib_block_s")


def ceiling_table(eps: pd.DataFrame, decs: pd.DataFrame, t: pd.DataFrame) -> pd.DataFrame:
    """One row per model with calibration data: the parts (ms), one pass (ms), AR measured and modelled (ms), ceiling."""
    if not all(c in eps for c in CALIB) or "decode_s" not in decs:
        return pd.DataFrame()
    refs = t[t["reference"]] if "reference" in t else t.iloc[0:0]
    rows = []
    for model in dict.fromkeys(t["model"]):
        e = eps[(eps["model"] == model)].dropna(subset=list(CALIB))
        d = decs[decs["method"].isin(t.loc[t["model"] == model, "method"]) & (decs["tokens"] > 0)]
        if e.empty or d.empty:
            continue
        # AR's call of the model's own action tokens (FAST AR for a FAST model), its mean chunk length
        kind = t.loc[t["model"] == model, "action_tokens"].iloc[0] if "action_tokens" in t else None
        ref = refs[refs["action_tokens"] == kind] if kind is not None and (refs["action_tokens"] == kind).any() \
            else refs
        tokens = ref["tokens_mean"] if "tokens_mean" in ref else ref["tokens"]
        ar_call = float(tokens.iloc[0] / ref["tok_s_mean"].iloc[0]) if len(ref) else math.nan
        prefill, step, block = (float(e[c].median()) for c in CALIB)
        num = d[["latency_s", "prefill_s", "decode_s"]].apply(pd.to_numeric, errors="coerce")
        overhead = float((num["latency_s"] - num["prefill_s"] - num["decode_s"]).median())
        n, n_mean = int(d["tokens"].max()), float(d["tokens"].mean())     # n_mean < n for variable-length chunks
        one_pass = prefill + block + overhead
        ar_modelled = prefill + (n_mean - 1) * step + overhead
        rows.append({"model": model, "n": n, "prefill_ms": 1e3 * prefill, "step_ms": 1e3 * step,
                     "block_ms": 1e3 * block, "overhead_ms": 1e3 * overhead, "one_pass_ms": 1e3 * one_pass,
                     "ar_call_ms": 1e3 * ar_call, "ar_modelled_ms": 1e3 * ar_modelled,
                     "ceiling": ar_call / one_pass if ar_call == ar_call else math.nan,
                     # the same ratio with AR's time modelled from the same calibration: a cross-check that does
                     # not depend on when the AR row's calls ran (a loaded machine's speed drifts within a run)
                     "ceiling_modelled": ar_modelled / one_pass,
                     "episodes_timed": len(e)})
    return pd.DataFrame(rows)


def with_shares(t: pd.DataFrame, ceil: pd.DataFrame) -> pd.DataFrame:
    """Each method row gets its model's ceiling and its speedup as a share of it."""
    t = t.copy()
    by_model = dict(zip(ceil["model"], ceil["ceiling"])) if len(ceil) else {}
    t["ceiling"] = t["model"].map(by_model).astype(float)
    t["ceiling_share"] = t["speedup"] / t["ceiling"]
    return t


def ceiling_markdown(ceil: pd.DataFrame) -> str:
    lines = ["| model | prefill ms | 1-token step ms | block ms (n-1 tokens) | per-call overhead ms | one pass ms | "
             "AR call ms (measured) | AR modelled ms | one-pass ceiling | ceiling, AR modelled |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in ceil.itertuples():    # without an AR row the measured AR call and its ceiling are blank
        ms = [cell(v, ".3f") for v in (r.prefill_ms, r.step_ms, r.block_ms, r.overhead_ms, r.one_pass_ms, r.ar_call_ms,
                                       r.ar_modelled_ms)]
        lines.append(f"| {r.model} | " + " | ".join(ms) + f" | {cell(r.ceiling, '.2f', 'x')} | "
                     f"{cell(r.ceiling_modelled, '.2f', 'x')} |")
    return "\n".join(lines)


def ceiling_meta(ceil: pd.DataFrame, t: pd.DataFrame) -> dict:
    """For meta.json: the ceiling per model and every method's speedups and share of it."""
    cols = ["speedup", "speedup_decode", "ceiling", "ceiling_share", "tok_s_mean", "tok_s_decode_mean", "chunk_hz",
            "hz"]
    clean = lambda v: None if v is None or (isinstance(v, float) and math.isnan(v)) else v  # noqa: E731 (JSON has no NaN)
    return {"models": {r["model"]: {k: clean(v) for k, v in r.items() if k != "model"} for r in ceil.to_dict("records")},
            "methods": {r["method"]: {k: clean(float(r[k])) for k in cols if k in r} for r in t.to_dict("records")}}
