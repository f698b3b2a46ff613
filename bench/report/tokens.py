"""Two tokenizations side by side (python -m bench.report.tokens RUN): per method its action tokens (256 bins per
dimension and step, or FAST's variable-length DCT + BPE tokens, models/fast.py), tokens per chunk (mean and 5th-95th
percentile, the end token included), iterations and forward calls, tok/s with the speedup over AR of the same tokens
(the summary's), action Hz with its ratio to the bin teacher's AR (actions per second compare across tokenizations,
tokens per second do not), success with the paired difference to the bin teacher's AR and to AR of its own tokens
(the same episodes), and the share of calls whose output was malformed (no end token within the maximum; not
decodable, executed as FAST's decoder does: zero coefficients). Writes tokens.md and tokens.csv into the run folder;
bench.run writes them after the summary of every run holding FAST rows."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pandas as pd

from bench.report.cells import cell
from bench.report.paired import paired_difference
from bench.report.summary import method_table


def token_table(eps: pd.DataFrame, decs: pd.DataFrame, order=None) -> pd.DataFrame:
    t = method_table(eps, decs, order)
    d = decs[decs["tokens"].fillna(0) > 0]
    refs = {k: g["method"].iloc[0] for k, g in t[t["reference"]].groupby("action_tokens")}
    bins_ar = refs.get("bins")
    hz_bins = t.set_index("method")["hz"].get(bins_ar, math.nan) if bins_ar else math.nan
    rows = []
    for r in t[t["action_tokens"] != "-"].itertuples():
        calls = d[d["method"] == r.method]
        row = {"method": r.method, "action_tokens": r.action_tokens, "tokens_mean": calls["tokens"].mean(),
               "tokens_p5": calls["tokens"].quantile(0.05), "tokens_p95": calls["tokens"].quantile(0.95),
               "iterations": r.iterations, "forward_calls": r.forward_calls, "tok_s": r.tok_s_mean,
               "speedup": r.speedup, "hz": r.hz, "hz_vs_bins_ar": r.hz / hz_bins, "success": r.success,
               "success_lo": r.success_lo, "success_hi": r.success_hi, "episodes": r.episodes,
               "no_end": calls["no_end"].mean() if "no_end" in calls else math.nan,
               "undecodable": calls["undecodable"].mean() if "undecodable" in calls else math.nan}
        for name, ref in (("vs_bins_ar", bins_ar), ("vs_own_ar", refs.get(r.action_tokens))):
            if ref and ref != r.method:
                p = paired_difference(eps[eps["method"] == ref], eps[eps["method"] == r.method])
                row |= {name: p["difference"], f"{name}_lo": p["lo"], f"{name}_hi": p["hi"],
                        f"{name}_only": f"{p['only_a']}/{p['only_b']}"}
        rows.append(row)
    return pd.DataFrame(rows)


def _paired(r, name: str) -> str:
    v = getattr(r, name, math.nan)
    if v != v:
        return ""
    return f"{v:+.1f} [{getattr(r, name + '_lo'):+.1f}, {getattr(r, name + '_hi'):+.1f}]"


def to_markdown(t: pd.DataFrame) -> str:
    head = ["method", "tokens", "tokens/chunk mean [p5, p95]", "iterations", "forward calls", "tok/s",
            "speedup vs AR (same tokens)", "action Hz", "Hz vs bin AR", "success [95% CI]", "paired vs bin AR",
            "paired vs AR (same tokens)", "no end %", "undecodable %"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in t.itertuples():
        pct = lambda v: "" if v != v else f"{100 * v:.1f}"  # noqa: E731  (NaN: a bin row, nothing to count)
        lines.append("| " + " | ".join([
            r.method, r.action_tokens, f"{r.tokens_mean:.2f} [{r.tokens_p5:.0f}, {r.tokens_p95:.0f}]",
            cell(r.iterations, ".2f"), cell(r.forward_calls, ".2f"), cell(r.tok_s), cell(r.speedup, ".2f", "x"),
            cell(r.hz), cell(r.hz_vs_bins_ar, ".2f", "x"),
            f"{100 * r.success:.1f} [{100 * r.success_lo:.1f}, {100 * r.success_hi:.1f}]",
            _paired(r, "vs_bins_ar"), _paired(r, "vs_own_ar"), pct(r.no_end), pct(r.undecodable)]) + " |")
    return "\n".join(lines)


NOTE = ("Tokens per chunk count the end token; a bin chunk is always action_dim x chunk tokens. Speedup divides tok/s "
        "by AR's of the same tokens (same tokens per chunk for an exact decoder: a latency ratio); action Hz (actions "
        "executed per second of policy latency) compares across tokenizations. Paired differences are success points "
        "of the row minus the reference's over the same episodes, 95% bootstrap interval. No end: the chunk had no end "
        "token within the maximum length (decoded from all its tokens); undecodable: its coefficients were not "
        "chunk x action_dim numbers, executed as zero coefficients (the middle of every range), as FAST's decoder does.")


def write_tokens(out: Path, meta: dict | None = None) -> Path | None:
    """tokens.md for a run holding FAST rows; None (nothing written) otherwise."""
    out = Path(out)
    meta = meta or json.loads((out / "meta.json").read_text())
    eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    if "action_tokens" not in eps or not (eps["action_tokens"] == "fast").any():
        return None
    t = token_table(eps, decs, meta.get("config", {}).get("methods"))
    t.to_csv(out / "tokens.csv", index=False)
    path = out / "tokens.md"
    path.write_text(f"## {meta.get('config', {}).get('suite', '')}: bin and FAST action tokens\n\n{to_markdown(t)}\n\n"
                    f"{NOTE}\n")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("run", help="a run folder (episodes.parquet, decodes.parquet, meta.json)")
    a = ap.parse_args(argv)
    out = Path(a.run)
    path = write_tokens(out)
    if path is None:
        print(f"error: {out} holds no FAST rows — valid: a run with a FAST policy (e.g. --preset fast)")
        return 2
    print(path.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
