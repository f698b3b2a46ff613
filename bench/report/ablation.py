"""The distillation ablation table (the seed's Tables 4 and 5): each student's training settings from its checkpoint
record beside what its Jacobi decoding did in one evaluation run (same episodes for every row).

    python -m bench.report.ablation --suite metaworld --run results/metaworld/ablation \
        --students student runs/ablation/metaworld/labels_teacher ... --out results/metaworld/ablation/ablation.md
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from bench.methods import checkpoint_path
from bench.report.summary import JACOBI_DECODERS, success_ci


def student_record(suite: str, student: str) -> dict:
    return json.loads((checkpoint_path(suite, student) / "config.json").read_text())["record"]


def model_names(summary: pd.DataFrame) -> pd.Series:
    """Each row's model as a bare checkpoint name (rows name shipped models by name, others by folder)."""
    return summary["model"].map(lambda m: Path(str(m)).name)


def ablation_rows(suite: str, summary: pd.DataFrame, students: list[str]) -> pd.DataFrame:
    """One row per student: its checkpoint record's settings and its Jacobi row of the run's `summary`."""
    rows = []
    names = model_names(summary)
    for s in students:
        rec = student_record(suite, s)
        name = Path(s).name
        hit = summary[(names == name) & summary["decoder"].isin(JACOBI_DECODERS)]
        if hit.empty:
            raise KeyError(f"the run has no Jacobi row for student {s!r}; its methods: {summary['method'].tolist()}")
        r = hit.iloc[0]
        vp = rec.get("val_jacobi_passes", {})
        rows.append({"student": name, "labels": rec.get("labels"), "w": rec.get("w"),
                     "consistency": rec.get("consistency"), "steps": rec.get("steps"),
                     "val passes teacher": vp.get("teacher"), "val passes student": vp.get("student"),
                     "iterations": r["iterations"], "fixed": r["fixed_tokens"],
                     "fixed_by_input": r.get("fixed_by_input", float("nan")), "speedup": r["speedup"],
                     "success": r["success"], "success_lo": r["success_lo"], "success_hi": r["success_hi"],
                     "episodes": r["episodes"]})
    return pd.DataFrame(rows)


def to_markdown(t: pd.DataFrame, reference: pd.DataFrame) -> str:
    lines = ["| student | labels | w | L_C | steps | val passes (teacher -> student) | iterations | fixed | "
             "fixed|in | speedup vs AR | success [95% CI] | episodes |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for _, r in t.iterrows():
        lines.append(f"| {r['student']} | {r['labels']} | {r['w']:g} | {'on' if r['consistency'] else 'off'} | "
                     f"{r['steps']} | {r['val passes teacher']:.2f} -> {r['val passes student']:.2f} | "
                     f"{r['iterations']:.2f} | {r['fixed']:.2f} | {r['fixed_by_input']:.2f} | {r['speedup']:.2f}x | {success_ci(r)} | "
                     f"{r['episodes']} |")
    lines += ["", "Reference rows of the same run:", ""]
    for _, r in reference.iterrows():
        lines.append(f"- {r['method']}: iterations {r['iterations']:.2f}, speedup {r['speedup']:.2f}x, success "
                     f"{success_ci(r)}")
    lines += ["", "val passes = mean Jacobi forward passes per chunk on the held-out demonstration observations (from the "
              "checkpoint record); iterations, fixed tokens (fixed|in: by the pass's input, see the run's summary.md), speedup (mean tok/s over ar@teacher's) and success come "
              "from the evaluation run's summary.csv."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--run", required=True, help="the evaluation run folder (its summary.csv)")
    ap.add_argument("--students", nargs="+", required=True, help="student, or checkpoint folders")
    ap.add_argument("--out", help="markdown file (default <run>/ablation.md)")
    a = ap.parse_args(argv)
    run = Path(a.run)
    summary = pd.read_csv(run / "summary.csv")
    t = ablation_rows(a.suite, summary, a.students)
    # reference rows: the methods on the students' own teacher (recorded in each student's checkpoint)
    teachers = {Path(student_record(a.suite, s)["teacher"]).name for s in a.students}
    md = to_markdown(t, summary[model_names(summary).isin(teachers)])
    out = Path(a.out or run / "ablation.md")
    out.write_text(md)
    t.to_csv(out.with_suffix(".csv"), index=False)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
