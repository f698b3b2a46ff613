"""Success per forward call: what each decoder family reaches with 1, 2 or 4 forward calls per chunk.

Forward calls are counted the same way for every family: every call of a network on the chunk, the prefill
included (a decoder whose first pass rides on the prefill, `Decoder.fused`, counts it once), and a speculative
draft's calls added (`draft_passes`), since a draft model as large as the target costs what the target does. AR
costs n calls; Jacobi its passes + 1; CEED sigma = 1 two; one_forward sigma = 1 and `parallel` one.

    python -m bench.report.calls RUN [RUN ...] [--budgets 1,2,4] [--reference ar@teacher]

Per family and budget: the method of best success among those whose mean calls per chunk lie above the previous
budget and within this one (1: (0, 1], 2: (1, 2], 4: (2, 4]),
with its success [95% interval] and its paired difference against the reference on the same episodes (several runs
of one suite pooled: the same episodes, as a preset run gives). Writes calls.md beside the first run's summary.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from bench.report.frontier import FAMILY_ORDER
from bench.report.paired import paired_difference
from bench.report.summary import wilson
from common.cli import Parser, Refused, command, refusing


def method_calls(decs: pd.DataFrame, eps: pd.DataFrame) -> pd.DataFrame:
    """Per method: decoder, family, mean forward calls per chunk (the decode rows' `forward_calls`), success and
    its interval, episodes."""
    for frame, col in ((decs, "forward_calls"), (eps, "family")):
        if col not in frame:
            raise Refused(f"the run has no {col} column (it predates them)", "a run of this version of bench.run")
    rows = []
    finished = eps[eps["error"].isna()] if "error" in eps else eps
    for method, d in decs[decs["tokens"].fillna(0) > 0].groupby("method", sort=False):
        e = finished[finished["method"] == method]
        first = eps[eps["method"] == method].iloc[0]
        calls = d["forward_calls"].astype(float)
        k, n = int(e["success"].sum()), len(e)
        lo, hi = wilson(k, n) if n else (np.nan, np.nan)
        rows.append({"method": method, "decoder": first["decoder"], "family": first["family"],
                     "calls": float(calls.mean()),
                     "calls_max": float(calls.max()), "success": k / n if n else np.nan, "success_lo": lo,
                     "success_hi": hi, "episodes": n})
    return pd.DataFrame(rows)


def calls_table(t: pd.DataFrame, eps: pd.DataFrame, budgets=(1, 2, 4), reference: str | None = None) -> pd.DataFrame:
    """Per family and budget: the best method whose mean calls per chunk lie above the budget before it and within
    this one (1: (0, 1], 2: (1, 2], 4: (2, 4]), so each column shows what that many calls buy (ties: fewer calls).
    `reference` (default: the AR row) gives the paired difference."""
    ref = reference or next((m for m, d in zip(t["method"], t["decoder"]) if d == "ar"), None)
    out = []
    order = [f for f in FAMILY_ORDER if f in set(t["family"])] + sorted(set(t["family"]) - set(FAMILY_ORDER))
    for fam in order:
        g = t[t["family"] == fam]
        # the last column: the family's best at any count (AR, Jacobi and speculative need more than a few calls)
        for lo, b in [*zip((0, *budgets), budgets), (0, math.inf)]:
            within = g[(g["calls"] > lo + 1e-9) & (g["calls"] <= b + 1e-9)]
            if within.empty:
                out.append({"family": fam, "budget": b, "method": None})
                continue
            best = within.sort_values(["success", "calls"], ascending=[False, True]).iloc[0]
            row = {"family": fam, "budget": b, **best.to_dict()}
            if ref is not None and best["method"] != ref:
                d = paired_difference(eps[eps["method"] == ref], eps[eps["method"] == best["method"]])
                row |= {"diff": d["difference"], "diff_lo": d["lo"], "diff_hi": d["hi"], "reference": ref}
            out.append(row)
    return pd.DataFrame(out)


def calls_markdown(table: pd.DataFrame, methods: pd.DataFrame) -> str:
    budgets = sorted(table["budget"].unique())
    head = "| family | " + " | ".join("any calls" if b == math.inf else f"{lo:g} < calls ≤ {b:g}" if lo
                                     else f"≤ {b:g} call" for lo, b in zip((0, *budgets), budgets)) + " |"
    lines = [head, "|---" * (len(budgets) + 1) + "|"]
    refs = table["reference"].dropna().unique() if "reference" in table else []
    for ref in refs:                                   # the reference's own row, at its own calls
        r = methods[methods["method"] == ref].iloc[0]
        lines.insert(0, f"Reference `{ref}`: {100 * r['success']:.1f}% [{100 * r['success_lo']:.1f}, "
                        f"{100 * r['success_hi']:.1f}] at {r['calls']:.2f} forward calls per chunk, "
                        f"{r['episodes']} episodes; each cell: the family's best at that many calls, its paired "
                        "difference in points [95% CI], the method and its mean calls.\n")
    for fam, g in table.groupby("family", sort=False):
        cells = []
        for b in budgets:
            r = g[g["budget"] == b].iloc[0]
            if r["method"] is None or (isinstance(r["method"], float) and np.isnan(r["method"])):
                cells.append("—")
                continue
            diff = (f"; {r['diff']:+.1f} [{r['diff_lo']:+.1f}, {r['diff_hi']:+.1f}] vs `{r['reference']}`"
                    if "diff" in r and pd.notna(r.get("diff")) else "")
            cells.append(f"{100 * r['success']:.1f}% [{100 * r['success_lo']:.1f}, {100 * r['success_hi']:.1f}]"
                         f"{diff}<br>`{r['method']}` ({r['calls']:.2f})")
        lines.append(f"| {fam} | " + " | ".join(cells) + " |")
    every = ["", "Every method, its mean (max) forward calls per chunk:", "",
             "| method | family | calls per chunk | success [95% CI] | episodes |", "|---|---|---|---|---|"]
    for r in methods.sort_values("calls").itertuples():
        every.append(f"| `{r.method}` | {r.family} | {r.calls:.2f} ({r.calls_max:.0f}) | {100 * r.success:.1f}% "
                     f"[{100 * r.success_lo:.1f}, {100 * r.success_hi:.1f}] | {r.episodes} |")
    return "\n".join(lines + every) + "\n"


def load_runs(runs: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    eps, decs = [], []
    for run in runs:
        p = Path(run)
        for f in ("episodes.parquet", "decodes.parquet"):
            if not (p / f).is_file():
                raise Refused(f"{run}: no {f}", "a finished run folder of bench.run")
        e, d = pd.read_parquet(p / "episodes.parquet"), pd.read_parquet(p / "decodes.parquet")
        eps.append(e)
        decs.append(d)
    e, d = pd.concat(eps, ignore_index=True), pd.concat(decs, ignore_index=True)
    dup = e.duplicated(["method", "task", "episode"])
    if dup.any():
        raise Refused(f"the runs hold {int(dup.sum())} episodes of one method twice", "runs of distinct methods")
    return e, d


@command
def main(argv=None) -> int:
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="run folders of one suite, the same episodes")
    ap.add_argument("--budgets", default="1,2,4", help="forward calls per chunk, comma-separated (default 1,2,4)")
    ap.add_argument("--reference", help="the method the paired differences are against (default: the AR row)")
    ap.add_argument("--out", help="where to write the table (default RUN/calls.md, the first run)")
    a = ap.parse_args(argv)
    with refusing("--budgets: "):
        budgets = tuple(int(b) for b in a.budgets.split(","))
        if not budgets or min(budgets) < 1:
            raise ValueError(f"{a.budgets!r}; valid: positive integers, comma-separated")
    eps, decs = load_runs(a.runs)
    t = method_calls(decs, eps)
    if a.reference and a.reference not in set(t["method"]):
        raise Refused(f"--reference {a.reference!r} is not a method of these runs", ", ".join(t["method"]))
    table = calls_table(t, eps, budgets, a.reference)
    text = calls_markdown(table, t)
    out = Path(a.out or Path(a.runs[0]) / "calls.md")
    out.write_text(text)
    print(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
