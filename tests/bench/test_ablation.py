"""bench.report.ablation: each student's settings from its checkpoint record beside its own Jacobi row of the run, and the
reference rows are the methods on the teacher the students record (not a model that happens to be named teacher)."""
import json
import shutil
from pathlib import Path

import pandas as pd
import pytest

from bench.report.ablation import ablation_rows, main


def _student(tmp_path, name, w, teacher="models/checkpoints/suiteX/teacher_state"):
    d = tmp_path / name
    d.mkdir()
    rec = {"labels": "mixed", "w": w, "consistency": True, "steps": 100, "teacher": teacher,
           "val_jacobi_passes": {"teacher": 6.0, "student": 5.0 - w}}
    (d / "config.json").write_text(json.dumps({"record": rec}))
    return str(d)


def _summary(a, b):
    row = dict(iterations=0.0, fixed_tokens=1.0, fixed_by_input=2.0, speedup=1.0, success=0.5, success_lo=0.4,
               success_hi=0.6, episodes=10)
    rows = [("ar@teacher", "ar", "teacher", 27.0, 1.0), ("ar@teacher_state", "ar", "teacher_state", 27.0, 1.0),
            ("jacobi@teacher_state", "jacobi", "teacher_state", 7.0, 1.8),
            (f"ceed(sigma=16)@{a}", "early_exit", a, 9.0, 9.0),          # not a Jacobi row: never picked
            (f"jacobi@{a}", "jacobi", a, 5.5, 2.1), (f"consistency@{b}", "consistency", b, 4.5, 2.5)]
    return pd.DataFrame([{**row, "method": m, "decoder": d, "model": mo, "iterations": it, "speedup": sp}
                         for m, d, mo, it, sp in rows])


def test_rows_take_each_students_record_and_its_jacobi_row(tmp_path):
    a, b = _student(tmp_path, "w1", 1.0), _student(tmp_path, "w0.1", 0.1)
    t = ablation_rows(_summary(a, b), [a, b])
    assert t["student"].tolist() == ["w1", "w0.1"] and t["w"].tolist() == [1.0, 0.1]
    assert t["iterations"].tolist() == [5.5, 4.5] and t["speedup"].tolist() == [2.1, 2.5]
    assert t["val passes student"].tolist() == [4.0, 4.9]
    with pytest.raises(KeyError, match="no Jacobi row for student"):
        ablation_rows(_summary(a, a), [b])


def test_reference_rows_are_the_students_teacher(tmp_path):
    a, b = _student(tmp_path, "w1", 1.0), _student(tmp_path, "w0.1", 0.1)
    run = tmp_path / "run"
    run.mkdir()
    _summary(a, b).to_csv(run / "summary.csv", index=False)
    assert main(["--suite", "suiteX", "--run", str(run), "--students", a, b]) == 0
    md = (run / "ablation.md").read_text()
    ref = md.split("Reference rows of the same run:")[1]
    assert "ar@teacher_state" in ref and "jacobi@teacher_state" in ref and "- ar@teacher:" not in ref
    assert len(pd.read_csv(run / "ablation.csv")) == 2


def test_a_committed_run_makes_its_table_from_its_own_records(tmp_path):
    """results/<suite>/ablation on a clone: the students' folders (under runs/) are not there, meta.json's records
    are; a name the run did not record is refused, naming the ones it did."""
    a, b = _student(tmp_path, "w1", 1.0), _student(tmp_path, "w0.1", 0.1)
    run = tmp_path / "run"
    run.mkdir()
    _summary(a, b).to_csv(run / "summary.csv", index=False)
    record = lambda s: json.loads((Path(s) / "config.json").read_text())["record"]     # noqa: E731
    models = {f"jacobi@{Path(s).name}": {"path": s, "record": record(s)} for s in (a, b)}
    (run / "meta.json").write_text(json.dumps({"config": {"suite": "suiteX"}, "models": models}))
    for s in (a, b):
        shutil.rmtree(s)
    assert main(["--suite", "suiteX", "--run", str(run), "--students", "w1", "w0.1"]) == 0
    assert "| w0.1 | mixed | 0.1 |" in (run / "ablation.md").read_text()
    assert main(["--suite", "suiteX", "--run", str(run), "--students", "w5"]) == 2
    assert main(["--suite", "suiteY", "--run", str(run), "--students", "w1"]) == 2
