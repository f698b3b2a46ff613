"""Chunk attention on `transformers` LMs (models/hf.py, HFChunkModel), float64: the discrete-diffusion decoders,
cached and fused, equal the plain reference of tests/decoders/test_diffusion.py on the no-cache training pass
(`forward_masked`), for three families and both attention implementations; the mask the LM gets is
models/attention.py's rule; a model of the other kind is refused. Tiny random-weight LMs built from configs."""
import pytest
import torch
from conftest import importorskip_extra

importorskip_extra("transformers")

from decoders import get_decoder  # noqa: E402
from models.attention import chunk_mask  # noqa: E402
from models.hf import N_BINS, HFChunkModel, HFConfig, HFTokenModel, random_hf_model  # noqa: E402
from models.synthetic import random_prefix  # noqa: E402
from tests.decoders.test_diffusion import CASES, check_against_reference  # noqa: E402

MP, PAR, BD = get_decoder("mask_predict"), get_decoder("parallel"), get_decoder("block_diffusion")
# RoPE with as many key/value heads as heads; RoPE with grouped keys and values (Qwen2's usual shape); learned
# positions, LayerNorm and Conv1D
FAMILIES = {"llama": {}, "qwen2": {"n_kv_heads": 1}, "gpt2": {}}
ATTN = ("sdpa", "eager")


def chunk_model(family, attn="sdpa", **kw):
    return random_hf_model(family, "tiny", weight_std=0.1, attn=attn, chunk=4, action_dim=4, attention="chunk",
                           dtype=torch.float64, **{**FAMILIES[family], **kw})


@pytest.fixture(scope="module")
def models():
    return {(f, a): chunk_model(f, a) for f in FAMILIES for a in ATTN}


@pytest.mark.parametrize("steps,block,remask,schedule", CASES)
def test_cached_fused_decoding_equals_the_plain_reference(models, steps, block, remask, schedule):
    """Per case: 14 prefixes (4 alone, 2 batches of 5) on each of 6 models (3 families x sdpa, eager): 84; 756 over
    the 9 cases."""
    rows = [(1, s) for s in range(4)] + [(5, 20 + s) for s in range(2)]
    assert check_against_reference(models, rows, steps, block, remask, schedule) >= 40


def test_parallel_is_one_call_of_every_slots_argmax(models):
    for m in models.values():
        pre = random_prefix(m.cfg, 4, 3)
        res, _, _ = PAR.run(m, pre)
        masks = torch.full((4, m.tokens_per_chunk), m.mask_id)
        assert torch.equal(res.tokens, m.forward_masked(pre, masks).argmax(-1))
        assert (res.forward_passes == 1).all()
        assert res.tokens.unique().numel() > 4                    # random weights: not one argmax everywhere
        assert torch.equal(MP.run(m, pre, steps=1)[0].tokens, res.tokens)


def test_batch_rows_decode_as_alone(models):
    for m in (models[f, "sdpa"] for f in FAMILIES):
        pre = random_prefix(m.cfg, 6, 9)
        for dec, opts in ((MP, {"steps": 3}), (BD, {"block": 2, "steps": 2}), (BD, {"block": 1, "steps": 3}),
                          (PAR, {})):
            a = dec.run(m, pre, **opts)[0].tokens
            alone = torch.cat([dec.run(m, {k: v[i:i + 1] for k, v in pre.items()}, **opts)[0].tokens
                               for i in range(6)])
            assert torch.equal(a, alone), (m.cfg.family, dec.name, opts)


def test_eager_and_sdpa_see_the_same_mask(models):
    """Up to float32 rounding: transformers' eager attention takes its softmax in float32, also in a float64 model
    (modeling_llama.py eager_attention_forward); a mask read differently would move logits by orders more."""
    for family in FAMILIES:
        s, e = models[family, "sdpa"], models[family, "eager"]
        pre = random_prefix(s.cfg, 3, 4)
        x = _inputs(3, s.tokens_per_chunk, seed=1)
        for w in (None, 4, 8):
            torch.testing.assert_close(e.forward_masked(pre, x, w), s.forward_masked(pre, x, w), rtol=0, atol=1e-5)


def _inputs(B, n, seed):
    """Slot inputs: bins, a third of them the mask token."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randint(0, N_BINS, (B, n), generator=g)
    return torch.where(torch.rand(B, n, generator=g) < 1 / 3, N_BINS, x)


def _passes(m, pre, x, w):
    """The slots' logits (B, n, 256) by each path: the training pass, prefill + cached forward, the fused call."""
    _, cache = m.prefill(pre)
    return {"forward_masked": m.forward_masked(pre, x, w),
            "forward": m.forward(x, cache, cache.length, block=w),
            "prefill_block": m.prefill_block(pre, x, block=w)[0][:, 1:]}


@pytest.mark.parametrize("family", FAMILIES)
def test_the_mask_rule_a_later_block_is_unseen_a_slot_is_seen_by_its_block(models, family):
    """Through every path: changing one slot's input leaves every earlier block's logits as they were and changes
    every other slot of its own block (and of the later blocks, which see it)."""
    m = models[family, "sdpa"]
    n = m.tokens_per_chunk
    pre = random_prefix(m.cfg, 2, 5)
    x = _inputs(2, n, seed=2)
    for w in (4, 8, n):
        base = _passes(m, pre, x, w)
        for path, logits in base.items():
            torch.testing.assert_close(logits, base["forward_masked"], rtol=0, atol=1e-12)
        for i in range(n):
            y = x.clone()
            y[:, i] = torch.where(y[:, i] == N_BINS, 7, N_BINS)    # a bin becomes the mask, the mask a bin
            start = i // w * w
            for path, logits in _passes(m, pre, y, w).items():
                diff = (logits - base[path]).abs().amax(-1)        # (B, n)
                assert (diff[:, :start] == 0).all(), (path, w, i)  # earlier blocks: not a bit changed
                others = torch.cat([diff[:, start:i], diff[:, i + 1:]], 1)
                assert (others > 1e-9).all(), (path, w, i)         # every other slot of its block and after it


def test_the_lm_gets_the_one_rule_and_the_positions(models):
    """The 4-D mask the LM receives is chunk_mask's (0 where it allows, the minimum where it hides), with the
    positions counted from the prefix's first token, at prefill, on a cache and in the training pass."""
    m = models["llama", "sdpa"]
    P, n = m.cfg.prefix_len, m.tokens_per_chunk
    got = []
    hook = m.lm.base_model.register_forward_pre_hook(
        lambda mod, args, kw: got.append((kw["attention_mask"], kw["position_ids"])), with_kwargs=True)
    try:
        pre = random_prefix(m.cfg, 2, 1)
        x = _inputs(2, 8, seed=3)
        _, cache = m.prefill(pre)
        m.forward(x, cache, P, block=4)
        m.forward(x[:, :4], cache, P + 4, block=4)                # on the cache cropped to P + 4
        m.prefill_block(pre, x, block=8)
        m.forward_masked(pre, _inputs(2, n, seed=4), torch.tensor([4, 16]))
    finally:
        hook.remove()
    want = [chunk_mask(0, P, P, n), chunk_mask(P, 8, P, 4), chunk_mask(P + 4, 4, P, 4), chunk_mask(0, P + 8, P, 8),
            chunk_mask(0, P + n, P, torch.tensor([4, 16]))]
    starts = [0, P, P + 4, 0, 0]
    assert len(got) == len(want)
    for (mask, pos), seen, first in zip(got, want, starts):
        seen = seen if seen.dim() == 4 else seen[None, None]
        assert mask.dtype == torch.float64 and mask.shape == seen.shape
        assert torch.equal(mask == 0, seen) and (mask[~seen] == torch.finfo(torch.float64).min).all()
        assert torch.equal(pos, torch.arange(first, first + seen.shape[-2])[None])


def test_the_mask_token_has_its_own_id_below_the_action_ids():
    m = chunk_model("llama")
    causal = random_hf_model("llama", "tiny", chunk=4, action_dim=4)
    assert m.mask_id == m.cfg.mask_id == N_BINS and m.vocab_size == N_BINS
    assert m.V == m.cfg.lm_vocab == causal.cfg.lm_vocab + 1 == 1024 + 1 + N_BINS
    mask_lm_id = int(m.bins_to_ids(torch.tensor(m.mask_id)))
    assert mask_lm_id == m.V - 1 - N_BINS == m.cfg.instr_vocab      # neither an instruction id nor an action id
    with pytest.raises(ValueError, match=r"bins in \[0, 256\) or the mask id 256"):
        m.forward_masked(random_prefix(m.cfg, 1), torch.full((1, m.tokens_per_chunk), N_BINS + 1))
    with pytest.raises(ValueError, match="or the mask id 1023; valid: a vocabulary of at least instr_vocab \\+ 257"):
        HFTokenModel(HFConfig(d_model=16, n_layers=1, n_heads=2, ff_dim=32, vocab=1024 + 256, attention="chunk"))


def test_a_model_of_the_other_kind_is_refused():
    causal = random_hf_model("qwen2", "tiny", chunk=4, action_dim=4)
    chunk = chunk_model("qwen2")
    assert type(causal) is HFTokenModel and causal.attention == "causal" and causal.mask_id is None
    assert isinstance(chunk, HFChunkModel) and chunk.attention == "chunk"
    # a causal model keeps lacking the chunk model's capabilities, so its decoders run as before
    assert not any(hasattr(causal, a) for a in ("prefill_block", "action_dim", "forward_masked"))
    for dec in (MP, PAR, BD):
        with pytest.raises(ValueError, match="chunk-attention"):
            dec.resolve(causal)
    for name in ("ar", "jacobi", "fastv"):
        with pytest.raises(ValueError, match="valid decoders for it: block_diffusion, mask_predict, parallel"):
            get_decoder(name).resolve(chunk)
    with pytest.raises(ValueError, match="valid: a number of time steps dividing the chunk"):
        BD.resolve(chunk, block=3)
    with pytest.raises(ValueError, match="block widths are for chunk-attention"):
        causal.forward(torch.zeros(1, 4, dtype=torch.long), causal.prefill(random_prefix(causal.cfg, 1))[1],
                       causal.cfg.prefix_len, block=4)
    with pytest.raises(ValueError, match="valid: bins"):
        chunk.action_space = "vocab"
    with pytest.raises(ValueError, match="FastV prunes the prefill of a causal"):
        chunk.prefill(random_prefix(chunk.cfg, 1), prune=(1, lambda a: a))
    with pytest.raises(ValueError, match="valid: causal, chunk"):
        HFConfig(attention="bidirectional")
    with pytest.raises(ValueError, match="needs attention='chunk'"):
        HFChunkModel(causal.cfg)


def test_checkpoint_round_trip_keeps_the_chunk_model(tmp_path):
    import numpy as np

    from models.checkpoint import load_checkpoint, save_checkpoint
    from models.tokenizers import ActionTokenizer, InstructionTokenizer
    m = random_hf_model("llama", "tiny", weight_std=0.1, chunk=4, action_dim=4, attention="chunk", suite="metaworld")
    path = save_checkpoint(tmp_path / "ck", m, ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0)),
                           InstructionTokenizer(max_len=16), {"kind": "diffusion"})
    loaded = load_checkpoint(path, suite="metaworld", action_dim=4)[0]
    assert isinstance(loaded, HFChunkModel) and loaded.mask_id == N_BINS
    pre = random_prefix(m.cfg, 3, 0)
    x = _inputs(3, m.tokens_per_chunk, seed=0)
    torch.testing.assert_close(loaded.forward_masked(pre, x, 4), m.forward_masked(pre, x, 4), rtol=0, atol=0)
    assert torch.equal(BD.run(loaded, pre, block=2)[0].tokens, BD.run(m, pre, block=2)[0].tokens)


def test_the_masked_objective_trains_through_forward_masked():
    """training/masked.py's loss, unchanged, on an HF chunk model (what `--objective mask --arch llama` would step):
    per-sample block widths, a finite loss, gradients into the LM and into the mask token's embedding row."""
    from training.masked import all_masked_logits, masked_loss
    m = random_hf_model("qwen2", "tiny", weight_std=0.1, chunk=4, action_dim=4, attention="chunk").train()
    pre = random_prefix(m.cfg, 8, 2)
    tokens = torch.randint(0, N_BINS, (8, m.tokens_per_chunk), generator=torch.Generator().manual_seed(0))
    loss = masked_loss(m, pre, tokens, torch.Generator().manual_seed(1))
    loss.backward()
    emb = m.lm.get_input_embeddings().weight.grad
    assert torch.isfinite(loss) and emb[int(m.bins_to_ids(torch.tensor(m.mask_id)))].abs().sum() > 0
    assert all_masked_logits(m, pre, tokens).shape == (8, m.tokens_per_chunk, N_BINS)
