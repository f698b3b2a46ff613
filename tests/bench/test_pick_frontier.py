"""bench/report/pick_frontier.py: the rule that picks issue 25's best exact and best lossy decoder from a run folder."""
from pathlib import Path

import pandas as pd
import pytest

from bench.report import pick_frontier


def _run(tmp_path, rows, outcomes):
    """A run folder: summary.csv rows (method, decoder, model, speedup) and per-method outcomes over 20 episodes."""
    cols = dict(speedup_decode=1.0, tok_s_mean=100.0, tok_s_decode_mean=100.0, hz=10.0, ceiling_share=0.5,
                ceiling=4.0, iterations=1.0, success=0.5, success_lo=0.3, success_hi=0.7, episodes=20)
    tmp_path.mkdir(parents=True, exist_ok=True)
    pd.DataFrame([{**cols, **r} for r in rows]).to_csv(tmp_path / "summary.csv", index=False)
    eps = [{"suite": "s", "task": "t", "episode": e, "seed": e, "method": m, "success": bool(o[e]), "steps": 50 + e,
            "error": None}
           for m, o in outcomes.items() for e in range(20)]
    pd.DataFrame(eps).to_parquet(tmp_path / "episodes.parquet")
    return tmp_path


AR = [1] * 15 + [0] * 5


def test_fastest_within_the_margin_and_ties_go_to_success(tmp_path):
    rows = [dict(method="ar@teacher", decoder="ar", model="teacher", speedup=1.0),
            dict(method="jacobi@teacher", decoder="jacobi", model="teacher", speedup=1.4),
            dict(method="jacobi(init=prev)@teacher", decoder="jacobi", model="teacher", speedup=2.0),
            dict(method="fast@teacher", decoder="early_exit", model="teacher", speedup=5.0),     # loses 5 of 20
            dict(method="one@a", decoder="early_exit", model="a", speedup=4.0),                  # loses 1 of 20
            dict(method="one@b", decoder="early_exit", model="b", speedup=3.9)]                  # a tie, wins 1
    out = {"ar@teacher": AR, "jacobi@teacher": AR, "jacobi(init=prev)@teacher": AR,
           "fast@teacher": [0] * 5 + AR[5:], "one@a": AR[:14] + [0] * 6, "one@b": AR[:15] + [1] + [0] * 4}
    res = pick_frontier.pick([_run(tmp_path, rows, out)], "ar@teacher", margin=10.0)
    assert res["best_exact"] == "jacobi(init=prev)@teacher"
    assert res["best_lossy"] == "one@b"                    # fast@teacher is -25 points; one@a and one@b tie on speed
    assert pick_frontier.pick([tmp_path], "ar@teacher", margin=10.0, tie=0.0)["best_lossy"] == "one@a"
    md = pick_frontier.markdown(res)
    assert md.count("\n") == len(rows) + 2 and "(reference)" in md and "exact" in md


def test_an_exact_decoder_whose_outcomes_differ_is_a_bug(tmp_path):
    rows = [dict(method="ar@teacher", decoder="ar", model="teacher", speedup=1.0),
            dict(method="jacobi@teacher", decoder="jacobi", model="teacher", speedup=1.4)]
    run = _run(tmp_path, rows, {"ar@teacher": AR, "jacobi@teacher": [0] + AR[1:]})
    with pytest.raises(SystemExit, match="exact by construction but 1 episodes differ"):
        pick_frontier.pick([run], "ar@teacher", margin=3.0)


def test_bad_inputs_are_refused_in_one_line(tmp_path):
    with pytest.raises(SystemExit, match="has no summary.csv or episodes.parquet"):
        pick_frontier.pick([tmp_path], "ar@teacher", margin=3.0)
    rows = [dict(method="ar@teacher", decoder="ar", model="teacher", speedup=1.0)]
    run = _run(tmp_path, rows, {"ar@teacher": AR})
    with pytest.raises(SystemExit, match="is not a method of .*valid: ar@teacher"):
        pick_frontier.pick([run], "ar@student", margin=3.0)


def test_a_method_in_two_runs_counts_once_if_its_outcomes_agree(tmp_path):
    ar = dict(method="ar@teacher", decoder="ar", model="teacher", speedup=1.0)
    one = dict(method="one@a", decoder="early_exit", model="a")
    first = _run(tmp_path / "first", [ar, {**one, "speedup": 4.0}], {"ar@teacher": AR, "one@a": AR})
    second = _run(tmp_path / "second", [ar, {**one, "speedup": 3.0}, dict(method="new@b", decoder="one_forward",
                                                                          model="b", speedup=3.5)],
                  {"ar@teacher": AR, "one@a": AR, "new@b": AR})
    res = pick_frontier.pick([first, second], "ar@teacher", margin=3.0)
    assert [c["method"] for c in res["candidates"]] == ["one@a", "new@b"]      # once, with the first run's speedup
    assert res["candidates"][0]["speedup"] == 4.0 and res["best_lossy"] == "one@a"
    assert len(res["rows"]) == 5                                                # every run's rows stay in the table
    other = _run(tmp_path / "other", [ar, {**one, "speedup": 3.0}], {"ar@teacher": AR, "one@a": [0] + AR[1:]})
    with pytest.raises(SystemExit, match="one@a is in .* other outcomes; valid: each method in one run"):
        pick_frontier.pick([first, other], "ar@teacher", margin=3.0)
