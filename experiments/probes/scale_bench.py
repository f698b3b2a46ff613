"""Scaling of the runner on Meta-World (--workers x --batch-envs), and decoder throughput under batching.

1. episodes per second (episodes / the run's wall time) for every --workers W x --batch-envs B, one method;
2. tokens per second of AR, Jacobi and CEED sigma=1 at every B (one worker): throughput = action tokens decoded /
   decoder time (each batched call's latency counted once: the sum of its rows' latency_share_s), per environment =
   tokens / the latency each environment waited (mean over calls); speedup = a method's throughput / AR's at that B.

Each cell is one `python -m bench.run` in a fresh process, its run folder under --runs; the tables (Markdown, CSV),
the plot and the command go to --out. Timings vary with the machine's load: run it on an otherwise idle machine.

Usage: python -m experiments.probes.scale_bench [--tasks reach,push] [--episodes 16] [--workers 1,2] [--batches 1,4,16]
                                     [--method ar@teacher] [--out results/scale] [--runs runs/scale]"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd

from common.provenance import footer

ROOT = Path(__file__).resolve().parent.parent
DECODERS = ("ar@teacher", "jacobi@teacher", "early_exit(sigma=1)@student")


def ints(s: str) -> list[int]:
    return [int(x) for x in s.split(",")]


def bench(out: Path, methods, tasks: str, episodes: int, workers: int, batch: int) -> Path:
    """One run of the runner in a fresh process (a folder already complete is reused: --resume does nothing)."""
    cmd = [sys.executable, "-m", "bench.run", "--suite", "metaworld", "--methods", *methods, "--tasks", tasks,
           "--episodes", str(episodes), "--workers", str(workers), "--batch-envs", str(batch), "--no-plots",
           "--out", str(out)] + (["--resume"] if (out / "meta.json").exists() else [])
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    subprocess.run(cmd, cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL)
    return out


def episodes_row(folder: Path, workers: int, batch: int) -> dict:
    meta = json.loads((folder / "meta.json").read_text())
    n = len(pd.read_parquet(folder / "episodes.parquet"))
    return {"workers": workers, "batch_envs": batch, "episodes": n, "wall_s": meta["wall_s"],
            "episodes_per_s": n / meta["wall_s"]}


def token_rows(folder: Path, batch: int) -> list[dict]:
    d = pd.read_parquet(folder / "decodes.parquet")
    rows = []
    for method, g in d.groupby("method", sort=False):
        rows.append({"method": method, "batch_envs": batch, "calls": len(g), "mean_batch": g["batch_size"].mean(),
                     "tok_s_throughput": g["tokens"].sum() / g["latency_share_s"].sum(),
                     "tok_s_per_env": (g["tokens"] / g["latency_s"]).mean()})
    ar = next(r["tok_s_throughput"] for r in rows if r["method"].startswith("ar@"))
    for r in rows:
        r["speedup_vs_ar"] = r["tok_s_throughput"] / ar
    return rows


def markdown(t: pd.DataFrame) -> str:
    cell = lambda v: f"{v:.3g}" if isinstance(v, float) else str(v)       # noqa: E731
    return "\n".join(["| " + " | ".join(t.columns) + " |", "|" + "---|" * len(t.columns)]
                     + ["| " + " | ".join(cell(v) for v in row) + " |" for row in t.itertuples(index=False)])


def plot(eps: pd.DataFrame, toks: pd.DataFrame, path: Path) -> None:
    import matplotlib  # matplotlib: about 0.5 s, imported only when a plot is drawn
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: about 0.5 s, imported only when a plot is drawn
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for w, g in eps.groupby("workers"):
        a.plot(g["batch_envs"], g["episodes_per_s"], "o-", label=f"{w} worker(s)")
    a.set(xscale="log", xlabel="--batch-envs B", ylabel="episodes / s", title="runner throughput")
    for m, g in toks.groupby("method", sort=False):
        b.plot(g["batch_envs"], g["tok_s_throughput"], "o-", label=m)
    b.set(xscale="log", xlabel="--batch-envs B", ylabel="action tokens / s (throughput)", title="decoders, 1 worker")
    for ax in (a, b):
        ax.set_xticks(sorted(eps["batch_envs"].unique()), [str(x) for x in sorted(eps["batch_envs"].unique())])
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="reach,push,drawer-open,button-press-topdown")
    ap.add_argument("--episodes", type=int, default=16, help="per task (>= the largest B, or its slots cannot fill)")
    ap.add_argument("--workers", type=ints, default=[1, 2])
    ap.add_argument("--batches", type=ints, default=[1, 4, 16])
    ap.add_argument("--method", default="ar@teacher", help="the method of the episodes-per-second grid")
    ap.add_argument("--out", default="results/scale")
    ap.add_argument("--runs", default="runs/scale", help="where the runs' own folders go (not committed)")
    argv = sys.argv[1:] if argv is None else argv
    a = ap.parse_args(argv)
    out, runs = ROOT / a.out, ROOT / a.runs
    eps = pd.DataFrame([episodes_row(bench(runs / f"episodes_w{w}_b{b}", [a.method], a.tasks, a.episodes, w, b), w, b)
                        for w in a.workers for b in a.batches])
    toks = pd.DataFrame([r for b in a.batches
                         for r in token_rows(bench(runs / f"tokens_b{b}", DECODERS, a.tasks, a.episodes, 1, b), b)])
    out.mkdir(parents=True, exist_ok=True)
    eps.to_csv(out / "episodes_per_s.csv", index=False)
    toks.to_csv(out / "tokens_per_s.csv", index=False)
    plot(eps, toks, out / "scale.png")
    meta = json.loads((runs / f"tokens_b{a.batches[0]}" / "meta.json").read_text())
    command = "python -m experiments.probes.scale_bench " + " ".join(argv)
    md = ["# Runner and decoder scaling on Meta-World", "",
          f"Tasks {a.tasks}, {a.episodes} episodes per task, every cell a fresh `bench.run` (folders under {a.runs}).",
          "", f"## Episodes per second ({a.method}; episodes / run wall time)", "",
          markdown(eps), "",
          "## Action tokens per second (1 worker)", "",
          "throughput = tokens decoded / decoder time (a batched call counted once); per env = tokens / the latency "
          "each environment waited; speedup = throughput / AR's throughput at the same B.", "",
          markdown(toks), "", f"Command: `{command}`", "",
          footer(meta["environment"])]
    (out / "scale.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
