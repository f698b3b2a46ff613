"""Regression gates on the shipped checkpoints and the committed prefixes: the deterministic decode figures must
match results/regress/baseline.json, and the orderings the seed claims must hold. (Wall-clock ratios are checked by
`make bench-regress`, a benchmark, not here.)"""
import json
import re

import pytest

from bench.tools.regress import BASELINE, deterministic_figures, prefixes_path

BASE = json.loads(BASELINE.read_text()) if BASELINE.is_file() else {"suites": {}}
# Means may move by float32 ties (a 1-token and a block forward can disagree in the last bit on another CPU);
# on the machine that made the baseline they match exactly.
TOL = 0.05


def test_baseline_covers_metaworld():
    assert "metaworld" in BASE["suites"], "results/regress/baseline.json must hold the Meta-World baseline"


@pytest.fixture(scope="module", params=sorted(BASE["suites"]))
def figures(request):
    suite = request.param
    assert prefixes_path(suite).is_file()
    return suite, deterministic_figures(suite), BASE["suites"][suite]


def test_deterministic_figures_match_baseline(figures):
    suite, now, base = figures
    assert set(now) == set(base), f"{suite}: methods changed: {sorted(set(now) ^ set(base))}"
    for label, ref in base.items():
        f = now[label]
        assert f["iterations_mean"] == pytest.approx(ref["iterations_mean"], abs=TOL), (suite, label, "iterations")
        assert f["iterations_max"] <= ref["iterations_max"] + 1, (suite, label, "max iterations")
        assert f["fixed_tokens_mean"] == pytest.approx(ref["fixed_tokens_mean"], abs=TOL), (suite, label, "fixed")
        if "fixed_by_input_mean" in ref:
            assert f["fixed_by_input_mean"] == pytest.approx(ref["fixed_by_input_mean"], abs=TOL), (suite, label, "fixed|in")
        assert f["agreement_ar"] == pytest.approx(ref["agreement_ar"], abs=0.01), (suite, label, "agreement")


def test_orderings_the_seed_claims(figures):
    suite, now, base = figures
    assert now["jacobi"]["agreement_ar"] >= 0.99                    # Jacobi reproduces AR (float32 ties aside)
    for label, f in now.items():
        sigma = re.search(r"sigma=(\d+)", label)
        if sigma:
            assert f["iterations_max"] <= int(sigma[1]), (label, "early exit ran past sigma")
    assert now["jacobi"]["iterations_mean"] < now["ar"]["iterations_mean"]
    assert now["early_exit(sigma=1)"]["iterations_max"] == now["one_forward(sigma=1)"]["iterations_max"] == 1
    # a looser stop rule never needs more passes than Jacobi's, and stops the teacher earlier on these prefixes
    assert now["relaxed(tau=2)"]["iterations_mean"] < now["jacobi"]["iterations_mean"]
    if "consistency" in now:
        assert now["consistency"]["iterations_mean"] < now["jacobi"]["iterations_mean"]
        assert now["consistency"]["fixed_tokens_mean"] > now["jacobi"]["fixed_tokens_mean"]
        assert now["relaxed(tau=2)@student"]["iterations_mean"] <= now["consistency"]["iterations_mean"]
        # the consistency student is nearly a one-pass decoder: one pass agrees with AR better than the teacher's
        assert now["ceed(sigma=1)"]["agreement_ar"] > now["early_exit(sigma=1)"]["agreement_ar"]
    if "one_forward(sigma=1)@student_fused" in now:
        # trained for the fused pass (token 0 guessed too): its one pass agrees with AR better than the seed student's
        assert (now["one_forward(sigma=1)@student_fused"]["agreement_ar"]
                > now["one_forward(sigma=1)@student"]["agreement_ar"])
    if "consistency" in now:
        for label in ("ceed(sigma=16)", "ceed(sigma=8)", "ceed(sigma=2)", "ceed(sigma=1)"):
            assert now[label]["iteration_speedup"] >= base[label]["iteration_speedup"] - TOL
    if "parallel@diffusion" in now:
        # the diffusion decoders' calls are fixed by their settings, whatever the prefix
        for label, calls in (("parallel@diffusion", 1), ("mask_predict(steps=2)@diffusion", 2),
                             ("mask_predict(steps=4)@diffusion", 4), ("block_diffusion(block=1,steps=1)@diffusion", 4)):
            assert now[label]["iterations_mean"] == now[label]["iterations_max"] == calls, label
        # a second call refines: mask_predict at 2 calls agrees with the teacher's AR at least as well as 1 call
        assert now["mask_predict(steps=2)@diffusion"]["agreement_ar"] >= now["parallel@diffusion"]["agreement_ar"] - 0.02
