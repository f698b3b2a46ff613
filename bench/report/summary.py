"""Summary tables and plots of a run folder, with the metric definitions written under every table."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from bench.execution.latency import describe
from bench.report.ceiling import ceiling_markdown, ceiling_meta, ceiling_table, with_shares
from bench.report.cells import cell
from bench.report.frontier import frontier_plot, sigma_plot
from common.paths import DOCS
from common.provenance import footer

METRICS_DOC = DOCS / "metrics.md"


def _definitions(path: Path = METRICS_DOC, marker: str = "definitions", title: str = "Metric definitions") -> str:
    """The metric definitions from docs/metrics.md (their one source), as written under every table."""
    text = path.read_text()
    body = text.split(f"<!-- {marker}: start -->\n", 1)[1].split(f"\n<!-- {marker}: end -->", 1)[0]
    return f"{title}:\n" + body.strip("\n")


DEFINITIONS = _definitions()
# under the in-the-loop table of a run with a latency model (bench.execution.latency)
LOOP_DEFINITIONS = _definitions(marker="latency", title="In-the-loop definitions")


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


# decoders whose prefill call already decodes (one_forward's fused first pass): the time after their prefill is not
# their decode, so the decode-only columns do not apply to them (blank, not a number: it read 44x)
NO_DECODE_ONLY = ("one_forward", "speculative", "parallel", "mask_predict", "block_diffusion")   # Decoder.fused


# the speculative columns (decoders/speculative.py), under the table of a run that has such a row
SPECULATIVE_NOTE = ("Speculative rows: iterations = the target's verification passes (the first, fused with its "
                    "prefill, counts as one); accepted/verification = draft (or guess) tokens the target accepted, "
                    "summed over calls, / its verification passes (the target's own token at each rejection not "
                    "counted); draft ms = the draft's median time per call, inside the call's latency.")


def in_run_order(labels, given=None, ar=()) -> list:
    """Method labels in the order the run was given them (`given`, meta.json's method list), AR rows first; labels
    the list does not hold keep their order after it."""
    labels = list(dict.fromkeys(labels))
    rank = {m: i for i, m in enumerate(given or [])}
    return sorted(labels, key=lambda m: (m not in ar, rank.get(m, len(rank))))


def method_table(eps: pd.DataFrame, decs: pd.DataFrame, order=None) -> pd.DataFrame:
    """One row per method, in `order` (the run's method list) with AR first."""
    d = decs.copy()
    d["tok_s"] = d["tokens"] / d["latency_s"]
    d["hz"] = d["actions"] / d["latency_s"]
    d["chunk_hz"] = 1.0 / d["latency_s"]
    # decode only: the prefill excluded (runs recorded before prefill_s existed give NaN)
    pre = pd.to_numeric(d["prefill_s"], errors="coerce") if "prefill_s" in d else math.nan   # None: expert rows
    d["tok_s_decode"] = d["tokens"] / (d["latency_s"] - pre)
    rows = []
    ar = set(eps.loc[eps["decoder"] == "ar", "method"])
    for label in in_run_order(eps["method"], order, ar):
        e, dd = eps[eps["method"] == label], d[d["method"] == label]
        k, n = int(e["success"].sum()), len(e)
        lo, hi = wilson(k, n)
        tok = dd["tok_s"][dd["tokens"] > 0]
        row = {"method": label, "decoder": e["decoder"].iloc[0], "sigma": e["sigma"].iloc[0],
               "model": e["model"].iloc[0], "calls": len(dd), "tokens": dd["tokens"].max(),
               "tokens_mean": dd["tokens"][dd["tokens"] > 0].mean(),     # FAST chunks vary in length
               "action_tokens": e["action_tokens"].iloc[0] if "action_tokens" in e else "bins",
               "tok_s_mean": tok.mean(), "tok_s_median": tok.median(), "tok_s_min": tok.min(), "tok_s_max": tok.max(),
               "tok_s_decode_mean": math.nan if e["decoder"].iloc[0] in NO_DECODE_ONLY
               else dd["tok_s_decode"][dd["tokens"] > 0].astype(float).mean(),
               "hz": dd["hz"].mean(), "chunk_hz": dd["chunk_hz"].mean(),
               "latency_ms_median": 1e3 * dd["latency_s"].median(),
               "iterations": dd["iterations"].mean(), "fixed_tokens": dd["fixed_tokens"].mean(),
               # runs before these columns have neither (their reports read as before)
               "family": e["family"].iloc[0] if "family" in e else None,
               "forward_calls": dd["forward_calls"].mean() if "forward_calls" in dd else math.nan,
               "fixed_by_input": dd["fixed_by_input"].mean() if "fixed_by_input" in dd else math.nan,
               "success": k / n, "success_lo": lo, "success_hi": hi, "episodes": n,
               "subgoals": e["subgoals"].mean(), "loop_hz": e["loop_hz"].mean(),
               "errors": int(e["error"].notna().sum()) if "error" in e else 0}    # runs before the column: none
        if "agreement_ar" in dd and dd["agreement_ar"].notna().any():
            row["agreement_ar"] = dd["agreement_ar"].mean()
            row["action_l1_ar"] = dd["action_l1_ar"].mean()
        if "accepted" in dd and dd["accepted"].notna().any():      # speculative: guess tokens accepted per target
            acc = dd[dd["accepted"].notna()]                       # verification (Spec-Bench's mean accepted tokens)
            row["accepted_per_verification"] = acc["accepted"].sum() / acc["iterations"].sum()
            row["draft_ms"] = 1e3 * acc["draft_s"].median()
        rows.append(row)
    t = pd.DataFrame(rows)
    t["speedup"], t["speedup_decode"], t["reference"] = np.nan, np.nan, False
    # the AR row a speedup divides by: the teacher's AR (else the run's first AR row) of the same action tokens, so a
    # FAST row is compared with FAST AR, whose tokens are the same, and a bin row with bin AR
    kinds = t["action_tokens"].where(t["action_tokens"] != "-")
    for kind in kinds.dropna().unique() if kinds.notna().any() else [None]:
        same = t if kind is None else t[kinds == kind]
        ar = same[same["decoder"] == "ar"]
        base = ar[ar["model"] == "teacher"]
        if base.empty:                  # a run without the default teacher: its first AR row is the reference
            base = ar.head(1)
        rows_of = t.index if kind is None or kinds.nunique() == 1 else same.index
        t.loc[rows_of, "speedup"] = t.loc[rows_of, "tok_s_mean"] / (base["tok_s_mean"].iloc[0] if len(base) else np.nan)
        t.loc[rows_of, "speedup_decode"] = t.loc[rows_of, "tok_s_decode_mean"] / (
            base["tok_s_decode_mean"].iloc[0] if len(base) else np.nan)
        t.loc[base.index, "reference"] = True        # the AR row(s) the speedups divide by
    return t


def loop_table(eps: pd.DataFrame, decs: pd.DataFrame, t: pd.DataFrame) -> pd.DataFrame:
    """Under a latency model: per method (t's rows, in t's order) the modelled call time, the delay in control
    steps, what the delays cost per episode (hold steps, stale actions dropped, actions replaced), the real task
    time and success; empty for a run without a clock."""
    if "delay_steps" not in decs or "task_time_s" not in eps:
        return pd.DataFrame()
    rows = []
    for label in t["method"]:
        e, d = eps[eps["method"] == label], decs[decs["method"] == label]
        k, n = int(e["success"].sum()), len(e)
        lo, hi = wilson(k, n)
        solved = e.loc[e["success"].astype(bool), "task_time_s"]
        rows.append({"method": label, "call_ms_model": 1e3 * d["delay_s"].median(),
                     "delay_steps": d["delay_steps"].mean(), "delay_steps_max": d["delay_steps"].max(),
                     "hold_steps": e["hold_steps"].mean(), "stale_dropped": e["stale_dropped"].mean(),
                     "superseded": d.groupby(["task", "episode"])["superseded"].sum().mean(),
                     "executed_per_call": d["executed"].mean(), "task_time_s": e["task_time_s"].mean(),
                     "task_time_solved_s": solved.mean() if len(solved) else math.nan,
                     "success": k / n, "success_lo": lo, "success_hi": hi, "episodes": n})
    return pd.DataFrame(rows)


def loop_markdown(lt: pd.DataFrame) -> str:
    head = ["method", "call ms (latency model)", "delay steps mean", "max", "hold steps / episode",
            "stale dropped / episode", "replaced / episode", "executed / call", "task s (solved)", "task s (all)",
            "success [95% CI]", "episodes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in lt.to_dict("records"):
        lines.append("| " + " | ".join([
            r["method"], cell(r["call_ms_model"], ".1f"), cell(r["delay_steps"], ".2f"),
            cell(r["delay_steps_max"], ".0f"),
            cell(r["hold_steps"], ".1f"), cell(r["stale_dropped"], ".1f"), cell(r["superseded"], ".1f"),
            cell(r["executed_per_call"], ".2f"), cell(r["task_time_solved_s"], ".2f"), cell(r["task_time_s"], ".2f"),
            success_ci(r), str(r["episodes"])]) + " |")
    return "\n".join(lines)


def task_table(eps: pd.DataFrame, order=None, tasks=None) -> pd.DataFrame:
    """One row per (method, task): methods in the run's order with AR first, tasks in the run's order."""
    rows = []
    ar = set(eps.loc[eps["decoder"] == "ar", "method"]) if "decoder" in eps else set()
    methods = in_run_order(eps["method"], order, ar)
    task_rank = {t: i for i, t in enumerate(tasks or [])}
    for label in methods:
        own = eps[eps["method"] == label]
        for task in sorted(dict.fromkeys(own["task"]), key=lambda t: task_rank.get(t, len(task_rank))):
            e = own[own["task"] == task]
            k, n = int(e["success"].sum()), len(e)
            lo, hi = wilson(k, n)
            rows.append({"method": label, "task": task, "success": k / n, "success_lo": lo, "success_hi": hi,
                         "episodes": n, "steps": e["steps"].mean(), "subgoals": e["subgoals"].mean(),
                         "wall_s": e["wall_s"].mean()})
    return pd.DataFrame(rows)


def to_markdown(t: pd.DataFrame) -> str:
    has_agree = "agreement_ar" in t
    has_ceiling = "ceiling_share" in t and t["ceiling_share"].notna().any()
    has_spec = "accepted_per_verification" in t
    has_calls = "forward_calls" in t and t["forward_calls"].notna().any()
    head = ["method", "model", "tok/s mean", "min", "max", "speedup", "tok/s decode-only", "speedup decode-only",
            "chunk Hz", "action Hz", "iterations"] + (["forward calls"] if has_calls else []) + \
        ["fixed", "fixed|in", "success [95% CI]", "subgoals", "episodes"] + \
        (["% of ceiling"] if has_ceiling else []) + (["agreement ar"] if has_agree else []) + \
        (["accepted/verification", "draft ms"] if has_spec else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in t.itertuples():
        cells = [r.method, r.model, cell(r.tok_s_mean), cell(r.tok_s_min), cell(r.tok_s_max),
                 cell(r.speedup, ".2f", "x"),
                 cell(r.tok_s_decode_mean), cell(r.speedup_decode, ".2f", "x"), cell(r.chunk_hz),
                 cell(r.hz), cell(r.iterations, ".2f"), *([cell(r.forward_calls, ".2f")] if has_calls else []),
                 cell(r.fixed_tokens, ".2f"), cell(r.fixed_by_input, ".2f"),
                 f"{100 * r.success:.1f} [{100 * r.success_lo:.1f}, {100 * r.success_hi:.1f}]", cell(r.subgoals, ".2f"),
                 str(r.episodes)]
        if has_ceiling:
            cells.append(cell(100 * r.ceiling_share, ".0f", "%"))
        if has_agree:
            cells.append(cell(getattr(r, "agreement_ar"), ".3f"))
        if has_spec:
            cells += [cell(r.accepted_per_verification, ".2f"), cell(r.draft_ms, ".2f")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def error_line(eps: pd.DataFrame, t: pd.DataFrame) -> str | None:
    """How many episodes an error ended (counted as failures in the table), per method with its first reason."""
    if "error" not in eps or not eps["error"].notna().any():
        return None
    failed = eps[eps["error"].notna()]
    first = lambda m: " ".join(str(failed.loc[failed["method"] == m, "error"].iloc[0]).split())[:120]  # noqa: E731
    per = [f"{m}: {int((failed['method'] == m).sum())} ({first(m)})" for m in t["method"]
           if (failed["method"] == m).any()]
    return f"{len(failed)} episode(s) ended by an error, counted as failures: " + "; ".join(per)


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
    import matplotlib  # only where plots are drawn (--no-plots never loads it)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # pyplot (~0.4 s): as above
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
    def grid_cell(model, sigma):
        if sigma is None:
            r = t[(t["model"] == model) & t["decoder"].isin(JACOBI_DECODERS)]
        else:
            r = t[(t["model"] == model) & t["decoder"].isin(["early_exit", "ceed"]) & (t["sigma"] == sigma)]
        r = r[~r["method"].str.contains("init=")] if "method" in r else r   # the seed's grid: random guesses
        if r.empty:
            return None
        r = r.iloc[0]
        share = r.get("ceiling_share", math.nan)
        return (f"{cell(r['tok_s_mean'], '.0f')} | {cell(r.get('tok_s_decode_mean', math.nan), '.0f')} | "
                f"{cell(r['speedup'], '.2f', 'x')} | {cell(100 * share, '.0f', '%')} | "
                f"{cell(r['iterations'], '.2f')} | {success_ci(r)}")
    half = "tok/s | decode-only tok/s | speedup | % of ceiling | iterations | success [95% CI]"
    lines = [f"| exit point | teacher {half} | student {half} |", "|---|" + "---|" * 12]
    # the teacher is the model of the run's AR row (else the one not called student); the student the other one,
    # so a named student (e.g. --methods ... 'ceed(sigma=16)@student_states') gets the table too
    # (only models with exit-point rows count: a one_forward row on student_fused beside them is no third model)
    models = list(t.loc[t["decoder"].isin(JACOBI_DECODERS + ("early_exit", "ceed")), "model"].unique())
    ar_models = list(t.loc[t["decoder"] == "ar", "model"].unique())
    teachers = ar_models if len(ar_models) == 1 else [m for m in models if m != "student"]
    students = [m for m in models if m not in teachers]
    if len(teachers) != 1 or len(students) != 1:
        return None
    lines.insert(0, f"teacher = {teachers[0]}, student = {students[0]}\n")
    held = [s for s in EXIT_POINTS if grid_cell(teachers[0], s) is not None or grid_cell(students[0], s) is not None]
    if not held:
        return None
    for sigma in [None, *held]:
        a, b = grid_cell(teachers[0], sigma), grid_cell(students[0], sigma)
        if a is None or b is None:
            return None
        lines.append(f"| {'none' if sigma is None else sigma} | {a} | {b} |")
    return "\n".join(lines)


def write_summary(out: str | Path, meta: dict | None = None, with_plots: bool = True) -> str:
    out = Path(out)
    meta = meta or json.loads((out / "meta.json").read_text())
    eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    c = meta["config"]
    t, tt = method_table(eps, decs, c.get("methods")), task_table(eps, c.get("methods"), c.get("tasks"))
    ceil = ceiling_table(eps, decs, t)
    t = with_shares(t, ceil)
    loop = loop_table(eps, decs, t)
    if len(loop):                       # the in-the-loop columns in summary.csv too (success is t's already)
        t = t.merge(loop.drop(columns=["success", "success_lo", "success_hi", "episodes"]), on="method", how="left")
    t.to_csv(out / "summary.csv", index=False)
    tt.to_csv(out / "summary_tasks.csv", index=False)
    parts = [f"## {c['suite']}: {len(c['tasks'])} task(s) x {c['episodes']} episode(s), {c['workers']} worker(s)"
             + (f", executing the first {c['execute']} action(s) of each chunk" if c.get("execute") else ""),
             to_markdown(t)]
    if "accepted_per_verification" in t:
        parts.append(SPECULATIVE_NOTE)
    errors = error_line(eps, t)
    if errors:
        parts.append(errors)
    if len(loop):
        parts += [f"In the loop: {describe(c.get('clock'))}:", loop_markdown(loop), LOOP_DEFINITIONS]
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
