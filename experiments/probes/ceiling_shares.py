"""Each method's share of the one-pass ceiling, before and after the exact speed-ups (issue 25), from run folders.

    python -m experiments.probes.ceiling_shares --before RUN [RUN ...] --after RUN [RUN ...] --measured-before SUITE=X ... > F

Two ceilings, because the runs before the speed-ups carry no calibration:
- measured: AR's median call over a one-pass (sigma = 1) median call, both inside the loop. An after run with a
  sigma = 1 row measures it itself; a before run takes it from `--measured-before` (experiments/probes/ceiling_before_after.py,
  the same machine type, revision c13055a).
- modelled (after runs only): bench.run's, AR's call over prefill + one block + overhead timed back to back at each
  episode's start.
Shares of the measured ceiling use the same statistic as it, medians: AR's median call over the method's, in its own
run, over the ceiling (so a sigma = 1 row of an after run is 100% by definition, and a before row is comparable).
The modelled share is bench.run's: the mean-tok/s speedup (prefill included) over the modelled ceiling.
Rows are matched by method label, former checkpoint names mapped to today's by the suite's names.json aliases.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

from models.checkpoint import suite_names

ONE_PASS = "early_exit(sigma=1)@"


def canonical(method: str, aliases: dict) -> str:
    """Today's label: former checkpoint names replaced, `ceed(...)` written as the early exit it is."""
    head, _, model = method.rpartition("@")
    head = head.replace("ceed(", "early_exit(")
    return f"{head}@{aliases.get(model, model)}"


def load(run: Path) -> tuple[str, pd.DataFrame, dict]:
    if not (run / "summary.csv").is_file():
        raise SystemExit(f"error: {run} has no summary.csv; valid: a finished run folder of bench.run")
    meta = json.loads((run / "meta.json").read_text())
    suite = meta["config"]["suite"]
    aliases = suite_names(suite).get("aliases", {})
    t = pd.read_csv(run / "summary.csv")
    t["key"] = t["method"].map(lambda m: canonical(m, aliases))
    ar = t[t["key"] == "ar@teacher"]
    if ar.empty:
        raise SystemExit(f"error: {run} has no teacher AR row to divide by; valid: a run with ar@teacher")
    t["speedup"] = t["tok_s_mean"] / ar["tok_s_mean"].iloc[0]
    t["speedup_median"] = ar["latency_ms_median"].iloc[0] / t["latency_ms_median"]
    one = t[t["key"].str.startswith(ONE_PASS)]
    measured = float(one["speedup_median"].median()) if len(one) else None
    return suite, t, {"run": str(run), "measured": measured,
                                        "revision": meta["environment"]["git_revision"][:7]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", type=Path, nargs="+", required=True)
    ap.add_argument("--after", type=Path, nargs="+", required=True)
    ap.add_argument("--measured-before", nargs="+", default=[], metavar="SUITE=X",
                    help="the measured ceiling before, per suite (experiments/probes/ceiling_before_after.py)")
    a = ap.parse_args(argv)
    given = {}
    for kv in a.measured_before:
        suite, sep, x = kv.partition("=")
        try:
            given[suite] = float(x.rstrip("x"))
        except ValueError:
            raise SystemExit(f"error: --measured-before {kv!r}; valid: SUITE=NUMBER, e.g. metaworld=3.77")
    rows, notes = [], []
    befores = {}
    for run in a.before:
        suite, t, info = load(run)
        ceiling = info["measured"] or given.get(suite)
        if ceiling is None:
            raise SystemExit(f"error: {run} has no sigma = 1 row and no --measured-before {suite}=X was given")
        notes.append(f"before: {run} (revision {info['revision']}), measured ceiling {ceiling:.2f}x"
                     + ("" if info["measured"] else " (given)"))
        for r in t.itertuples():
            befores.setdefault(suite, {}).setdefault(r.key, (r.speedup, r.speedup_median / ceiling))
    for run in a.after:
        suite, t, info = load(run)
        notes.append(f"after: {run} (revision {info['revision']}), measured ceiling "
                     + (f"{info['measured']:.2f}x" if info["measured"] else "- (no sigma = 1 row)")
                     + f", modelled {t['ceiling'].median():.2f}x")
        for r in t.itertuples():
            b = befores.get(suite, {}).get(r.key)
            rows.append([suite, run.name, r.key, f"{b[0]:.2f}x" if b else "-", f"{100 * b[1]:.0f}%" if b else "-",
                         f"{r.speedup:.2f}x", f"{100 * r.speedup_median / info['measured']:.0f}%" if info["measured"] else "-",
                         f"{100 * r.ceiling_share:.0f}%"])
    head = ["suite", "after run", "method", "speedup before", "share of the measured ceiling, before", "speedup after",
            "share of the measured ceiling, after", "share of the modelled ceiling, after"]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in sorted(rows, key=lambda r: (r[0], r[1], -float(r[5].rstrip("x")))):
        print("| " + " | ".join(r) + " |")
    print()
    for n in notes:
        print(f"- {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
