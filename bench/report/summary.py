"""Summary tables and plots of a run folder, with the metric definitions written under every table."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from bench.report.ceiling import ceiling_markdown, ceiling_meta, ceiling_table, with_shares
from common.provenance import footer
from bench.report.frontier import frontier_plot, sigma_plot
from common.paths import DOCS

METRICS_DOC = DOCS / "metrics.md"


def _definitions(path: Path = METRICS_DOC) -> str:
    """The metric definitions from docs/metrics.md (their one source), as written under every table."""
    text = path.read_text()
    body = text.split("<!-- definitions: start -->\n", 1)[1].split("\n<!-- definitions: end -->", 1)[0]
    return "Metric definitions:\n" + body.strip("\n")


DEFINITIONS = _definitions()


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def method_table(eps: pd.DataFrame, decs: pd.DataFrame) -> pd.DataFrame:
    d = decs.copy()
    d["tok_s"] = d["tokens"] / d["latency_s"]
    d["hz"] = d["actions"] / d["latency_s"]
    d["chunk_hz"] = 1.0 / d["latency_s"]
    # decode only: the prefill excluded (runs recorded before prefill_s existed give NaN)
    pre = pd.to_numeric(d["prefill_s"], errors="coerce") if "prefill_s" in d else math.nan   # None: expert rows
    d["tok_s_decode"] = d["tokens"] / (d["latency_s"] - pre)
    rows = []
    for label, e in eps.groupby("method", sort=False):
        dd = d[d["method"] == label]
        k, n = int(e["success"].sum()), len(e)
        lo, hi = wilson(k, n)
        tok = dd["tok_s"][dd["tokens"] > 0]
        row = {"method": label, "decoder": e["decoder"].iloc[0], "sigma": e["sigma"].iloc[0],
               "model": e["model"].iloc[0], "calls": len(dd), "tokens": dd["tokens"].max(),
               "tok_s_mean": tok.mean(), "tok_s_median": tok.median(), "tok_s_min": tok.min(), "tok_s_max": tok.max(),
               "tok_s_decode_mean": dd["tok_s_decode"][dd["tokens"] > 0].astype(float).mean(),
               "hz": dd["hz"].mean(), "chunk_hz": dd["chunk_hz"].mean(),
               "latency_ms_median": 1e3 * dd["latency_s"].median(),
               "iterations": dd["iterations"].mean(), "fixed_tokens": dd["fixed_tokens"].mean(),
               "fixed_by_input": dd["fixed_by_input"].mean() if "fixed_by_input" in dd else math.nan,
               "success": k / n, "success_lo": lo, "success_hi": hi, "episodes": n,
               "subgoals": e["subgoals"].mean(), "loop_hz": e["loop_hz"].mean(), "errors": int(e["error"].notna().sum())}
        if "agreement_ar" in dd and dd["agreement_ar"].notna().any():
            row["agreement_ar"] = dd["agreement_ar"].mean()
            row["action_l1_ar"] = dd["action_l1_ar"].mean()
        rows.append(row)
    t = pd.DataFrame(rows)
    base = t[(t["decoder"] == "ar") & (t["model"] == "teacher")]
    if base.empty:                      # a run without the default teacher: its first AR row is the reference
        base = t[t["decoder"] == "ar"].head(1)
    t["speedup"] = t["tok_s_mean"] / (base["tok_s_mean"].iloc[0] if len(base) else np.nan)
    t["speedup_decode"] = t["tok_s_decode_mean"] / (base["tok_s_decode_mean"].iloc[0] if len(base) else np.nan)
    t["reference"] = t.index.isin(base.index)        # the AR row every speedup divides by
    return t


def task_table(eps: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (label, task), e in eps.groupby(["method", "task"], sort=False):
        k, n = int(e["success"].sum()), len(e)
        lo, hi = wilson(k, n)
        rows.append({"method": label, "task": task, "success": k / n, "success_lo": lo, "success_hi": hi,
                     "episodes": n, "steps": e["steps"].mean(), "subgoals": e["subgoals"].mean(),
                     "wall_s": e["wall_s"].mean()})
    return pd.DataFrame(rows)


def _fmt(v, spec=".1f"):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def to_markdown(t: pd.DataFrame) -> str:
    has_agree = "agreement_ar" in t
    has_ceiling = "ceiling_share" in t and t["ceiling_share"].notna().any()
    head = ["method", "model", "tok/s mean", "min", "max", "speedup", "tok/s decode-only", "speedup decode-only",
            "chunk Hz", "action Hz", "iterations", "fixed", "fixed|in", "success [95% CI]", "subgoals", "episodes"] + \
        (["% of ceiling"] if has_ceiling else []) + (["agreement ar"] if has_agree else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in t.itertuples():
        cells = [r.method, r.model, _fmt(r.tok_s_mean), _fmt(r.tok_s_min), _fmt(r.tok_s_max), _fmt(r.speedup, ".2f") + "x",
                 _fmt(r.tok_s_decode_mean), _fmt(r.speedup_decode, ".2f") + "x", _fmt(r.chunk_hz),
                 _fmt(r.hz), _fmt(r.iterations, ".2f"), _fmt(r.fixed_tokens, ".2f"), _fmt(r.fixed_by_input, ".2f"),
                 f"{100 * r.success:.1f} [{100 * r.success_lo:.1f}, {100 * r.success_hi:.1f}]", _fmt(r.subgoals, ".2f"),
                 str(r.episodes)]
        if has_ceiling:
            cells.append(_fmt(100 * r.ceiling_share, ".0f") + ("%" if r.ceiling_share == r.ceiling_share else ""))
        if has_agree:
            cells.append(_fmt(getattr(r, "agreement_ar"), ".3f"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def task_markdown(tt: pd.DataFrame) -> str:
    piv = tt.pivot(index="task", columns="method", values="success")
    lo = tt.pivot(index="task", columns="method", values="success_lo")
    hi = tt.pivot(index="task", columns="method", values="success_hi")
    cols = list(dict.fromkeys(tt["method"]))
    lines = ["| task | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    one = len(cols) == 1            # a single method: also its mean steps and wall time per episode
    if one:
        lines = [lines[0][:-1] + "| steps | subgoals | wall s/episode |", lines[1] + "---|---|---|"]
    for task in dict.fromkeys(tt["task"]):
        row = f"| {task} | " + " | ".join(
            f"{100 * piv.loc[task, c]:.0f} [{100 * lo.loc[task, c]:.0f}, {100 * hi.loc[task, c]:.0f}]" for c in cols) + " |"
        if one:
            r = tt[tt["task"] == task].iloc[0]
            row += f" {r['steps']:.0f} | {r['subgoals']:.2f} | {r['wall_s']:.1f} |"
        lines.append(row)
    return "\n".join(lines)


def plots(out: Path, t: pd.DataFrame, decs: pd.DataFrame) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    files = [p for p in (sigma_plot(out / "speedup_success_vs_sigma.png", t), frontier_plot(out / "frontier.png", t))
             if p is not None]
    methods = [m for m in t["method"] if (decs["method"] == m).any() and decs.loc[decs["method"] == m, "tokens"].max() > 0]
    if methods:
        cols = min(4, len(methods))
        rows = math.ceil(len(methods) / cols)
        fig, axs = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
        top = int(decs["iterations"].max())
        for ax, m in zip(axs.flat, methods):
            ax.hist(decs.loc[decs["method"] == m, "iterations"], bins=np.arange(0.5, top + 1.5), color="tab:blue")
            ax.set_title(m, fontsize=8)
            ax.set_xlabel("forward passes per chunk", fontsize=8)
        for ax in list(axs.flat)[len(methods):]:
            ax.axis("off")
        fig.tight_layout()
        files.append(out / "iterations_hist.png")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
    return files


JACOBI_DECODERS = ("jacobi", "consistency")          # consistency = Jacobi to convergence on the student


def success_ci(r) -> str:
    """A summary row's success, % with its 95% interval."""
    return f"{100 * r['success']:.1f} [{100 * r['success_lo']:.1f}, {100 * r['success_hi']:.1f}]"


EXIT_POINTS = (16, 12, 8, 4, 3, 2, 1)     # the seed's four, then the three that bind on our short chunks


def exit_point_markdown(t: pd.DataFrame) -> str | None:
    """The seed's Table 7 layout: exit point (none = Jacobi to convergence, then the sigmas of EXIT_POINTS the run
    holds) x {teacher, student}; None unless both models hold the same exit points, none included."""
    def cell(model, sigma):
        if sigma is None:
            r = t[(t["model"] == model) & t["decoder"].isin(JACOBI_DECODERS)]
        else:
            r = t[(t["model"] == model) & t["decoder"].isin(["early_exit", "ceed"]) & (t["sigma"] == sigma)]
        r = r[~r["method"].str.contains("init=")] if "method" in r else r   # the seed's grid: random guesses
        if r.empty:
            return None
        r = r.iloc[0]
        share = r.get("ceiling_share", math.nan)
        return (f"{r['tok_s_mean']:.0f} | {_fmt(r.get('tok_s_decode_mean', math.nan), '.0f')} | {r['speedup']:.2f}x | "
                f"{_fmt(100 * share, '.0f')}{'%' if share == share else ''} | {r['iterations']:.2f} | {success_ci(r)}")
    half = "tok/s | decode-only tok/s | speedup | % of ceiling | iterations | success [95% CI]"
    lines = [f"| exit point | teacher {half} | student {half} |", "|---|" + "---|" * 12]
    # the teacher is the model of the run's AR row (else the one not called student); the student the other one,
    # so a named student (e.g. --methods ... 'ceed(sigma=16)@student_states') gets the table too
    models = list(t["model"].unique())
    ar_models = list(t.loc[t["decoder"] == "ar", "model"].unique())
    teachers = ar_models if len(ar_models) == 1 else [m for m in models if m != "student"]
    students = [m for m in models if m not in teachers]
    if len(teachers) != 1 or len(students) != 1:
        return None
    lines.insert(0, f"teacher = {teachers[0]}, student = {students[0]}\n")
    held = [s for s in EXIT_POINTS if cell(teachers[0], s) is not None or cell(students[0], s) is not None]
    if not held:
        return None
    for sigma in [None, *held]:
        a, b = cell(teachers[0], sigma), cell(students[0], sigma)
        if a is None or b is None:
            return None
        lines.append(f"| {'none' if sigma is None else sigma} | {a} | {b} |")
    return "\n".join(lines)


def write_summary(out: str | Path, meta: dict | None = None, with_plots: bool = True) -> str:
    out = Path(out)
    meta = meta or json.loads((out / "meta.json").read_text())
    eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    t, tt = method_table(eps, decs), task_table(eps)
    ceil = ceiling_table(eps, decs, t)
    t = with_shares(t, ceil)
    t.to_csv(out / "summary.csv", index=False)
    tt.to_csv(out / "summary_tasks.csv", index=False)
    c = meta["config"]
    parts = [f"## {c['suite']}: {len(c['tasks'])} task(s) x {c['episodes']} episode(s), {c['workers']} worker(s)"
             + (f", executing the first {c['execute']} action(s) of each chunk" if c.get("execute") else ""),
             to_markdown(t)]
    if len(ceil):
        parts += ["One-pass ceiling per model, measured in this run (medians; see the definitions):",
                  ceiling_markdown(ceil)]
        meta["ceiling"] = ceiling_meta(ceil, t)
        if (out / "meta.json").is_file():
            (out / "meta.json").write_text(json.dumps(meta, indent=2, default=str))
    parts += ["Success per task, % [95% CI]:", task_markdown(tt), DEFINITIONS,
              footer(meta["environment"], c.get("threads_per_worker"))]
    text = "\n\n".join(parts)
    (out / "summary.md").write_text(text + "\n")
    grid = exit_point_markdown(t)
    if grid is not None:              # teacher and student at every exit point: also the seed's Table 7 layout
        ceiling = f"One-pass ceiling per model:\n\n{ceiling_markdown(ceil)}\n\n" if len(ceil) else ""
        (out / "table7.md").write_text(f"## {c['suite']}: exit points x consistency training (the seed's Table 7)\n\n"
                                       f"{grid}\n\n{ceiling}{DEFINITIONS}\n"
                                       f"{footer(meta['environment'], c.get('threads_per_worker'))}\n")
    if with_plots:
        plots(out, t, decs)
    return text
