"""The one-pass ceiling, the speed columns, the tables' cells and the frontier's labels, on hand-built run rows
(bench.report)."""
import math

import numpy as np
import pandas as pd
import pytest

from bench.report.ceiling import ceiling_markdown, ceiling_meta, ceiling_table, with_shares
from bench.report.frontier import clusters, frontier_plot, shared_label, sigma_plot, speed_axis
from bench.report.summary import exit_point_markdown, method_table, to_markdown


def _rows():
    eps, decs = [], []
    for label, dec, sigma, model, lat, pre, deco in (("ar@teacher", "ar", None, "teacher", 10.0, 2.0, 7.7),
                                                      ("ceed(sigma=1)@student", "early_exit", 1, "student", 3.5, 2.0, 1.2)):
        for ep, (p, s, b) in enumerate(((2.0, 0.5, 1.0), (2.2, 0.6, 1.1), (1.8, 0.4, 0.9))):   # medians 2, 0.5, 1
            eps.append({"method": label, "decoder": dec, "sigma": sigma, "model": model, "task": "t", "episode": ep,
                        "success": True, "subgoals": 1, "loop_hz": 1.0, "error": None, "steps": 4, "wall_s": 1.0,
                        "calib_prefill_s": p / 1e3, "calib_step_s": s / 1e3, "calib_block_s": b / 1e3})
            decs.append({"method": label, "task": "t", "episode": ep, "tokens": 16, "actions": 4,
                         "latency_s": lat / 1e3, "prefill_s": pre / 1e3, "decode_s": deco / 1e3, "iterations": 1,
                         "fixed_tokens": 0, "fixed_by_input": 0})
    return pd.DataFrame(eps), pd.DataFrame(decs)


def test_ceiling_is_ar_call_over_one_pass_and_shares_follow():
    eps, decs = _rows()
    t = method_table(eps, decs)
    ceil = ceiling_table(eps, decs, t)
    one_pass = 2.0 + 1.0 + 0.3                                   # prefill + block + (10 - 2 - 7.7) overhead, ms
    assert ceil.set_index("model")["one_pass_ms"].to_dict() == pytest.approx({"teacher": one_pass, "student": one_pass})
    assert ceil["ceiling"].tolist() == pytest.approx([10.0 / one_pass] * 2)
    assert ceil["ar_modelled_ms"].iloc[0] == pytest.approx(2.0 + 15 * 0.5 + 0.3)
    assert ceil["ceiling_modelled"].iloc[0] == pytest.approx((2.0 + 15 * 0.5 + 0.3) / one_pass)
    t = with_shares(t, ceil)
    r = t.set_index("method")
    assert r.loc["ceed(sigma=1)@student", "speedup"] == pytest.approx(10.0 / 3.5)
    assert r.loc["ceed(sigma=1)@student", "ceiling_share"] == pytest.approx((10.0 / 3.5) / (10.0 / one_pass))
    assert r.loc["ar@teacher", "tok_s_decode_mean"] == pytest.approx(16 / 8e-3)        # prefill excluded
    assert r.loc["ceed(sigma=1)@student", "speedup_decode"] == pytest.approx(8.0 / 1.5)
    assert r.loc["ar@teacher", "chunk_hz"] == pytest.approx(100.0) and r.loc["ar@teacher", "hz"] == pytest.approx(400.0)
    meta = ceiling_meta(ceil, t)
    assert meta["models"]["student"]["ceiling"] == pytest.approx(10.0 / one_pass)
    assert meta["methods"]["ceed(sigma=1)@student"]["ceiling_share"] == pytest.approx(r.loc["ceed(sigma=1)@student", "ceiling_share"])
    assert "% of ceiling" in to_markdown(t) and "| 94% |" in to_markdown(t)    # (10/3.5) / (10/3.3) = 0.943


def test_no_ceiling_without_calibration_or_reference():
    eps, decs = _rows()
    t = method_table(eps, decs)
    assert ceiling_table(eps.drop(columns=["calib_block_s"]), decs, t).empty     # a run recorded before calibration
    only_student = eps["method"] != "ar@teacher"
    t2 = method_table(eps[only_student], decs[decs["method"] != "ar@teacher"])
    c2 = ceiling_table(eps[only_student], decs[decs["method"] != "ar@teacher"], t2)
    assert c2["one_pass_ms"].iloc[0] == pytest.approx(3.3) and math.isnan(c2["ceiling"].iloc[0])
    assert "% of ceiling" not in to_markdown(with_shares(t2, c2))


def test_exit_point_grid_holds_sigma_below_four():
    rows = [{"model": m, "decoder": d, "sigma": s, "tok_s_mean": 100.0, "tok_s_decode_mean": 150.0, "speedup": 1.0,
             "ceiling_share": 0.5, "iterations": 5.0, "success": 0.9, "success_lo": 0.8, "success_hi": 0.95}
            for m, dj, de in (("teacher", "jacobi", "early_exit"), ("student", "consistency", "ceed"))
            for d, s in [(dj, float("nan"))] + [(de, s) for s in (16, 12, 8, 4, 3, 2, 1)]]
    md = exit_point_markdown(pd.DataFrame(rows))
    assert [line.split(" | ")[0] for line in md.splitlines()[4:]] == ["| none", "| 16", "| 12", "| 8", "| 4", "| 3",
                                                                       "| 2", "| 1"]
    assert "| 100 | 150 | 1.00x | 50% | 5.00 |" in md
    assert exit_point_markdown(pd.DataFrame(rows[:-1])) is None          # the student lacks sigma = 1
    # other initial guesses in the same run (frontier rows) are other methods: the grid keeps the seed's random one
    labelled = [{**r, "method": f"{r['decoder']}({r['sigma']})@{r['model']}"} for r in rows]
    prev = [{**r, "method": r["method"] + "init=prev", "tok_s_mean": 999.0} for r in labelled]
    assert exit_point_markdown(pd.DataFrame(prev + labelled)) == md


def test_tables_follow_the_run_order_with_ar_first_and_blank_what_does_not_apply():
    eps, decs = _rows()
    fused = [{**r, "method": "one_forward(sigma=1)@student", "decoder": "one_forward"} for r in eps.to_dict("records")
             if r["method"] != "ar@teacher"]
    fused_decs = [{**r, "method": "one_forward(sigma=1)@student"} for r in decs.to_dict("records")
                  if r["method"] != "ar@teacher"]
    # the journal holds the rows in the order workers finished them: AR last here
    eps = pd.concat([pd.DataFrame(fused), eps.iloc[::-1]], ignore_index=True)
    decs = pd.concat([pd.DataFrame(fused_decs), decs], ignore_index=True)
    given = ["ceed(sigma=1)@student", "one_forward(sigma=1)@student", "ar@teacher"]
    t = method_table(eps, decs, given)
    assert t["method"].tolist() == ["ar@teacher", "ceed(sigma=1)@student", "one_forward(sigma=1)@student"]
    one = t.set_index("method").loc["one_forward(sigma=1)@student"]
    assert math.isnan(one["tok_s_decode_mean"]) and math.isnan(one["speedup_decode"])     # its prefill is its call
    row = next(ln for ln in to_markdown(t).splitlines() if ln.startswith("| one_forward"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[5] == "2.86x" and cells[6] == "" and cells[7] == ""
    assert method_table(eps, decs)["method"].iloc[0] == "ar@teacher"          # without the list: AR first still


def test_without_an_ar_row_speedups_and_ceilings_are_blank_not_nan():
    eps, decs = _rows()
    keep = eps["method"] != "ar@teacher"
    t = method_table(eps[keep], decs[decs["method"] != "ar@teacher"])
    ceil = ceiling_table(eps[keep], decs[decs["method"] != "ar@teacher"], t)
    text = to_markdown(with_shares(t, ceil)) + "\n" + ceiling_markdown(ceil)
    assert "nan" not in text and "-x" not in text and "| 3.300 |" in text, text
    assert "| 2.97x |" in text                        # the modelled ceiling is still there: (2 + 15 x 0.5 + 0.3) / 3.3


def test_coinciding_frontier_points_share_one_label():
    assert shared_label(["early_exit(σ=16)", "early_exit(σ=12)", "early_exit(σ=8)"]) == "early_exit(σ=16 | 12 | 8)"
    assert shared_label(["jacobi", "early_exit(σ=16)", "early_exit(σ=8)"]) == "jacobi / early_exit(σ=16 | 8)"
    assert shared_label(["fastv(k=2,ratio=0.5)", "fastv(k=1,ratio=0.5)"]) == "fastv(k=2 | 1,ratio=0.5)"
    assert shared_label(["jacobi", "jacobi(init=prev)"]) == "jacobi | jacobi(init=prev)"
    assert shared_label(["ar"]) == "ar"
    x, y = np.array([1.37, 1.39, 1.40, 1.75, 0.97]), np.array([92.0, 92.0, 92.0, 93.0, 92.0])
    assert sorted(map(sorted, clusters(x, y, 2.0, 12.0))) == [[0, 1, 2], [3], [4]]


def test_plots_of_a_decoder_alone_have_no_ar_to_divide_by(tmp_path):
    """A lone Jacobi row (its sigma None, the column of object type): the exit-point plot and a frontier against
    tok/s are drawn (this crashed in sigma_plot on int(None))."""
    t = pd.DataFrame([{"method": "jacobi@teacher", "decoder": "jacobi", "sigma": None, "model": "teacher",
                       "tokens": 16, "tok_s_mean": 4000.0, "speedup": math.nan, "success": 1.0, "success_lo": 0.2,
                       "success_hi": 1.0, "ceiling": math.nan}])
    assert speed_axis(t)[0] == "tok_s_mean"
    assert sigma_plot(tmp_path / "s.png", t).stat().st_size > 0
    assert frontier_plot(tmp_path / "f.png", t).stat().st_size > 0


def test_errors_are_counted_where_the_rows_say_so_and_runs_without_the_column_read_none():
    from bench.report.summary import error_line
    eps, decs = _rows()
    assert method_table(eps.drop(columns=["error"]), decs)["errors"].tolist() == [0, 0]    # rows before the column
    eps.loc[4, "error"] = "RuntimeError: the simulation\nbecame unstable"
    t = method_table(eps, decs)
    assert t["errors"].tolist() == [0, 1]
    assert error_line(eps, t) == ("1 episode(s) ended by an error, counted as failures: ceed(sigma=1)@student: 1 "
                                  "(RuntimeError: the simulation became unstable)")           # one line
    assert error_line(eps.assign(error=None), t) is None
