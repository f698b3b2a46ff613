"""Speculative decoding (decoders/speculative.py): at r = 0 its output is the target's greedy AR token for token
(float64, >= 200 prefixes per draft, on our models and on a `transformers` one) whatever the draft (a random model,
an identical copy of the target, the previous chunk) and the continuation (then=jacobi, then=draft); an identical
copy decoding to its own fixed point is accepted whole in one verification; accepted counts and relaxed acceptance
on hand-built models; batch rows decode as alone; through the policy, the draft's instruction cache and the decode
rows' extra fields; the driver's refusals of a missing or unfit draft."""
import copy
from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
from conftest import importorskip_extra, tiny_config, tiny_model

from bench import run as bench_run
from bench.execution.batched import run_lockstep
from bench.execution.policy import TokenPolicy
from bench.execution.rollout import run_episode
from decoders import get_decoder
from decoders.speculative import accepted_mask
from models.checkpoint import save_checkpoint
from models.synthetic import SIZES, random_model, random_prefix
from models.tokenizers import ActionTokenizer, InstructionTokenizer
from models.transformer import TokenModel
from suites import get_suite

AR, SPEC = get_decoder("ar"), get_decoder("speculative")
TOKENIZER = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))       # Meta-World's: its actions lie in [-1, 1]
CASES = [(1, s) for s in range(10)] + [(8, 100 + s) for s in range(3)]     # 34 prefixes per model, 204 over six


@pytest.fixture(scope="module")
def models64():
    """(target, a random draft of the same shape) per size and weight scale, float64."""
    return {(s, std): (random_model(s, std, seed=1, dtype=torch.float64), random_model(s, std, seed=7,
                                                                                       dtype=torch.float64))
            for s in SIZES for std in (0.02, 0.3)}


def _drafts(target, other):
    n = target.tokens_per_chunk
    return {"random model": {"draft": other}, "identical copy": {"draft": copy.deepcopy(target), "draft_passes": n + 1},
            "previous chunk": {"draft": "prev"}}


@pytest.mark.parametrize("then", ["jacobi", "draft"])
def test_r0_equals_greedy_ar_float64_on_our_models(models64, then):
    counts = {}
    for (m, other) in models64.values():
        n = m.tokens_per_chunk
        for name, opts in _drafts(m, other).items():
            for batch, seed in CASES:
                pre = random_prefix(m.cfg, batch, seed)
                ar, _, _ = AR.run(m, pre)
                # the previous chunk: another prefix's AR output (a plausible chunk, not this one)
                prev = AR.run(m, random_prefix(m.cfg, batch, seed + 1000))[0].tokens
                res, _, _ = SPEC.run(m, pre, previous=prev, seed=seed, then=then, **opts)
                bad, total = counts.get(name, (0, 0))
                counts[name] = (bad + int((res.tokens != ar.tokens).any(1).sum()), total + batch)
                assert (res.forward_passes >= 1).all() and (res.forward_passes <= n).all()
                assert (res.extra["accepted"] <= n).all() and res.converged.all()
                if name == "identical copy":          # its own fixed point is the target's AR: all of it accepted
                    assert (res.extra["accepted_first"] == n).all() and (res.forward_passes == 1).all()
                    assert (res.extra["accepted"] == n).all()
                if name == "previous chunk":
                    # no draft model runs (a count, not a time: timings belong in the benchmark)
                    assert (res.extra["draft_passes"] == 0).all() and res.extra["draft_s"] >= 0
    for name, (bad, total) in counts.items():
        assert total >= 200 and bad == 0, f"{name}: {bad}/{total} prefixes where speculative != AR in float64"


def test_r0_equals_greedy_ar_float64_on_a_transformers_model():
    importorskip_extra("transformers")
    from models.hf import random_hf_model  # the [hf] extra, skipped above when missing
    target = random_hf_model("llama", "tiny", weight_std=0.1, chunk=2, action_dim=4).to(torch.float64)
    other = random_hf_model("llama", "tiny", seed=3, weight_std=0.1, chunk=2, action_dim=4).to(torch.float64)
    assert not hasattr(target, "prefill_block")             # the prefill + forward path of the fused verification
    counts = {}
    for name, opts in _drafts(target, other).items():
        for then in ("jacobi", "draft"):
            for batch, count in ((8, 13), (1, 100)):
                for seed in range(count):
                    pre = random_prefix(target.cfg, batch, 10 * seed + batch)
                    ar, _, _ = AR.run(target, pre)
                    prev = torch.randint(0, 256, ar.tokens.shape, generator=torch.Generator().manual_seed(seed))
                    res, _, _ = SPEC.run(target, pre, previous=prev, seed=seed, then=then, **opts)
                    bad, total = counts.get((name, then), (0, 0))
                    counts[(name, then)] = (bad + int((res.tokens != ar.tokens).any(1).sum()), total + batch)
                    if name == "identical copy":
                        assert (res.forward_passes == 1).all()
    for key, (bad, total) in counts.items():
        assert total >= 200 and bad == 0, f"{key}: {bad}/{total} prefixes where speculative != AR in float64"


# -- hand-built models: every count known in advance ---------------------------------------------------------------

@dataclass
class _Cache:
    length: int
    prefix_len: int
    batch: int


class Scripted:
    """A TokenModel whose argmax for action token i is seq[i] whatever came before (so AR's output is seq), with or
    without the fused prefill_block."""
    P = 3

    def __init__(self, seq, fused=True, vocab=256):
        self.seq, self.vocab_size, self.tokens_per_chunk = torch.tensor(seq), vocab, len(seq)
        self.calls = 0
        if fused:
            self.prefill_block = self._prefill_block

    def _logits(self, B, positions):
        out = torch.zeros(B, len(positions), self.vocab_size)
        out[:, torch.arange(len(positions)), self.seq[positions]] = 1.0
        return out

    def prefill(self, prefix):
        self.calls += 1
        B = prefix["instruction"].shape[0]
        return self._logits(B, torch.tensor([0]))[:, 0], _Cache(self.P, self.P, B)

    def _prefill_block(self, prefix, tokens):
        self.calls += 1
        B, T = tokens.shape
        return self._logits(B, torch.arange(T + 1)), _Cache(self.P + T, self.P, B)

    def forward(self, tokens, cache, start):
        self.calls += 1
        assert cache.prefix_len <= start <= cache.length
        cache.length = start + tokens.shape[1]
        return self._logits(tokens.shape[0], torch.arange(tokens.shape[1]) + start - self.P + 1)

    @staticmethod
    def select(cache, rows):
        return _Cache(cache.length, cache.prefix_len, len(rows))


PREFIX = {"instruction": torch.zeros(1, 2, dtype=torch.long)}
T = [1, 2, 3, 4, 5, 6, 7, 8]
D = [1, 2, 3, 9, 5, 6, 9, 8]          # wrong at 3 and 6


@pytest.mark.parametrize("fused", [True, False])
def test_accepted_counts_on_a_hand_built_case(fused):
    target = Scripted(T, fused)
    # then=jacobi: the draft's 1, 2, 3 accepted and the target's 4 kept; the next pass verifies the target's own
    # predictions 5..8, all accepted: 2 verifications, 3 + 4 tokens accepted
    res, _, _ = SPEC.run(target, PREFIX, draft=Scripted(D), init="zeros")
    assert res.tokens.tolist() == [T] and res.forward_passes.tolist() == [2]
    assert (res.extra["accepted_first"].tolist(), res.extra["accepted"].tolist()) == ([3], [7])
    assert res.extra["draft_passes"].tolist() == [1]
    assert target.calls == (2 if fused else 3)       # one fused call (prefill + block without it), one block
    # then=draft: 1, 2, 3 then 4; the draft's 5, 6 accepted, its 9 rejected for 7; its 8 accepted: 3 verifications,
    # 3 + 2 + 1 accepted, three draft passes (its fused one and two continuations)
    res, _, _ = SPEC.run(Scripted(T, fused), PREFIX, draft=Scripted(D), init="zeros", then="draft")
    assert res.tokens.tolist() == [T] and res.forward_passes.tolist() == [3]
    assert (res.extra["accepted_first"].tolist(), res.extra["accepted"].tolist()) == ([3], [6])
    assert res.extra["draft_passes"].tolist() == [3]
    assert res.trajectory.shape == (1, 4, 8) and res.trajectory[0, 0].tolist() == D


def test_a_draft_equal_to_the_target_is_accepted_in_one_verification():
    res, _, _ = SPEC.run(Scripted(T), PREFIX, draft=Scripted(T), init="zeros")
    assert res.forward_passes.tolist() == [1] and res.extra["accepted"].tolist() == [8]


def test_relaxed_acceptance_takes_a_token_within_r_bins_and_not_one_beyond():
    target = [10, 20, 30, 40, 50, 60, 70, 80]
    draft = [10, 21, 30, 42, 50, 60, 70, 80]      # 1 bin off at 1, 2 bins off at 3
    exact, _, _ = SPEC.run(Scripted(target), PREFIX, draft=Scripted(draft), init="zeros")
    assert exact.tokens.tolist() == [target] and exact.extra["accepted_first"].tolist() == [1]
    one, _, _ = SPEC.run(Scripted(target), PREFIX, draft=Scripted(draft), init="zeros", r=1)
    assert one.tokens.tolist() == [[10, 21, 30, 40, 50, 60, 70, 80]]      # 21 kept, 42 (2 bins) replaced by 40
    assert one.extra["accepted_first"].tolist() == [3] and one.forward_passes.tolist() == [2]
    two, _, _ = SPEC.run(Scripted(target), PREFIX, draft=Scripted(draft), init="zeros", r=2)
    assert two.tokens.tolist() == [draft] and two.forward_passes.tolist() == [1]


def test_relaxed_acceptance_never_takes_a_text_token():
    """Over a whole vocabulary (an HF model in OpenVLA's action space) only action ids are compared by bin."""
    importorskip_extra("transformers")
    from models.hf import random_hf_model  # the [hf] extra, skipped above when missing
    model = random_hf_model("llama", "tiny", chunk=1, action_dim=4)
    model.action_space = "vocab"
    V = model.V
    bins = torch.tensor([[0, 5, 255, 7]])
    ids = model.bins_to_ids(bins)
    near = model.bins_to_ids(bins + torch.tensor([[1, -2, 0, 3]]))
    assert accepted_mask(model, near, ids, 2).tolist() == [[True, True, True, False]]
    text = torch.tensor([[3, 4, 10, 10]])                      # instruction ids, below the action ids
    assert accepted_mask(model, text, text + torch.tensor([[1, 0, 1, 0]]), 5).tolist() == [[False, True, False, True]]
    assert accepted_mask(model, torch.tensor([[V - 1]]), torch.tensor([[0]]), 255).tolist() == [[False]]


@pytest.mark.parametrize("then,r", [("jacobi", 0), ("jacobi", 2), ("draft", 0), ("draft", 3)])
def test_batch_rows_decode_as_alone_float64(models64, then, r):
    m, other = models64[("small", 0.3)]
    pre = random_prefix(m.cfg, 8, 5)
    prev = torch.randint(0, 256, (8, m.tokens_per_chunk), generator=torch.Generator().manual_seed(5))
    apart = 0
    for opts in ({"draft": other}, {"draft": "prev"}, {"draft": other, "draft_passes": 3}):
        both, _, _ = SPEC.run(m, pre, previous=prev, then=then, r=r, **opts)
        apart += len(set(both.forward_passes.tolist())) > 1        # rows finished at different passes
        for i in range(8):
            one, _, _ = SPEC.run(m, {k: v[i:i + 1] for k, v in pre.items()}, previous=prev[i:i + 1], then=then, r=r,
                                 **opts)
            assert torch.equal(one.tokens[0], both.tokens[i])
            assert one.forward_passes[0] == both.forward_passes[i]
            for k in ("accepted", "accepted_first", "draft_passes"):
                assert one.extra[k][0] == both.extra[k][i], k
    assert apart


def test_options_are_refused_with_what_is_valid():
    m = random_model("tiny")
    for opts, needle in (({"r": -1}, "an integer >= 0"), ({"then": "ar"}, "one of jacobi, draft"),
                         ({"draft": ""}, "a model of the suite"), ({"draft_passes": 0}, "a positive integer"),
                         ({"draft": random_model("tiny", chunk=2)}, "a model of the suite"),
                         ({"init": "ones"}, "one of random")):
        with pytest.raises(ValueError, match="valid: " + needle):
            SPEC.resolve(m, **opts)
    with pytest.raises(ValueError, match="not loaded; valid: the loaded model"):
        SPEC.run(m, random_prefix(m.cfg, 1), draft="student")
    assert SPEC.named_models(SPEC.resolve(None)) == {"draft": "student"}
    assert SPEC.named_models(SPEC.resolve(None, draft="prev")) == {}


# -- through the policy: the draft's instruction cache, the decode rows, lockstep batches ------------------------

@pytest.fixture(scope="module")
def world():
    suite = get_suite("metaworld")
    target = tiny_model().double().eval()
    torch.manual_seed(11)
    draft = tiny_model().double().eval()
    with torch.no_grad():                         # another model of the same shape (not the target's weights)
        for p in draft.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return suite, suite.task("reach"), target, draft, TOKENIZER


def _policy(target, draft, tok, **opts):
    return TokenPolicy(target, tok, InstructionTokenizer(max_len=12), "speculative", {"draft": draft, **opts},
                       check_ar=True, seed=3)


def test_through_the_policy_it_agrees_with_ar_and_records_its_counts(world):
    suite, task, target, draft, tok = world
    pol = _policy(target, draft, tok)
    assert pol.instruction_cache                   # the target's instruction keys and values cached at reset
    env = task.make_env()
    _, decs = run_episode(env, pol, task, suite.seed("reach", "eval", 0), max_steps=40)
    assert len(decs) >= 5 and all(d["agreement_ar"] == 1.0 for d in decs)
    assert all(d["accepted"] <= d["tokens"] and d["draft_passes"] == 1 and d["draft_s"] > 0 for d in decs)
    assert {d["iterations"] for d in decs} != {1}
    kv = pol._carry["draft_instruction_kv"]        # the draft's own instruction keys and values, kept per episode
    ref = draft.encode_instruction(pol._instr)
    assert torch.equal(kv.k[0], ref.k[0]) and not torch.equal(kv.k[0], pol._instr_kv.k[0])


def test_lockstep_batches_give_the_unbatched_tokens_float64(world):
    suite, task, target, draft, tok = world
    seed = lambda e: suite.seed("reach", "eval", e)
    envs = [task.make_env() for _ in range(3)]
    for opts in ({}, {"then": "draft", "r": 2}):
        single = _policy(target, draft, tok, **opts)
        alone = {e: [d["token_ids"] for d in run_episode(envs[0], single, task, seed(e), max_steps=24)[1]]
                 for e in range(4)}
        base = _policy(target, draft, tok, **opts)
        slots = list(zip(envs, [base, base.spawn(), base.spawn()]))
        together = {e: [d["token_ids"] for d in decs]
                    for e, _, _, decs in run_lockstep(slots, task, list(range(4)), seed, max_steps=24)}
        assert together == alone


def test_the_driver_refuses_a_missing_or_unfit_draft(tmp_path, capsys):
    base = ["--suite", "metaworld", "--tasks", "reach", "--episodes", "1", "--no-plots"]
    itok = InstructionTokenizer(max_len=12)
    short = save_checkpoint(tmp_path / "short", TokenModel(replace(tiny_config(), chunk=2)), TOKENIZER, itok)
    other = save_checkpoint(tmp_path / "other", tiny_model(), ActionTokenizer(np.full(4, -2.0), np.full(4, 2.0)), itok)
    for draft, what in (("nope", "draft 'nope' is neither a checkpoint shipped for suite 'metaworld' nor a folder"),
                        (short, f"draft {short} does not fit model teacher: tokens per chunk 8 vs 16"),
                        (other, f"draft {other} does not fit model teacher: another action tokenizer")):
        out = tmp_path / "out"
        assert bench_run.main([*base, "--methods", f"speculative(draft={draft})@teacher", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"error: method speculative(draft={draft})@teacher: {what}" in err, err
        assert " — valid: " in err and not out.exists()
