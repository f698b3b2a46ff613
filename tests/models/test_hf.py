"""`transformers` LMs behind every decoder (models/hf.py), exactly: our AR equals `generate`, Jacobi equals AR,
early exit stays within sigma, the cache holds exactly the accepted sequence, FastV prunes what it says. Tiny
random-weight LMs built from configs (nothing downloaded), float64 where equality is asserted token for token."""
import json

import numpy as np
import pytest
import torch
from conftest import importorskip_extra

importorskip_extra("transformers")

from bench.tools.hf_check import compare, generate_tokens, random_prefixes  # noqa: E402
from decoders import get_decoder  # noqa: E402
from models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from models.hf import N_BINS, HFConfig, HFTokenModel, random_hf_model  # noqa: E402
from models.synthetic import random_prefix  # noqa: E402
from models.tokenizers import ActionTokenizer, InstructionTokenizer  # noqa: E402

FAMILIES = ("llama", "gpt2")      # RoPE + RMSNorm + SwiGLU vs learned positions + LayerNorm + GELU, Conv1D
NO_GPU = "no CUDA device on this machine (torch.cuda.is_available() is False)"


def tiny(family, dtype=torch.float64, attn="sdpa", **kw):
    kw = {"chunk": 2, "action_dim": 4, **kw}
    return random_hf_model(family, "tiny", weight_std=0.1, attn=attn, **kw).to(dtype)


@pytest.mark.parametrize("family", FAMILIES)
def test_ar_equals_generate_and_jacobi_equals_ar_float64(family):
    """120 prefix rows per family (13 batches of 8, 16 of 1): 240 over both, n = 8 tokens each."""
    model = tiny(family)
    for B, count in ((8, 13), (1, 16)):
        c = compare(model, random_prefixes(model.cfg, B, count, seed=B))
        assert c["prefixes"] == B * count and c["tokens"] == B * count * 8
        assert c["ar_vs_generate"] == 0 and c["jacobi_vs_ar"] == 0, c
        assert c["early_exit_over_sigma"] == 0 and c["jacobi_max_passes"] <= 8 + 1, c
        assert c["non_action"] == 0


@pytest.mark.parametrize("family", FAMILIES)
def test_whole_vocabulary_decoding_equals_plain_generate_and_maps_as_openvla(family):
    model = tiny(family)
    model.action_space = "vocab"
    assert model.vocab_size == model.lm.get_output_embeddings().weight.shape[0]
    pre = random_prefix(model.cfg, 8, seed=3)
    ar, _, _ = get_decoder("ar").run(model, pre)
    assert torch.equal(ar.tokens, generate_tokens(model, pre, model.tokens_per_chunk))
    bins, non_action = model.to_bins(ar.tokens)
    text = ar.tokens < model.V - N_BINS
    # random weights put most argmaxes on the 1024 instruction ids: each one counted and clipped to the last bin
    assert non_action == int(text.sum()) > 0
    assert (bins[text] == N_BINS - 1).all()
    assert torch.equal(bins[~text], model.V - 1 - ar.tokens[~text])


def test_action_ids_are_openvlas_last_256():
    model = tiny("llama")
    V = model.V
    assert V == model.cfg.lm_vocab == 1024 + 256
    b = torch.arange(N_BINS)
    # OpenVLA: token id = V - np.digitize(...), digitize in 1..256; our bin b is digitize index b + 1
    assert torch.equal(model.bins_to_ids(b), V - (b + 1))
    logits = torch.randn(2, 3, V, dtype=torch.float64)
    assert torch.equal(model._token_logits(logits)[..., 7], logits[..., V - 1 - 7])
    with pytest.raises(ValueError, match=r"bins in \[0, 256\)"):
        model.forward(torch.full((1, 1), 256), model.prefill(random_prefix(model.cfg, 1))[1], model.cfg.prefix_len)


@pytest.mark.parametrize("family", FAMILIES)
def test_cache_after_decode_equals_a_fresh_prefill(family):
    """No stale entries: after AR (batch 8) and Jacobi (batch 1, every pass re-fed on a rolled-back cache) the
    cache holds exactly prefix + the first n-1 output tokens, with the keys and values of one fresh pass over them."""
    model = tiny(family, chunk=4)
    n, S = model.tokens_per_chunk, model.cfg.prefix_len
    for dec, B in (("ar", 8), ("jacobi", 1)):
        pre = random_prefix(model.cfg, B, seed=7)
        logits, cache = model.prefill(pre)
        res = get_decoder(dec).decode(model, (logits, cache), n)
        assert cache.length == S + n - 1
        out = model.lm(inputs_embeds=torch.cat([model.embed_prefix(pre), model.lm.get_input_embeddings()(
            model.bins_to_ids(res.tokens[:, :-1]))], 1), use_cache=True)
        fresh = out.cache if hasattr(out, "cache") else out.past_key_values       # 5.x renamed it
        for i in range(model.n_layers):
            for got, want in zip(_kv(cache.kv, i), _kv(fresh, i)):
                assert got.shape == want.shape
                torch.testing.assert_close(got, want, rtol=0, atol=1e-10)


def _kv(kv, i):
    return (kv.layers[i].keys, kv.layers[i].values) if hasattr(kv, "layers") else (kv.key_cache[i], kv.value_cache[i])


def test_truncate_select_and_their_errors():
    model = tiny("gpt2", chunk=4)
    S = model.cfg.prefix_len
    pre = random_prefix(model.cfg, 4, seed=1)
    _, cache = model.prefill(pre)
    tok = torch.randint(0, N_BINS, (4, 6))
    full = model.forward(tok, cache, S)
    model.truncate(cache, cache.length)                   # a no-op, never an emptied cache (crop(0) on 4.x)
    assert cache.length == S + 6
    again = model.forward(tok[:, 3:], cache, S + 3)       # the block's tail again, on the cache rolled back to S+3
    assert cache.length == S + 6
    torch.testing.assert_close(again, full[:, 3:], rtol=0, atol=1e-12)
    rows = torch.tensor([3, 1])
    sub = model.select(cache, rows)
    assert sub.batch == 2 and cache.batch == 4            # a new cache: the original keeps every row
    torch.testing.assert_close(model.forward(tok[rows, 5:], sub, S + 5), full[rows, 5:], rtol=0, atol=1e-12)
    model.truncate(cache, S)
    assert cache.length == S
    with pytest.raises(ValueError, match="cannot truncate"):
        model.truncate(cache, S - 1)
    with pytest.raises(ValueError, match="must lie in"):
        model.forward(tok, cache, S + 1)
    with pytest.raises(ValueError, match="positions"):
        model.forward(torch.zeros(4, 600, dtype=torch.long), cache, S)


@pytest.mark.parametrize("family", FAMILIES)
def test_fastv_on_eager_attention(family):
    model = tiny(family, attn="eager", chunk=4)
    S, n, K = model.cfg.prefix_len, model.tokens_per_chunk, 1
    pre = random_prefix(model.cfg, 8, seed=5)
    ar, _, _ = get_decoder("ar").run(model, pre)
    none, _, _ = get_decoder("fastv").run(model, pre, k=K, ratio=0.0)
    assert torch.equal(none.tokens, ar.tokens)            # nothing pruned: AR exactly
    fv = get_decoder("fastv")
    logits, cache = fv.prefill(model, pre, k=K, ratio=0.5)
    res = fv.decode(model, (logits, cache), n)
    kept = S - 4                                          # 8 perception tokens, half pruned
    assert cache.keep.shape == (8, kept)
    for i in range(model.n_layers):
        assert _kv(cache.kv, i)[0].shape[2] == (S if i < K else kept) + n - 1
    model.fastv_drop_entries = False                      # reference: the pruned entries stay, masked
    ref, _, _ = fv.run(model, pre, k=K, ratio=0.5)
    model.fastv_drop_entries = True
    assert torch.equal(res.tokens, ref.tokens)
    assert not torch.equal(res.tokens, ar.tokens)         # random weights: pruning half the perception shows


def test_fastv_is_refused_without_attention_weights():
    model = tiny("llama", attn="sdpa")
    with pytest.raises(ValueError, match="'sdpa' attention does not return; valid: .*attn='eager'"):
        get_decoder("fastv").run(model, random_prefix(model.cfg, 1), k=1, ratio=0.5)


def test_families_and_vocabulary_checks():
    with pytest.raises(ValueError, match="valid: llama, qwen2, gpt2"):
        HFConfig(family="bert")
    with pytest.raises(ValueError, match="at least instr_vocab"):
        HFTokenModel(HFConfig(d_model=16, n_layers=1, n_heads=2, ff_dim=32, vocab=1100))
    with pytest.raises(ValueError, match="valid: bins, vocab"):
        tiny("llama").action_space = "logits"
    q = tiny("qwen2", chunk=1)                            # the third family decodes through the same contract
    pre = random_prefix(q.cfg, 2, seed=0)
    assert torch.equal(get_decoder("ar").run(q, pre)[0].tokens, generate_tokens(q, pre, q.tokens_per_chunk))


def test_checkpoint_is_a_save_pretrained_folder_plus_our_statistics(tmp_path):
    from transformers import AutoModelForCausalLM
    model = tiny("llama", dtype=torch.float32, chunk=4, suite="metaworld")
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    path = save_checkpoint(tmp_path / "ck", model, tok, InstructionTokenizer(max_len=16), {"kind": "teacher"})
    assert json.loads((path / "config.json").read_text())["model"]["family"] == "llama"
    lm = AutoModelForCausalLM.from_pretrained(path / "lm")          # the LM alone, by anyone
    assert type(lm).__name__ == "LlamaForCausalLM"
    loaded, atok, _, cfg = load_checkpoint(path, suite="metaworld", action_dim=4)
    pre = random_prefix(model.cfg, 2, seed=0)
    torch.testing.assert_close(loaded.prefill(pre)[0], model.prefill(pre)[0], rtol=0, atol=0)
    eager = load_checkpoint(path, attn="eager")[0]
    assert eager.lm.config._attn_implementation == "eager"
    (path / "projector.safetensors").unlink()
    with pytest.raises(CheckpointError, match="projector.safetensors"):
        load_checkpoint(path)


def test_cuda_is_refused_here_with_what_is_valid():
    from models.device import check_device
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    with pytest.raises(ValueError, match="no CUDA device here; valid: cpu"):
        check_device("cuda", "float32")
    with pytest.raises(ValueError, match="valid: float32, bfloat16, float16"):
        check_device("cpu", "float64")


@pytest.mark.skipif(not torch.cuda.is_available(), reason=NO_GPU)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_on_gpu_ar_equals_generate_and_jacobi_counts(dtype):
    model = tiny("llama", dtype=dtype).to("cuda")
    c = compare(model, random_prefixes(model.cfg, 8, 4, seed=0, device="cuda"))
    assert c["ar_vs_generate"] == 0                       # the same 1-token forwards, the same kernels
    assert c["early_exit_over_sigma"] == 0
    assert c["jacobi_vs_ar"] <= 0.05 * c["tokens"], c     # block vs 1-token numerics only (counted by bench.tools.hf_check)
