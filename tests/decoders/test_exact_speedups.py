"""The raised ceiling is exact, and the new decoders mean what they say (float64, where exactness is claimed):
the instruction's cached keys and values change no decoder's output; one-forward decoding to convergence equals AR;
relaxed convergence at tau = 0 is Jacobi; Jacobi from the previous chunk still equals AR; the policy's detokenising
table equals the tokenizer."""
import numpy as np
import pytest
import torch

from bench.execution.policy import TokenPolicy
from decoders import REGISTRY, get_decoder
from decoders.jacobi import initial_guess, iterate
from models.prefix import tokens_to_actions
from models.synthetic import random_model, random_prefix
from models.tokenizers import ActionTokenizer, InstructionTokenizer

# every registered decoder, with the options that exercise its paths (exit points that bind, pruning, tolerance)
CASES = [("ar", {}), ("jacobi", {}), ("jacobi", {"init": "zeros"}), ("early_exit", {"sigma": 1}),
         ("early_exit", {"sigma": 2}), ("fastv", {"k": 2, "ratio": 0.5}), ("fastv", {"k": 1, "ratio": 0.0}),
         ("one_forward", {}), ("one_forward", {"sigma": 3}), ("relaxed", {"tau": 0}), ("relaxed", {"tau": 3}),
         ("jacobi_commit", {}), ("token_reuse", {"threshold": 2.0}), ("speculative", {"draft": "prev"}),
         ("speculative", {"draft": "prev", "then": "draft"}), ("speculative", {"draft": "self"}),
         ("speculative", {"draft": "self", "then": "draft", "r": 1}), ("mask_predict", {"steps": 3}),
         ("mask_predict", {"steps": 2, "remask": False}), ("parallel", {}), ("block_diffusion", {"block": 2})]


def with_instruction_kv(model, prefix):
    return {**prefix, "instruction_kv": model.encode_instruction(prefix["instruction"])}


@pytest.fixture(scope="module")
def models64():
    return [random_model(size, 0.3, seed=7, dtype=torch.float64, image_size=16, patch=8) for size in ("tiny", "small")]


@pytest.fixture(scope="module")
def chunk64():
    """The same models as chunk-attention (discrete-diffusion) ones, for the decoders of that kind."""
    return [random_model(size, 0.3, seed=7, dtype=torch.float64, image_size=16, patch=8, attention="chunk")
            for size in ("tiny", "small")]


def test_cases_cover_every_registered_decoder():
    assert {name for name, _ in CASES} == set(REGISTRY)


@pytest.mark.parametrize("name,opts", CASES, ids=[f"{n}{o}" for n, o in CASES])
def test_instruction_cache_changes_no_output_float64(models64, chunk64, name, opts):
    dec = get_decoder(name)
    for m in models64 if dec.attention == "causal" else chunk64:
        if name == "fastv" and opts["k"] >= m.n_layers:
            continue                                  # the tiny model has 2 layers: k = 1 only
        for batch, seed in [(1, s) for s in range(4)] + [(4, 10 + s) for s in range(3)]:
            pre = random_prefix(m.cfg, batch, seed)
            o = {**opts, **({"seed": seed} if dec.iterative else {})}
            if o.get("draft") == "self":              # a loaded draft: its own instruction cache rides in the carry
                o["draft"] = m
            carry = (lambda: {"carry": [{} for _ in range(batch)]}) if dec.carries else dict
            plain, _, _ = dec.run(m, pre, **o, **carry())
            cached, _, _ = dec.run(m, with_instruction_kv(m, pre), **o, **carry())
            assert torch.equal(plain.tokens, cached.tokens), (name, opts, batch, seed)
            assert torch.equal(plain.forward_passes, cached.forward_passes)
            if plain.trajectory is not None:
                assert torch.equal(plain.trajectory, cached.trajectory)


def test_instruction_cache_prefill_matches_and_is_checked(models64):
    m = models64[1]
    pre = random_prefix(m.cfg, 3, 0)
    (la, ca), (lb, cb) = m.prefill(pre), m.prefill(with_instruction_kv(m, pre))
    assert torch.allclose(la, lb, atol=1e-10, rtol=0) and (ca.length, ca.prefix_len) == (cb.length, cb.prefix_len)
    for i in range(m.n_layers):                       # the whole prefix cache, instruction rows included
        assert torch.allclose(ca.k[i][:, :, :ca.length], cb.k[i][:, :, :cb.length], atol=1e-10, rtol=0)
    stale = {**pre, "instruction_kv": m.encode_instruction(random_prefix(m.cfg, 3, 1)["instruction"])}
    with pytest.raises(ValueError, match="another instruction"):
        m.prefill(stale)


def test_prefill_block_is_prefill_then_forward(models64):
    m = models64[1]
    n = m.tokens_per_chunk
    for cached in (False, True):
        pre = random_prefix(m.cfg, 2, 3)
        pre = with_instruction_kv(m, pre) if cached else pre
        tok = torch.randint(0, m.vocab_size, (2, n - 1), generator=torch.Generator().manual_seed(0))
        first, cache = m.prefill(pre)
        rest = m.forward(tok, cache, cache.length)
        fused, fcache = m.prefill_block(pre, tok)
        assert fused.shape == (2, n, m.vocab_size)
        assert torch.allclose(fused[:, 0], first, atol=1e-10, rtol=0)
        assert torch.allclose(fused[:, 1:], rest, atol=1e-10, rtol=0)
        assert (fcache.length, fcache.prefix_len) == (cache.length, cache.prefix_len)


def test_one_forward_to_convergence_equals_ar_float64(models64):
    for m in models64:
        n = m.tokens_per_chunk
        for batch, seed in [(1, s) for s in range(6)] + [(8, 20 + s) for s in range(4)]:
            pre = random_prefix(m.cfg, batch, seed)
            ar, _, _ = get_decoder("ar").run(m, pre)
            of, _, _ = get_decoder("one_forward").run(m, pre, sigma=n + 1, seed=seed)
            assert of.converged.all() and torch.equal(of.tokens, ar.tokens), seed
            assert (of.forward_passes <= n + 1).all()


@pytest.mark.parametrize("sigma", [1, 2, 3])
def test_one_forward_one_call_then_at_most_sigma_passes(models64, sigma):
    m = models64[0]
    for seed in range(3):
        pre = random_prefix(m.cfg, 6, seed)
        ar, _, _ = get_decoder("ar").run(m, pre)
        of, _, _ = get_decoder("one_forward").run(m, pre, sigma=sigma, seed=seed)
        assert (of.forward_passes <= sigma).all() and (of.forward_passes >= 1).all()
        assert torch.equal(of.tokens[:, 0], ar.tokens[:, 0])       # token 0 sees only the prefix: final at once
        guess = initial_guess(6, m.tokens_per_chunk, m.vocab_size, "random", seed)
        assert torch.equal(of.trajectory[:, 0], guess)             # row 0: the guess, its first token guessed too
        assert of.trajectory.shape[1] == int(of.forward_passes.max()) + 1


def test_one_forward_without_the_fused_capability_gives_the_same_result(models64):
    class Plain:                                      # a TokenModel with the contract only (e.g. an adapter)
        def __init__(self, m):
            self.m = m
            self.vocab_size, self.tokens_per_chunk = m.vocab_size, m.tokens_per_chunk
            self.prefill, self.forward, self.select = m.prefill, m.forward, m.select

    m = models64[1]
    pre = random_prefix(m.cfg, 4, 5)
    a, _, _ = get_decoder("one_forward").run(m, pre, sigma=2, seed=1)
    b, _, _ = get_decoder("one_forward").run(Plain(m), pre, sigma=2, seed=1)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.trajectory, b.trajectory)


def test_relaxed_tau_zero_is_jacobi_and_tau_bounds_the_last_move(models64):
    for m in models64:
        for seed in range(4):
            pre = random_prefix(m.cfg, 6, seed)
            ja, _, _ = get_decoder("jacobi").run(m, pre, seed=seed)
            r0, _, _ = get_decoder("relaxed").run(m, pre, tau=0, seed=seed)
            for f in ("tokens", "forward_passes", "trajectory", "converged"):
                assert torch.equal(getattr(ja, f), getattr(r0, f)), f
            r4, _, _ = get_decoder("relaxed").run(m, pre, tau=4, seed=seed)
            assert (r4.forward_passes <= ja.forward_passes).all()
            for b in range(6):
                p = int(r4.forward_passes[b])
                move = (r4.trajectory[b, p] - r4.trajectory[b, p - 1]).abs().max()
                assert (move <= 4) == bool(r4.converged[b])          # stopped by the rule, or by the cap
            big, _, _ = get_decoder("relaxed").run(m, pre, tau=m.vocab_size, seed=seed)
            assert (big.forward_passes == 1).all()                   # every move is within the whole vocabulary


def test_iterate_leaves_elements_marked_done(models64):
    m = models64[1]
    pre = random_prefix(m.cfg, 4, 2)
    ar, _, _ = get_decoder("ar").run(m, pre)
    logits, cache = m.prefill(pre)
    guess = initial_guess(4, m.tokens_per_chunk, m.vocab_size, "random", 0)
    guess[:, 0] = logits.argmax(-1)
    guess[1] = ar.tokens[1]
    done = torch.tensor([False, True, False, False])
    res = iterate(m, cache, cache.length, guess, m.tokens_per_chunk + 1, done=done)
    assert res.forward_passes[1] == 0 and torch.equal(res.tokens, ar.tokens) and res.converged.all()


def test_prev_init_repeats_the_last_step_and_jacobi_still_equals_ar(models64):
    prev = torch.arange(2 * 28).view(2, 28)
    g = initial_guess(2, 28, 256, "prev", 0, previous=prev, step=7)
    assert torch.equal(g, prev[:, -7:].repeat(1, 4))
    assert torch.equal(initial_guess(2, 28, 256, "prev", 3), initial_guess(2, 28, 256, "random", 3))  # first call
    with pytest.raises(ValueError, match="previous chunk has shape"):
        initial_guess(2, 28, 256, "prev", 0, previous=prev[:, :14], step=7)
    m = models64[1]
    for seed in range(4):
        pre = random_prefix(m.cfg, 3, seed)
        ar, _, _ = get_decoder("ar").run(m, pre)
        last, _, _ = get_decoder("ar").run(m, random_prefix(m.cfg, 3, 100 + seed))
        ja, _, _ = get_decoder("jacobi").run(m, pre, init="prev", previous=last.tokens)
        assert torch.equal(ja.tokens, ar.tokens)
        ee, _, _ = get_decoder("early_exit").run(m, pre, sigma=1, init="prev", previous=last.tokens)
        want = last.tokens[:, -m.cfg.action_dim:].repeat(1, m.cfg.chunk)
        assert torch.equal(ee.trajectory[:, 0, 1:], want[:, 1:])


class _Task:
    def __init__(self, instruction, name="t"):
        self.instruction, self.name = instruction, name


@pytest.mark.parametrize("decoder,opts", [("ar", {}), ("jacobi", {"init": "prev"}), ("early_exit", {"sigma": 1}),
                                          ("one_forward", {"sigma": 2}), ("fastv", {"k": 1, "ratio": 0.5})])
def test_policy_with_and_without_instruction_cache_acts_alike(decoder, opts):
    m = random_model("small", 0.3, seed=11, dtype=torch.float64, instr_len=12)
    atok = ActionTokenizer(np.full(7, -2.0), np.full(7, 2.0), binary_dims=(6,))
    itok = InstructionTokenizer(max_len=12)
    pols = [TokenPolicy(m, atok, itok, decoder, opts, instruction_cache=c) for c in (True, False)]
    assert pols[0].instruction_cache and not pols[1].instruction_cache
    rng = np.random.default_rng(0)
    for episode, text in enumerate(("open the top drawer", "put the bowl on the plate")):
        for p in pols:
            p.reset(_Task(text), episode)
        for _ in range(4):
            obs = {"state": rng.normal(size=39), "proprio": rng.normal(size=4)}
            a, b = (p.act(obs) for p in pols)
            assert np.array_equal(a, b)
            assert np.array_equal(pols[0].last["token_ids"], pols[1].last["token_ids"])
            # the detokenising table equals the tokenizer's own decode
            ids = torch.as_tensor(pols[0].last["token_ids"])[None]
            assert np.array_equal(a, tokens_to_actions(atok, ids, 7)[0])


@pytest.mark.parametrize("name,opts,needle", [
    ("one_forward", {"sigma": 0}, "positive integer"),
    ("one_forward", {"tau": 1}, "valid: sigma, init, seed"),
    ("relaxed", {"tau": -1}, "integer >= 0"),
    ("relaxed", {"tau": 1.5}, "must be int"),
    ("relaxed", {"sigma": 2}, "valid: tau, init, seed"),
    ("jacobi", {"init": "previous"}, "random, zeros, prev"),
])
def test_new_options_fail_with_valid_values(name, opts, needle):
    with pytest.raises(ValueError) as e:
        get_decoder(name).resolve(random_model("tiny"), **opts)
    assert needle in str(e.value) and name in str(e.value)


class _Shift:
    """A contract-only TokenModel whose every pass moves each token exactly `d` bins: the prefill predicts bin c and
    position i predicts its input token + d, so from a constant guess c every pass moves every token by d."""
    vocab_size, tokens_per_chunk = 256, 8

    def __init__(self, d: int, c: int = 100):
        self.d, self.c = d, c

    def prefill(self, prefix):
        from types import SimpleNamespace
        B = prefix["instruction"].shape[0]
        return torch.nn.functional.one_hot(torch.full((B,), self.c), 256).double(), SimpleNamespace(length=5, prefix_len=5)

    def forward(self, tokens, cache, start):
        return torch.nn.functional.one_hot((tokens + self.d).clamp(max=255), 256).double()

    def select(self, cache, rows):
        return cache


@pytest.mark.parametrize("d", [1, 3])
def test_relaxed_stops_exactly_at_tau(d):
    pre = {"instruction": torch.zeros(2, 1, dtype=torch.long)}
    m = _Shift(d)
    n = m.tokens_per_chunk
    prefilled = m.prefill(pre)
    guess = torch.full((2, n), m.c)
    at = iterate(m, prefilled[1], 5, guess, n + 1, tol=d)
    below = iterate(m, prefilled[1], 5, guess, n + 1, tol=d - 1)
    assert at.forward_passes.tolist() == [1, 1] and at.converged.all()          # every move is d: stop at once
    # one bin stricter: position k settles at pass k (as in Jacobi), so it runs to the fixed point c, c+d, c+2d, ...
    assert below.forward_passes.tolist() == [n, n] and below.converged.all()
    assert below.tokens[0].tolist() == [m.c + k * d for k in range(n)]
    prev = torch.full((2, n), m.c)                    # the decoder, from the same constant guess
    for tau, passes in ((d, 1), (d - 1, n)):
        res, _, _ = get_decoder("relaxed").run(m, pre, tau=tau, init="prev", previous=prev)
        assert res.forward_passes.tolist() == [passes] * 2, tau
