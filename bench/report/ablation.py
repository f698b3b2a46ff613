"""The distillation ablation table (the seed's Tables 4 and 5): each student's training settings from its checkpoint
record beside what its Jacobi decoding did in one evaluation run (same episodes for every row).

    python -m bench.report.ablation --suite metaworld --run results/metaworld/ablation \
        --students student runs/ablation/metaworld/labels_teacher ... --out results/metaworld/ablation/ablation.md

The records come from the run's meta.json, which holds the training record of every checkpoint it evaluated, so a
committed run makes its table on a clone that lacks the students' folders; a student the run did not record is read
from the checkpoint folder given.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from bench.report.cells import cell
from bench.report.summary import JACOBI_DECODERS, success_ci
from common.cli import Parser, Refused, command, output_path, refusing


def recorded_students(run: Path) -> dict[str, dict]:
    """The training records meta.json holds, by checkpoint folder name ({} for a run without one)."""
    meta = run / "meta.json"
    if not meta.is_file():
        return {}
    models = json.loads(meta.read_text()).get("models", {})
    return {Path(m["path"]).name: m["record"] for m in models.values() if "path" in m and "record" in m}


def student_record(student: str, recorded: dict[str, dict]) -> dict:
    """`student`'s training record: the run's, else its folder's config.json."""
    if Path(student).name in recorded:
        return recorded[Path(student).name]
    path = Path(student) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"--students {student}: the run recorded no checkpoint of that name and there is no "
                                f"checkpoint folder {student}; valid: {', '.join(recorded) or 'none recorded'}, or a "
                                "checkpoint folder")
    try:
        return json.loads(path.read_text())["record"]
    except (json.JSONDecodeError, KeyError) as e:
        raise ValueError(f"--students {student}: {path} holds no training record ({type(e).__name__}); valid: a "
                         "checkpoint written by training.distill") from e


def model_names(summary: pd.DataFrame) -> pd.Series:
    """Each row's model as a bare checkpoint name (rows name shipped models by name, others by folder)."""
    return summary["model"].map(lambda m: Path(str(m)).name)


def ablation_rows(summary: pd.DataFrame, students: list[str], recorded: dict[str, dict] | None = None) -> pd.DataFrame:
    """One row per student: its training record's settings (see student_record) and its Jacobi row of the run's
    `summary`."""
    rows = []
    names = model_names(summary)
    for s in students:
        rec = student_record(s, recorded or {})
        name = Path(s).name
        hit = summary[(names == name) & summary["decoder"].isin(JACOBI_DECODERS)]
        if hit.empty:
            raise KeyError(f"the run has no Jacobi row for student {s!r}; valid: a student with a Jacobi row in the "
                           f"run (its methods: {', '.join(summary['method'])})")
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
                     f"{r['steps']} | {cell(r['val passes teacher'], '.2f')} -> "
                     f"{cell(r['val passes student'], '.2f')} | {cell(r['iterations'], '.2f')} | "
                     f"{cell(r['fixed'], '.2f')} | {cell(r['fixed_by_input'], '.2f')} | "
                     f"{cell(r['speedup'], '.2f', 'x')} | {success_ci(r)} | {r['episodes']} |")
    lines += ["", "Reference rows of the same run:", ""]
    for _, r in reference.iterrows():
        lines.append(f"- {r['method']}: iterations {cell(r['iterations'], '.2f')}, speedup "
                     f"{cell(r['speedup'], '.2f', 'x')}, success {success_ci(r)}")
    lines += ["", "val passes = mean Jacobi forward passes per chunk on the held-out demonstration observations (from the "
              "checkpoint record); iterations, fixed tokens (fixed|in: by the pass's input, see the run's summary.md), speedup (mean tok/s over ar@teacher's) and success come "
              "from the evaluation run's summary.csv."]
    return "\n".join(lines) + "\n"


def parse_args(argv):
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--run", required=True, help="the evaluation run folder (its summary.csv)")
    ap.add_argument("--students", nargs="+", required=True, help="student, or checkpoint folders")
    ap.add_argument("--out", help="markdown file (default <run>/ablation.md)")
    return ap.parse_args(argv)


@command
def main(argv=None) -> int:
    a = parse_args(argv)
    run = Path(a.run)
    with refusing():                # everything is read and checked before the table is written
        if not (run / "summary.csv").is_file():
            raise Refused(f"--run {run}: no summary.csv there", "a run folder written by bench.run")
        ran = json.loads((run / "meta.json").read_text())["config"]["suite"] if (run / "meta.json").is_file() else None
        if ran not in (None, a.suite):
            raise Refused(f"--suite {a.suite}: the run {run} is of suite {ran!r}", f"--suite {ran}")
        out = output_path("--out", a.out or run / "ablation.md", "file")
        summary, recorded = pd.read_csv(run / "summary.csv"), recorded_students(run)
        t = ablation_rows(summary, a.students, recorded)
        # reference rows: the methods on the students' own teacher (recorded in each student's checkpoint)
        teachers = {Path(student_record(s, recorded).get("teacher", "?")).name for s in a.students}
    md = to_markdown(t, summary[model_names(summary).isin(teachers)])
    out.write_text(md)
    t.to_csv(out.with_suffix(".csv"), index=False)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
