"""Pick the best exact and the best lossy decoder of a run by a rule fixed before the confirmation episodes are seen.

    python -m bench.report.pick_frontier RUN [RUN ...] --reference ar@teacher [--margin 3] [--json F]

Several runs of the same episodes pool their candidates; each method's speedup is over its own run's reference
(tok/s are comparable within a run only), its paired difference against its own run's reference episodes. A method
in several runs must have the same outcomes in each (decoding is deterministic) and counts once, with the first
listed run's speedup.

Exact: a Jacobi-family decoder run to convergence (jacobi, jacobi_commit, any init) on the reference's own model:
its output is the reference's greedy AR output, so its success is AR's by construction (checked here: every episode's
outcome must equal the reference's). Lossy: every other method. The best of each is the one with the highest
speedup (the run's mean tok/s over the reference's, prefill included), a lossy one only if its paired success
difference against the reference (bench.report.paired) is at least -margin points. Speedups within --tie (5%) of the best
are a tie (e.g. sigma = 1 on two students of one size: the same cost, timing noise between them); a tie goes to the
higher paired difference. Prints the choice with every candidate's numbers, so the reader sees what it beat.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

from bench.report.paired import paired_difference

EXACT = {"jacobi", "jacobi_commit"}


def candidates(run: Path, reference: str) -> pd.DataFrame:
    missing = [f for f in ("summary.csv", "episodes.parquet") if not (run / f).is_file()]
    if missing:
        raise SystemExit(f"error: {run} has no {' or '.join(missing)}; valid: a finished run folder of bench.run")
    table = pd.read_csv(run / "summary.csv")
    eps = pd.read_parquet(run / "episodes.parquet")
    eps = eps[eps["error"].isna()] if "error" in eps else eps
    if reference not in set(table["method"]):
        raise SystemExit(f"error: {reference!r} is not a method of {run}; valid: {', '.join(table['method'])}")
    ref = table.set_index("method").loc[reference]
    ref_eps = eps[eps["method"] == reference]
    rows = []
    for r in table.itertuples():
        if r.method == reference:
            rows.append({"method": r.method, "reference": True, **_figures(r), "run": str(run)})
            continue
        d = paired_difference(ref_eps, eps[eps["method"] == r.method], n_boot=2000)
        exact = r.decoder in EXACT and r.model == ref["model"]
        if exact and (d["only_a"] or d["only_b"]):
            raise SystemExit(f"error: {r.method} is exact by construction but {d['only_a'] + d['only_b']} episodes "
                             "differ from the reference: a bug, not a choice")
        rows.append({"method": r.method, "reference": False, "exact": exact, **_figures(r),
                     "difference": d["difference"], "lo": d["lo"], "hi": d["hi"], "pairs": d["pairs"],
                     "won": d["only_b"], "lost": d["only_a"], "run": str(run)})
    return pd.DataFrame(rows)


def _outcomes(run: Path, method: str) -> pd.DataFrame:
    eps = pd.read_parquet(run / "episodes.parquet")
    eps = eps[eps["method"] == method]
    return eps.set_index(["task", "episode"])[["success", "steps"]].sort_index()


def _figures(r) -> dict:
    return {"speedup": r.speedup, "speedup_decode": r.speedup_decode, "tok_s": r.tok_s_mean,
            "tok_s_decode": r.tok_s_decode_mean, "action_hz": r.hz, "ceiling_share": r.ceiling_share,
            "ceiling": r.ceiling, "iterations": r.iterations, "success": 100 * r.success,
            "success_lo": 100 * r.success_lo, "success_hi": 100 * r.success_hi, "episodes": r.episodes}


def markdown(res: dict) -> str:
    """Every row of the runs: both tok/s conventions, the share of the ceiling, success and the paired difference."""
    several = len(res["runs"]) > 1                   # each row's speedup is over its own run's reference
    head = (["run"] if several else []) + ["method", "tok/s", "decode-only tok/s", "speedup", "decode-only", "% of ceiling", "action Hz",
            "iterations", "success [95% CI]", f"paired vs {res['reference']} [95% CI]", "won / lost"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in res["rows"]:
        paired = ("(reference)" if c["reference"] else
                  f"{c['difference']:+.1f} [{c['lo']:+.1f}, {c['hi']:+.1f}]" + (" exact" if c.get("exact") else ""))
        won = "" if c["reference"] else f"{int(c['won'])} / {int(c['lost'])}"
        run = f"{Path(c['run']).name} | " if several else ""
        out.append(f"| {run}{c['method']} | {c['tok_s']:.0f} | {c['tok_s_decode']:.0f} | {c['speedup']:.2f}x | "
                   f"{c['speedup_decode']:.2f}x | {100 * c['ceiling_share']:.0f}% | {c['action_hz']:.0f} | "
                   f"{c['iterations']:.2f} | {c['success']:.1f} [{c['success_lo']:.1f}, {c['success_hi']:.1f}] | "
                   f"{paired} | {won} |")
    return "\n".join(out) + "\n"


def best(cand: pd.DataFrame, tie: float) -> str | None:
    """The fastest candidate; among those within `tie` of its speedup, the one with the highest paired difference."""
    if cand.empty:
        return None
    near = cand[cand["speedup"] >= (1 - tie) * cand["speedup"].max()]
    return near.sort_values(["difference", "speedup"], ascending=False).iloc[0]["method"]


def pick(runs: list[Path], reference: str, margin: float, tie: float = 0.05) -> dict:
    allrows = pd.concat([candidates(r, reference) for r in runs], ignore_index=True)
    cand = allrows[~allrows["reference"]]
    dup = cand["method"].duplicated()
    for method in sorted(set(cand["method"][dup])):
        # the same method on the same episodes is deterministic: measured twice, it must have the same outcomes;
        # it is then one candidate, with the first run's speedup (its rows stay in the markdown table)
        runs_of = list(cand.loc[cand["method"] == method, "run"])
        first = _outcomes(Path(runs_of[0]), method)
        for other in runs_of[1:]:
            again = _outcomes(Path(other), method)
            both = first.index.intersection(again.index)
            if len(both) < len(first) or not first.loc[both].equals(again.loc[both]):
                raise SystemExit(f"error: {method} is in {runs_of[0]} and {other} with other episodes or other "
                                 "outcomes; valid: each method in one run, or the same episodes with the same outcomes")
    cand = cand[~dup]
    cand = cand.sort_values("speedup", ascending=False)
    exact = cand[cand["exact"]]
    lossy = cand[~cand["exact"] & (cand["difference"] >= -margin)]
    return {"runs": [str(r) for r in runs], "reference": reference, "margin": margin, "tie": tie,
            "best_exact": best(exact, tie), "best_lossy": best(lossy, tie),
            "candidates": cand.to_dict("records"),
            "rows": allrows.sort_values(["reference", "speedup"], ascending=[False, False]).to_dict("records")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--reference", default="ar@teacher")
    ap.add_argument("--margin", type=float, default=3.0, help="points a lossy method may lose (paired)")
    ap.add_argument("--tie", type=float, default=0.05, help="speedups within this share of the best are a tie")
    ap.add_argument("--json", type=Path, help="also write the choice and its candidates here")
    ap.add_argument("--markdown", type=Path, help="also write every row as a markdown table here")
    a = ap.parse_args(argv)
    res = pick(a.runs, a.reference, a.margin, a.tie)
    print(f"{'method':38s} exact speedup  share  iter  success  paired vs {a.reference}")
    for c in res["candidates"]:
        print(f"{c['method']:38s} {'yes' if c['exact'] else '   '}   {c['speedup']:5.2f}x  {100 * c['ceiling_share']:4.0f}%"
              f"  {c['iterations']:5.2f}  {c['success']:5.1f}  {c['difference']:+5.1f} [{c['lo']:+.1f}, {c['hi']:+.1f}]")
    print(f"best exact: {res['best_exact']}; best lossy within {a.margin:g} points: {res['best_lossy']} "
          f"(speedups within {100 * a.tie:g}% tie, broken by the paired difference)")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    if a.markdown:
        a.markdown.write_text(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
