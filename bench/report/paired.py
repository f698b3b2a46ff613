"""Paired success comparison: two methods on the same evaluation episodes (task, episode index and seed), from one
run or two runs of the same suite. Every method sees the same initial states, so the difference is measured pair by
pair: the share of episodes only B solved minus the share only A solved, with a 95% bootstrap interval over pairs
and the discordant counts (the pairs that carry the difference).

    python -m bench.report.paired results/libero_long/RUN_A:ar@teacher_objects results/libero_long/RUN_B:jacobi@STUDENT

Each argument is RUN:METHOD, RUN a run folder (its episodes.parquet) or the parquet file itself, METHOD a method
name of that run (the `method` column of its tables). Join several with `+` to pool runs of other episodes (e.g.
episodes 0-49 from one run and 50-99 from another): RUN1:METHOD1+RUN2:METHOD2.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from common.cli import Parser, command, int_at_least, refusing

KEYS = ["suite", "task", "episode", "seed"]


def load_method(spec: str) -> pd.DataFrame:
    """'RUN:METHOD' -> that method's finished episodes (the method follows the last colon)."""
    run, sep, method = spec.rpartition(":")
    if not sep or not run or not method:
        raise ValueError(f"{spec!r}: expected RUN:METHOD; valid: a run folder or its episodes.parquet, a colon, then "
                         "a method of that run (several joined by +)")
    path = Path(run)
    if path.is_dir():
        path = path / "episodes.parquet"
    if not path.is_file():
        raise FileNotFoundError(f"{spec!r}: no episodes file at {path}; valid: a run folder with episodes.parquet "
                                "or the parquet file")
    eps = pd.read_parquet(path)
    if "error" in eps:
        eps = eps[eps["error"].isna()]
    own = eps[eps["method"] == method]
    if own.empty:
        raise ValueError(f"{spec!r}: the run has no episodes of method {method!r}; valid: "
                         f"{', '.join(sorted(eps['method'].unique()))}")
    return own


def load_pooled(spec: str) -> pd.DataFrame:
    """'RUN1:METHOD1+RUN2:METHOD2...' -> their episodes together (a repeated episode is refused later)."""
    return pd.concat([load_method(part) for part in spec.split("+")], ignore_index=True)


def paired_difference(a: pd.DataFrame, b: pd.DataFrame, n_boot: int = 10000, seed: int = 0) -> dict:
    """Success of b minus a over the episodes both have (joined on suite, task, episode, seed), in points."""
    for name, df in (("A", a), ("B", b)):
        dup = df.duplicated(KEYS)
        if dup.any():
            raise ValueError(f"method {name} has {int(dup.sum())} repeated episodes (same task, episode, seed); "
                             "valid: one result per episode")
    pairs = a[KEYS + ["success"]].merge(b[KEYS + ["success"]], on=KEYS, suffixes=("_a", "_b"))
    if pairs.empty:
        raise ValueError("the two methods share no episode (task, episode index and seed); valid: runs of the same "
                         "suite over the same evaluation episodes")
    sa, sb = pairs["success_a"].to_numpy(bool), pairs["success_b"].to_numpy(bool)
    d = sb.astype(float) - sa.astype(float)
    rng = np.random.default_rng(seed)
    boot = d[rng.integers(0, len(d), (n_boot, len(d)))].mean(1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    per_task = pairs.assign(d=d).groupby("task")["d"].agg(["mean", "size"])
    return {"pairs": int(len(d)), "success_a": 100 * sa.mean(), "success_b": 100 * sb.mean(),
            "difference": 100 * d.mean(), "lo": 100 * lo, "hi": 100 * hi,
            "only_a": int((sa & ~sb).sum()), "only_b": int((sb & ~sa).sum()),
            "unpaired_a": int(len(a) - len(d)), "unpaired_b": int(len(b) - len(d)),
            "per_task": {t: {"difference": 100 * r["mean"], "pairs": int(r["size"])} for t, r in per_task.iterrows()}}


def parse_args(argv):
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="RUN:METHOD (or several joined by +), the reference (e.g. teacher AR)")
    ap.add_argument("b", help="RUN:METHOD (or several joined by +), the method compared with it")
    ap.add_argument("--boot", type=int_at_least(1), default=10000, help="bootstrap resamples")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    return ap.parse_args(argv)


@command
def main(argv=None) -> int:
    a = parse_args(argv)
    with refusing():                # the runs and methods named, and whether they pair: the user's input
        r = paired_difference(load_pooled(a.a), load_pooled(a.b), a.boot)
    if a.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"{r['pairs']} paired episodes: A {r['success_a']:.1f}%, B {r['success_b']:.1f}%; B - A = "
          f"{r['difference']:+.1f} points [{r['lo']:+.1f}, {r['hi']:+.1f}] (95% paired bootstrap, {a.boot} "
          f"resamples); solved by A only {r['only_a']}, by B only {r['only_b']}")
    if r["unpaired_a"] or r["unpaired_b"]:
        print(f"not paired (left out): {r['unpaired_a']} episodes of A, {r['unpaired_b']} of B")
    for t, v in r["per_task"].items():
        print(f"  {t}: {v['difference']:+.0f} points over {v['pairs']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
