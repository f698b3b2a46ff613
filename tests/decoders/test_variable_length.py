"""Variable-length chunks (a model with an end token, as FAST tokens make): AR stops at the end token; every decoder
that claims AR's output gives it up to and including the end token, float64, on random models whose end token falls
anywhere in the chunk (or nowhere); each batch row as alone; the counts are what each row needed; what cannot work
on such tokens is refused with the reason."""
import pytest
import torch

from decoders import get_decoder
from decoders.base import finish, stable
from models.synthetic import random_model, random_prefix

N, V = 12, 40                     # max tokens per chunk (end included), vocabulary (the end token is V - 1)
END = V - 1
EXACT = [("jacobi", {}), ("jacobi", {"init": "zeros"}), ("jacobi", {"init": "prev"}), ("jacobi_commit", {}),
         ("early_exit", {"sigma": N + 1}), ("one_forward", {"sigma": N + 1}),
         ("speculative", {"draft": "prev"}), ("speculative", {"draft": "prev", "then": "draft"}),
         ("fastv", {"ratio": 0.0, "k": 1}), ("token_reuse", {"exact": True})]
# the end-logit biases that spread each size's end token over the chunk: from mostly early to mostly none (measured:
# lengths 1..12 all occur, about a fifth of the chunks with no end token within the maximum)
BIASES = {"tiny": (2.0, 3.0, 4.0), "small": (6.0, 7.5, 9.0)}
# (size, end-logit bias, batch, seed): 2 sizes x 3 biases x (batch 1 x 12 + batch 8 x 4) = 264 prefixes
CASES = [(size, bias, batch, seed) for size, biases in BIASES.items() for bias in biases
         for batch, seeds in ((1, range(12)), (8, range(100, 104))) for seed in seeds]


def fast_model(size: str, bias: float, **cfg):
    """A random float64 model of variable-length chunks; `bias` on the end token's logit moves where it falls."""
    m = random_model(size, 0.3, seed=3, dtype=torch.float64, vocab_size=V, max_tokens=N, image_size=16, patch=8,
                     **cfg)
    with torch.no_grad():
        m.head.bias[END] += bias
    return m


@pytest.fixture(scope="module")
def models():
    return {(s, b): fast_model(s, b) for s, biases in BIASES.items() for b in biases}


def test_case_count():
    assert sum(batch for *_, batch, _ in CASES) >= 200


def test_ar_stops_at_the_end_token_and_counts_the_passes_it_needed(models):
    lengths = []
    for (size, bias, batch, seed) in CASES:
        m = models[(size, bias)]
        res, _, _ = get_decoder("ar").run(m, random_prefix(m.cfg, batch, seed))
        first = (res.tokens == END).int().argmax(1)
        has = (res.tokens == END).any(1)
        assert torch.equal(res.lengths, torch.where(has, first + 1, torch.full_like(first, N)))
        assert torch.equal(res.forward_passes, res.lengths - 1)      # token e is the end: e passes after prefill
        after = torch.arange(N)[None] >= res.lengths[:, None]
        assert (res.tokens[after] == END).all()                      # padding after the end token is the end token
        lengths += res.lengths.tolist()
    # the cases hold ends at the first token, at every place in the middle, and chunks with no end within the maximum
    assert set(lengths) == set(range(1, N + 1))
    assert 0.1 < sum(n == N for n in lengths) / len(lengths) < 0.5


@pytest.mark.parametrize("name,opts", EXACT, ids=[f"{n}{o}" for n, o in EXACT])
def test_exact_decoders_equal_ar_up_to_and_including_the_end_token(models, name, opts):
    dec, checked = get_decoder(name), 0
    for (size, bias, batch, seed) in CASES:
        m = models[(size, bias)]
        pre = random_prefix(m.cfg, batch, seed)
        ar, _, _ = get_decoder("ar").run(m, pre)
        prev = ar.tokens.roll(1, 0) if opts.get("init") == "prev" else None   # another row's chunk as the guess
        res, _, _ = dec.run(m, pre, previous=prev, carry=[{} for _ in range(batch)] if dec.carries else None,
                            **opts)
        assert torch.equal(res.tokens, ar.tokens), (name, opts, size, bias, batch, seed)
        assert torch.equal(res.lengths, ar.lengths)
        checked += batch
    assert checked >= 200


def test_iterative_decoders_stop_once_stable_up_to_the_end_token(models):
    """Jacobi needs no more passes than the chunk's length (plus the confirming one), not the maximum: the padding
    after the end token never has to settle."""
    m = models[("tiny", 4.0)]
    pre = random_prefix(m.cfg, 8, 7)
    ar, _, _ = get_decoder("ar").run(m, pre)
    res, _, _ = get_decoder("jacobi").run(m, pre)
    assert (res.forward_passes <= ar.lengths).all()
    assert int(res.forward_passes.max()) < N


def test_each_batch_row_decodes_as_alone(models):
    m = models[("small", 7.5)]
    pre = random_prefix(m.cfg, 8, 11)
    for name, opts in EXACT[:8]:
        dec = get_decoder(name)
        seeded = "seed" in dec.options           # one seed per row: row i's guess is a batch-1 call's with seed i
        whole, _, _ = dec.run(m, pre, carry=[{} for _ in range(8)] if dec.carries else None, validate=False,
                              **{**dec.resolve(m, **opts), **({"seed": list(range(8))} if seeded else {})})
        for i in range(8):
            row = {k: v[i:i + 1] for k, v in pre.items()}
            alone, _, _ = dec.run(m, row, carry=[{}] if dec.carries else None, **opts, **({"seed": i} if seeded else {}))
            assert torch.equal(alone.tokens, whole.tokens[i:i + 1]), (name, opts, i)
            assert torch.equal(alone.forward_passes, whole.forward_passes[i:i + 1]), (name, opts, i)


def test_finish_and_stable():
    t = torch.tensor([[3, END, 5, 6], [1, 2, 3, 4], [END, 1, END, 2]])
    tok, lengths = finish(t, END)
    assert tok.tolist() == [[3, END, END, END], [1, 2, 3, 4], [END, END, END, END]]
    assert lengths.tolist() == [2, 4, 1]
    cur = torch.tensor([[3, END, 9, 9], [1, 2, 3, 5], [END, 7, 7, 7]])
    assert stable(t, cur, END).tolist() == [True, False, True]
    assert stable(t, cur, None).tolist() == [False, False, False]


def test_approximate_decoders_return_finished_chunks(models):
    """early exit at sigma = 1 and one_forward at sigma = 1 stop before convergence: their chunk is still written
    with end tokens after the first, and its length counted."""
    m = models[("tiny", 2.0)]
    pre = random_prefix(m.cfg, 8, 3)
    for name in ("early_exit", "one_forward"):
        res, _, _ = get_decoder(name).run(m, pre, sigma=1)
        assert (res.forward_passes <= 1).all()
        after = torch.arange(N)[None] >= res.lengths[:, None]
        assert (res.tokens[after] == END).all()


def test_what_reads_bins_or_steps_is_refused_with_the_reason(models):
    m = models[("tiny", 2.0)]
    with pytest.raises(ValueError, match="relaxed.*fixed-length chunks of action bins.*valid decoders for it: ar"):
        get_decoder("relaxed").resolve(m)
    with pytest.raises(ValueError, match="r=1 is invalid.*0 on FAST tokens"):
        get_decoder("speculative").resolve(m, draft="prev", r=1)
    chunk = fast_model("tiny", 2.0, attention="chunk")
    with pytest.raises(ValueError, match="block_diffusion.*time steps.*valid decoders for it: mask_predict, parallel"):
        get_decoder("block_diffusion").resolve(chunk)


def test_diffusion_decoders_fill_the_whole_maximum_and_finish_it():
    """mask_predict / parallel on a chunk-attention model of variable-length chunks: the plain reference (the
    diffusion tests' own) over all n slots, then written as every decoder's output is."""
    from tests.decoders.test_diffusion import reference
    m = fast_model("tiny", 3.0, attention="chunk")
    lengths = []
    for batch, seed in [(1, s) for s in range(8)] + [(8, 50)]:
        pre = random_prefix(m.cfg, batch, seed)
        for steps in (1, 3):
            res, _, _ = get_decoder("mask_predict").run(m, pre, steps=steps)
            ref, ref_len = finish(reference(m, pre, steps, None, True, "cosine"), END)
            assert torch.equal(res.tokens, ref) and torch.equal(res.lengths, ref_len)
            lengths += res.lengths.tolist()
    assert len(set(lengths)) >= 3
