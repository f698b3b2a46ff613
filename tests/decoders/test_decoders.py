"""Decoder semantics: Jacobi == AR exactly (float64), early exit <= sigma, FastV(ratio 0) == AR, option errors."""
import pytest
import torch

from decoders import REGISTRY, get_decoder
from models.synthetic import SIZES, random_model, random_prefix

N_PREFIX_CASES = []  # (size, std, batch, seed): 3 sizes x 2 weight scales x (batch 1 x 15 + batch 8 x 10) = 570 prefixes
for size in SIZES:
    for std in (0.02, 0.3):
        N_PREFIX_CASES += [(size, std, 1, s) for s in range(15)] + [(size, std, 8, 100 + s) for s in range(10)]


@pytest.fixture(scope="module")
def models64():
    return {(s, std): random_model(s, std, seed=1, dtype=torch.float64, image_size=16, patch=8)
            for s in SIZES for std in (0.02, 0.3)}


def test_prefix_count():
    assert sum(batch for _, _, batch, _ in N_PREFIX_CASES) >= 500


@pytest.mark.parametrize("size", list(SIZES))
def test_jacobi_equals_ar_float64(models64, size):
    mismatches, total, passes = 0, 0, []
    for s, std, batch, seed in N_PREFIX_CASES:
        if s != size:
            continue
        m = models64[(s, std)]
        pre = random_prefix(m.cfg, batch, seed)
        ar, _, _ = get_decoder("ar").run(m, pre)
        for init in ("random", "zeros"):
            ja, _, _ = get_decoder("jacobi").run(m, pre, init=init, seed=seed)
            assert ja.converged.all()
            mismatches += int((ja.tokens != ar.tokens).any(1).sum())
            total += batch
            passes += ja.forward_passes.tolist()
            assert (ja.forward_passes <= m.tokens_per_chunk).all()   # n passes suffice, confirming pass included
    assert mismatches == 0, f"{mismatches}/{total} prefixes where Jacobi != AR in float64"
    assert total >= 2 * 190


def test_float32_mismatch_rate_reported(capsys):
    """float32: a 1-token and an (n-1)-token forward may differ in the last bits; count how often the output changes."""
    diff = total = 0
    for size in SIZES:
        m = random_model(size, 0.3, seed=2)
        for seed in range(10):
            pre = random_prefix(m.cfg, 8, seed)
            ar, _, _ = get_decoder("ar").run(m, pre)
            ja, _, _ = get_decoder("jacobi").run(m, pre, seed=seed)
            diff += int((ja.tokens != ar.tokens).sum())
            total += ja.tokens.numel()
    print(f"float32 Jacobi vs AR: {diff}/{total} tokens differ ({diff / total:.2%})")
    assert diff / total < 0.05   # float32 noise, not a bug: a bug flips most tokens


@pytest.mark.parametrize("sigma", [1, 2, 4, 8, 12, 16, 40])
def test_early_exit_never_exceeds_sigma(sigma):
    m = random_model("small", 0.3, seed=3)
    for seed in range(4):
        pre = random_prefix(m.cfg, 8, seed)
        ee, _, _ = get_decoder("early_exit").run(m, pre, sigma=sigma, seed=seed)
        ja, _, _ = get_decoder("jacobi").run(m, pre, seed=seed)
        assert (ee.forward_passes <= sigma).all()
        assert (ee.forward_passes == torch.clamp(ja.forward_passes, max=sigma)).all()
        assert ee.trajectory.shape[1] == int(ee.forward_passes.max()) + 1
        done = ja.forward_passes <= sigma           # converged within sigma -> same output as Jacobi
        assert torch.equal(ee.tokens[done], ja.tokens[done])


@pytest.mark.parametrize("size", list(SIZES))
def test_fastv_ratio_zero_equals_ar(size):
    m = random_model(size, 0.3, seed=4, image_size=16, patch=4)   # 16 patches + 13 state tokens of perception
    for seed in range(5):
        pre = random_prefix(m.cfg, 8, seed)
        ar, _, _ = get_decoder("ar").run(m, pre)
        for k in range(1, m.n_layers):
            fv, _, _ = get_decoder("fastv").run(m, pre, k=k, ratio=0.0)
            assert torch.equal(fv.tokens, ar.tokens)


def test_fastv_prunes_once_at_prefill():
    m = random_model("3m", 0.02, seed=5, image_size=16, patch=4)
    # 13 state tokens and 16 image tokens: FastV prunes pixels, 8 of the 16, and keeps every state token
    assert m.perception.stop - m.perception.start == 29 and m.visual == slice(m.perception.stop - 16, m.perception.stop)
    logits, cache = get_decoder("fastv").prefill(m, random_prefix(m.cfg, 2), k=2, ratio=0.5)
    pruned = 8
    assert cache.offset == [0, 0, pruned, pruned]
    assert cache.length == m.cfg.prefix_len
    res = get_decoder("fastv").decode(m, (logits, cache), m.tokens_per_chunk)
    assert cache.offset == [0, 0, pruned, pruned]           # decoding never re-prunes
    assert res.forward_passes.tolist() == [m.tokens_per_chunk - 1] * 2


def test_batch_elements_converge_independently():
    m = random_model("small", 0.3, seed=6, dtype=torch.float64)
    pre = random_prefix(m.cfg, 8, 0)
    batch, _, _ = get_decoder("jacobi").run(m, pre, init="zeros")
    for b in range(8):
        one = {k: v[b:b + 1] for k, v in pre.items()}
        single, _, _ = get_decoder("jacobi").run(m, one, init="zeros")
        assert torch.equal(single.tokens[0], batch.tokens[b])
        assert single.forward_passes[0] == batch.forward_passes[b]


@pytest.mark.parametrize("name,opts,needle", [
    ("early_exit", {"sigma": 0}, "positive integer"),
    ("early_exit", {"sigma": -3}, "positive integer"),
    ("early_exit", {"sigma": 2.5}, "must be int"),
    ("early_exit", {"sigma": True}, "must be int"),
    ("fastv", {"ratio": 1.0}, "[0, 1)"),
    ("fastv", {"ratio": -0.1}, "[0, 1)"),
    ("fastv", {"k": 0}, "1..n_layers-1"),
    ("fastv", {"k": 4}, "1..n_layers-1"),
    ("jacobi", {"init": "pad"}, "random, zeros"),
    ("jacobi", {"sigma": 4}, "valid: init, seed"),
    ("ar", {"k": 1}, "valid: none"),
])
def test_bad_options_fail_with_valid_values(name, opts, needle):
    m = random_model("3m")
    with pytest.raises(ValueError) as e:
        get_decoder(name).resolve(m, **opts)
    assert needle in str(e.value) and name in str(e.value)


def test_unknown_decoder_lists_valid():
    with pytest.raises(KeyError) as e:
        get_decoder("medusa")
    for name in REGISTRY:
        assert name in str(e.value)


def test_jacobi_commit_equals_jacobi_and_ar_float64(models64):
    """Prefix commit (decoders/jacobi_commit.py, docs/adding-a-decoder.md's example) re-feeds only the tokens after
    the converged prefix: the same tokens as AR, and the same passes and trajectory as plain Jacobi."""
    committed = 0
    for (s, std), m in models64.items():
        for batch, seed in ((1, 0), (1, 1), (8, 2), (8, 3)):
            pre = random_prefix(m.cfg, batch, seed)
            ar, _, _ = get_decoder("ar").run(m, pre)
            ja, _, _ = get_decoder("jacobi").run(m, pre, seed=seed)
            jc, _, _ = get_decoder("jacobi_commit").run(m, pre, seed=seed)
            assert torch.equal(jc.tokens, ar.tokens) and jc.converged.all()
            assert torch.equal(jc.forward_passes, ja.forward_passes)
            assert torch.equal(jc.trajectory, ja.trajectory[:, :jc.trajectory.shape[1]])
            committed += int((ja.forward_passes > 1).sum())
    assert committed > 0          # some chunks needed more than one pass, so a prefix was committed and reused
