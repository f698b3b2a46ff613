"""Success per forward call (bench/report/calls.py): calls counted alike for every family (the prefill, fused or
not, and a draft's passes: the policy's `forward_calls`), the best method within each budget, paired against AR;
and the frontier preset."""
import pandas as pd
import pytest

from bench.methods import preset
from bench.report import calls
from bench.report.frontier import FAMILY_ORDER
from decoders.base import FAMILIES


def test_the_reports_list_the_decoders_families_in_their_order():
    assert FAMILY_ORDER == FAMILIES


def frames():
    """Three methods over the same 10 episodes: AR (16 calls), CEED sigma=1 (prefill + 1), parallel (one fused
    call), speculative (fused, 2 verifications + 1 draft pass)."""
    spec = {"ar@teacher": ("ar", 16, 0.9, "autoregressive"), "ceed(sigma=1)@student": ("ceed", 2, 0.8,
            "consistency early exit"), "parallel@diffusion": ("parallel", 1, 0.7, "discrete diffusion"),
            "speculative(draft=student)@teacher": ("speculative", 3, 0.9, "speculative")}
    eps, decs = [], []
    for m, (dec, calls_, rate, family) in spec.items():
        for e in range(10):
            eps.append({"method": m, "decoder": dec, "family": family, "suite": "metaworld", "task": "reach",
                        "episode": e, "seed": e, "success": e < 10 * rate, "error": None})
            for step in (0, 4):
                decs.append({"method": m, "task": "reach", "episode": e, "step": step, "tokens": 16,
                             "forward_calls": calls_})
    return pd.DataFrame(eps), pd.DataFrame(decs)


def test_the_best_method_within_each_budget_is_chosen_per_family():
    eps, decs = frames()
    t = calls.method_calls(decs, eps).set_index("method")
    assert t.loc["ar@teacher", "calls"] == 16 and t.loc["ceed(sigma=1)@student", "calls"] == 2
    assert t.loc["parallel@diffusion", "calls"] == 1 and t.loc["speculative(draft=student)@teacher", "calls"] == 3
    assert t.loc["ceed(sigma=1)@student", "family"] == "consistency early exit"
    table = calls.calls_table(t.reset_index(), eps, budgets=(1, 2, 4))
    cell = table.set_index(["family", "budget"])
    assert pd.isna(cell.loc[("consistency early exit", 1), "method"])
    assert cell.loc[("consistency early exit", 2), "method"] == "ceed(sigma=1)@student"
    assert cell.loc[("discrete diffusion", 1), "method"] == "parallel@diffusion"
    assert cell.loc[("discrete diffusion", 1), "diff"] == pytest.approx(-20.0)       # 7 of 10 against AR's 9
    assert pd.isna(cell.loc[("speculative", 2), "method"])
    assert cell.loc[("speculative", 4), "method"] == "speculative(draft=student)@teacher"
    text = calls.calls_markdown(table, t.reset_index())
    assert "| discrete diffusion | 70.0% [" in text and "vs `ar@teacher`" in text


def test_the_command_writes_the_table_and_refuses_bad_input(tmp_path, capsys):
    eps, decs = frames()
    eps.to_parquet(tmp_path / "episodes.parquet")
    decs.to_parquet(tmp_path / "decodes.parquet")
    assert calls.main([str(tmp_path)]) == 0 and (tmp_path / "calls.md").is_file()
    capsys.readouterr()
    assert calls.main([str(tmp_path), "--budgets", "0,2"]) == 2
    assert "positive integers" in capsys.readouterr().err
    assert calls.main([str(tmp_path), "--reference", "nope@teacher"]) == 2
    assert "is not a method of these runs" in capsys.readouterr().err
    assert calls.main([str(tmp_path / "missing")]) == 2


def test_the_frontier_preset_has_every_family_at_one_two_and_four_calls_on_metaworld():
    labels = [m.label for m in preset("frontier", "metaworld")]
    assert labels[0] == "ar@teacher" and "jacobi(init=prev)@teacher" in labels
    for want in ("speculative(draft=prev)@teacher", "ceed(sigma=1)@student", "one_forward(sigma=1)@student_fused",
                 "parallel@diffusion", "mask_predict(steps=4)@diffusion", "block_diffusion(block=1,steps=1)@diffusion"):
        assert want in labels, labels
    assert len(labels) == len(set(labels))


def test_the_policy_counts_forward_calls_alike_for_every_family():
    """AR: n (prefill + n - 1 steps); early exit at sigma = 1: prefill + 1; one_forward sigma = 1 and parallel: the
    one fused call; speculative with a loaded draft: its verifications + the draft's passes."""
    import numpy as np
    from conftest import tiny_model

    from bench.execution.policy import TokenPolicy
    from models.tokenizers import ActionTokenizer, InstructionTokenizer
    from suites import get_suite

    suite = get_suite("metaworld")
    task = suite.task("reach")
    tok, itok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0)), InstructionTokenizer(max_len=12)
    causal, chunk = tiny_model().eval(), tiny_model(attention="chunk").eval()
    obs, _ = task.make_env().reset(seed=suite.seed("reach", "eval", 0))
    cases = [(causal, "ar", {}, lambda r: r["forward_calls"] == 16),
             (causal, "early_exit", {"sigma": 1}, lambda r: r["forward_calls"] == 2),
             (causal, "one_forward", {"sigma": 1}, lambda r: r["forward_calls"] == 1),
             (chunk, "parallel", {}, lambda r: r["forward_calls"] == 1),
             (chunk, "block_diffusion", {"block": 1, "steps": 2}, lambda r: r["forward_calls"] == 8),
             (causal, "speculative", {"draft": tiny_model().eval()},
              lambda r: r["forward_calls"] == r["iterations"] + r["extra"]["draft_passes"]
              and r["extra"]["draft_passes"] == 1)]
    for model, name, opts, ok in cases:
        pol = TokenPolicy(model, tok, itok, name, opts)
        pol.reset(task, 0)
        pol.act(obs)
        assert ok(pol.last), (name, pol.last["forward_calls"], pol.last["iterations"])
