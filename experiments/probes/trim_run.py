"""Keep the first K episodes per (method, task) of an interrupted run (episode-major, so these are complete and
paired) and write its summary; COPY_DIR keeps the untrimmed files.

    python -m experiments.probes.trim_run RUN_DIR COPY_DIR
"""
import json, shutil, sys
from pathlib import Path
import pandas as pd
from bench.report.summary import write_summary
out, keep = Path(sys.argv[1]), Path(sys.argv[2])
from bench.execution.journal import Journal
Journal(out).compact()                         # a run killed between compactions: its journal has the newest rows
eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
meta = json.loads((out / "meta.json").read_text())
first = int(meta["config"].get("first_episode", 0))
keep.mkdir(parents=True, exist_ok=True)
for f in ("episodes.parquet", "decodes.parquet", "meta.json"):
    shutil.copy(out / f, keep / f)
n = eps.groupby(["method", "task"]).episode.apply(
    lambda s: next(i for i in range(len(s) + 1) if first + i not in set(s)))
k = int(n.min())
print("complete episodes per (method, task):", k, "; episodes done:", len(eps))
eps = eps[eps.episode < first + k]
decs = decs[decs.episode < first + k] if "episode" in decs else decs
eps.to_parquet(out / "episodes.parquet"); decs.to_parquet(out / "decodes.parquet")
meta["config"]["episodes"] = k
meta["seeds"] = {t: s[:k] for t, s in meta["seeds"].items()}
meta["status"] = f"interrupted, trimmed to the first {k} episodes per method and task ({len(eps)} episodes)"
(out / "meta.json").write_text(json.dumps(meta, indent=2, default=str))
print(write_summary(out, meta, with_plots=True)[:3000])
