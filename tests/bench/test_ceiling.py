"""The one-pass ceiling and the speed columns, on hand-built run rows (the arithmetic of bench.report.ceiling/summary)."""
import math

import pandas as pd
import pytest

from bench.report.ceiling import ceiling_meta, ceiling_table, with_shares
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
