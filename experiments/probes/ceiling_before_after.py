"""Summarise experiments/ceiling_before_after.sh: per suite and revision, the median per-call time of AR and of one
pass (sigma = 1), split into prefill, decode and the rest (overhead: observation encoding, padding, detokenizing,
record keeping), and the measured one-pass ceiling = AR's median call / the sigma = 1 call's.

    python -m experiments.probes.ceiling_before_after runs/ceiling > results/ceiling_before_after.md
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd


def calls(root: Path) -> pd.DataFrame:
    rows = []
    for run in sorted(p for p in root.iterdir() if (p / "decodes.parquet").is_file()):
        rev, suite = run.name.split("_", 1)
        d = pd.read_parquet(run / "decodes.parquet")
        d = d[d["tokens"] > 0].copy()
        # the same role under both revisions' names: AR on the teacher, sigma = 1 on the student, one_forward
        d["role"] = d["method"].str.split("@").str[0]
        d["rev"], d["suite"] = rev.rstrip("0123456789"), suite
        d["machine"] = json.loads((run / "meta.json").read_text())["environment"]["device"]
        if "decode_s" not in d:             # the revision before recorded latency and prefill only
            d["decode_s"] = float("nan")
        rows.append(d[["rev", "suite", "role", "machine", "latency_s", "prefill_s", "decode_s", "actions"]])
    return pd.concat(rows, ignore_index=True)


def table(d: pd.DataFrame) -> pd.DataFrame:
    for c in ("latency_s", "prefill_s", "decode_s", "actions"):
        d[c] = pd.to_numeric(d[c], errors="coerce")
    d["overhead_s"] = d["latency_s"] - d["prefill_s"] - d["decode_s"]
    d["after_prefill_s"] = d["latency_s"] - d["prefill_s"]
    g = d.groupby(["suite", "role", "rev"])
    t = g[["latency_s", "prefill_s", "after_prefill_s", "decode_s", "overhead_s"]].median().mul(1e3).round(3)
    t["action_hz"] = (g["actions"].median() / g["latency_s"].median()).round(0)
    t["calls"] = g.size()
    return t.reset_index()


def main(root: str) -> None:
    d = calls(Path(root))
    t = table(d)
    print(f"# Per-call time before and after the exact speed-ups (issue 25, item 3)\n")
    print(f"Machine: {', '.join(sorted(d['machine'].unique()))}; 1 worker, 1 torch thread; medians over calls.\n"
          f"Made by `experiments/ceiling_before_after.sh` then `python -m experiments.probes.ceiling_before_after {root}`.\n")
    print("| suite | method | rev | call ms | prefill ms | rest of the call ms | of it: decode ms | overhead ms | "
          "action Hz | calls |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in t.itertuples():
        print(f"| {r.suite} | {r.role} | {r.rev} | {r.latency_s:.3f} | {r.prefill_s:.3f} | {r.after_prefill_s:.3f} | "
              f"{r.decode_s:.3f} | {r.overhead_s:.3f} | {r.action_hz:.0f} | {r.calls} |".replace("nan", "-"))
    print("\n| suite | ceiling before (AR / sigma=1 call) | after | sigma=1 call, after vs before | "
          "one_forward call vs sigma=1 before | AR call, after vs before |")
    print("|---|---|---|---|---|---|")
    for suite, s in t.groupby("suite"):
        m = s.set_index(["role", "rev"])["latency_s"]
        ar_b, ar_a = m[("ar", "before")], m[("ar", "after")]
        e_b, e_a = m[("early_exit(sigma=1)", "before")], m[("early_exit(sigma=1)", "after")]
        of = m.get(("one_forward(sigma=1)", "after"), float("nan"))
        print(f"| {suite} | {ar_b / e_b:.2f}x | {ar_a / e_a:.2f}x | {e_b / e_a:.2f}x faster | {e_b / of:.2f}x faster | "
              f"{ar_b / ar_a:.2f}x faster |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/ceiling")
