"""`transformers` VLMs behind every decoder (models/hf_vlm.py), exactly: for each family, our AR equals the model's own
`generate` on its own inputs (input ids with the image placeholders, its processor's pixels) and Jacobi equals AR on
every token, in float32 and float64, at batch 1 and 8, and every row of a batch equals that row decoded alone; FastV
prunes the model's image positions (ratio 0: AR); token reuse on an unchanged frame and in its exact mode gives AR's
chunk. Tiny random-weight VLMs built from configs (nothing downloaded)."""
import numpy as np
import pytest
import torch
from conftest import importorskip_extra

importorskip_extra("transformers")

from bench.execution.policy import TokenPolicy  # noqa: E402
from bench.tools.hf_check import compare, random_prefixes  # noqa: E402
from decoders import get_decoder  # noqa: E402
from models.hf_vlm import FAMILIES, HFVLMModel, VLMConfig, random_vlm_model  # noqa: E402
from models.synthetic import random_prefix  # noqa: E402
from models.tokenizers import ActionTokenizer, InstructionTokenizer  # noqa: E402

CAUSAL = [f for f, fam in FAMILIES.items() if fam.causal_prefix]       # token reuse: every family but PaliGemma
AR, FASTV, REUSE = get_decoder("ar"), get_decoder("fastv"), get_decoder("token_reuse")
MODELS = {}


def tiny(family, dtype=torch.float64, attn="sdpa"):
    """One model per (family, dtype, attention) for the whole file: building one costs more than decoding with it."""
    key = (family, dtype, attn)
    if key not in MODELS:
        MODELS[key] = random_vlm_model(family, weight_std=0.1, attn=attn, dtype=dtype, chunk=2, action_dim=4)
    return MODELS[key]


def ar_tokens(m, pre):
    return AR.run(m, pre)[0].tokens


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("family", FAMILIES)
def test_ar_equals_generate_and_jacobi_equals_ar(family, dtype):
    """48 prefix rows per family and dtype (4 batches of 8, 16 of 1), n = 8 tokens each: 384 tokens compared."""
    model = tiny(family, dtype)
    for B, count in ((8, 4), (1, 16)):
        c = compare(model, random_prefixes(model.cfg, B, count, seed=B), sigmas=(1,))
        assert c["tokens"] == B * count * 8
        assert c["ar_vs_generate"] == 0 and c["jacobi_vs_ar"] == 0, c
        assert c["early_exit_over_sigma"] == 0 and c["jacobi_max_passes"] <= 8 + 1, c


@pytest.mark.parametrize("family", FAMILIES)
def test_every_batch_row_equals_that_row_decoded_alone_float32(family):
    model = tiny(family, torch.float32)
    pre = random_prefix(model.cfg, 8, seed=11)
    batched = {d: get_decoder(d).run(model, pre)[0].tokens for d in ("ar", "jacobi")}
    for i in range(8):
        row = {k: v[i:i + 1] for k, v in pre.items()}
        for d, tokens in batched.items():
            assert torch.equal(get_decoder(d).run(model, row)[0].tokens, tokens[i:i + 1]), (d, i)


def test_paligemmas_prefix_attends_both_ways_in_eager_as_in_generate():
    """Eager attention is causal unless token_type_ids mark the prefix (sdpa is not): our prefill marks it, so AR
    equals generate there too, and the instruction's keys depend on the frame after it; a causal family's do not."""
    model = tiny("paligemma", torch.float64, "eager")
    c = compare(model, random_prefixes(model.cfg, 8, 1, seed=3), sigmas=())
    assert c["ar_vs_generate"] == 0 and c["jacobi_vs_ar"] == 0, c
    for family, both_ways in (("paligemma", True), ("llava", False)):
        m = tiny(family, torch.float64, "eager")
        pre = random_prefix(m.cfg, 1, seed=3)
        frames = (pre, dict(pre, image=255 - pre["image"]))
        keys = [m.prefill(p)[1].kv.layers[1].keys[:, :, :m.cfg.instr_len] for p in frames]    # layer 1 sees layer 0
        assert torch.equal(*keys) is not both_ways, family


@pytest.mark.parametrize("family", FAMILIES)
def test_the_image_block_follows_the_familys_own_placeholder_rule(family):
    model = tiny(family)
    c, tc = model.cfg, model.lm.config
    inputs = model.generate_inputs(random_prefix(c, 2, seed=0))
    ids = inputs["input_ids"]
    assert ids.shape == (2, c.prefix_len) and torch.equal(ids[:, :c.instr_len], random_prefix(c, 2, 0)["instruction"])
    slots = (ids == tc.image_token_id).nonzero()[:, 1].view(2, -1)[0]
    assert slots.tolist() == list(range(c.perception.start, c.perception.stop))      # the contiguous placeholders
    vision = tc.vision_config
    if family == "llava":           # CLIP's patches, its CLS feature dropped ("default" feature selection)
        rule = (vision.image_size // vision.patch_size) ** 2
    elif family == "paligemma":
        rule = tc.text_config.num_image_tokens
    elif family.startswith("qwen"):  # the processor's grid, merged 2 x 2; the block opens and closes with its tokens
        grid = inputs["image_grid_thw"]
        assert grid.tolist() == [[1, 8, 8]] * 2
        rule = int(grid[0].prod()) // vision.spatial_merge_size ** 2
        assert ids[0, c.perception.start - 1] == tc.vision_start_token_id
        assert ids[0, c.perception.stop] == tc.vision_end_token_id
    else:                           # pixel shuffle, as the model computes it
        rule = model.lm.model.image_seq_len
    assert len(slots) == rule == c.n_image_tokens
    pre = random_prefix(c, 1, seed=4)
    with torch.no_grad():                          # the frame reaches the logits through the vision tower
        assert not torch.allclose(model.prefill(pre)[0], model.prefill(dict(pre, image=255 - pre["image"]))[0])


@pytest.mark.parametrize("family", FAMILIES)
def test_fastv_prunes_the_models_image_positions_and_ratio_0_is_ar(family):
    model = tiny(family, attn="eager")
    c, n, K = model.cfg, model.tokens_per_chunk, 1
    pre = random_prefix(c, 8, seed=5)
    ar = ar_tokens(model, pre)
    assert torch.equal(FASTV.run(model, pre, k=K, ratio=0.0)[0].tokens, ar)
    logits, cache = FASTV.prefill(model, pre, k=K, ratio=0.5)
    res = FASTV.decode(model, (logits, cache), n)
    N = c.n_image_tokens
    assert cache.keep.shape == (8, c.prefix_len - N // 2)
    outside = [p for p in range(c.prefix_len) if not c.perception.start <= p < c.perception.stop]
    assert all(set(outside) <= set(row.tolist()) for row in cache.keep)        # only image positions are pruned
    keys = [(cache.kv.layers[i].keys.shape[2]) for i in range(c.n_layers)]
    assert keys == [c.prefix_len + n - 1, c.prefix_len - N // 2 + n - 1]        # layer >= K: the kept ones only
    model.fastv_drop_entries = False                      # reference: the pruned entries stay, masked
    try:
        ref = FASTV.run(model, pre, k=K, ratio=0.5)[0].tokens
    finally:
        model.fastv_drop_entries = True
    assert torch.equal(res.tokens, ref)
    assert not torch.equal(res.tokens, ar)               # random weights: pruning half the image tokens shows


def test_fastv_is_refused_without_attention_weights():
    model = tiny("llava")
    with pytest.raises(ValueError, match="'sdpa' attention does not return; valid: .*attn='eager'"):
        FASTV.run(model, random_prefix(model.cfg, 1), k=1, ratio=0.5)


def changed_patch(pre, model, row=1, col=2):
    """The prefix with the patch of one image token (row, col) inverted in every frame."""
    p, img = model.patch, pre["image"].clone()
    img[:, row * p:(row + 1) * p, col * p:(col + 1) * p] = 255 - img[:, row * p:(row + 1) * p, col * p:(col + 1) * p]
    return dict(pre, image=img)


@pytest.mark.parametrize("family", CAUSAL)
def test_token_reuse_on_an_unchanged_frame_and_in_the_exact_mode_gives_ars_chunk(family):
    model = tiny(family)
    N = model.cfg.n_image_tokens
    for B in (1, 2):
        pre = random_prefix(model.cfg, B, seed=6)
        for exact in (False, True):
            carry = [{} for _ in range(B)]
            assert torch.equal(REUSE.run(model, pre, carry=carry, exact=exact)[0].tokens, ar_tokens(model, pre))
            assert carry[0]["reused"] == 0                                    # the first call: a full prefill
            res, _, _ = REUSE.run(model, pre, carry=carry, exact=exact)      # the same frame: every image token
            assert carry[0]["reused"] == N and torch.equal(res.tokens, ar_tokens(model, pre))
        nxt = changed_patch(pre, model)
        res, _, _ = REUSE.run(model, nxt, carry=carry, exact=True)          # one patch changed: its whole camera
        assert carry[0]["reused"] == 0 and torch.equal(res.tokens, ar_tokens(model, nxt))


def test_a_policy_reuses_an_episodes_frames_and_acts_as_ar():
    """Through the policy (bench.execution.policy): the carry is the episode's, emptied at reset; the exact mode's
    actions are AR's on every call while an unchanged frame reuses every image token."""
    model = tiny("qwen2_vl")
    tok, itok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0)), InstructionTokenizer(max_len=model.cfg.instr_len)
    reuse = TokenPolicy(model, tok, itok, "token_reuse", {"exact": True})
    ar = TokenPolicy(model, tok, itok, "ar")
    task = type("T", (), {"instruction": "put the bowl on the plate", "name": "t"})()
    frame = random_prefix(model.cfg, 1, seed=12)["image"]
    frames = [frame, frame, changed_patch({"image": frame}, model)["image"], frame]
    for pol in (reuse, ar):
        pol.reset(task)
    reused = []
    for f in frames:
        obs = {"image": f[0].numpy()}
        np.testing.assert_array_equal(reuse.act(obs), ar.act(obs))
        reused.append(reuse.last["reused_tokens"])
    assert reused == [0, model.cfg.n_image_tokens, 0, 0]


@pytest.mark.parametrize("family", CAUSAL)
def test_token_reuse_approximate_mode_reuses_the_unchanged_patches(family):
    """VLA-Cache's rule: the tokens of unchanged patches keep their keys and values (computed on the old frame's
    features: an approximation, measured in docs/research/vlm.md, not asserted here)."""
    model = tiny(family)
    pre = random_prefix(model.cfg, 1, seed=7)
    carry = [{}]
    REUSE.run(model, pre, carry=carry)
    nxt = changed_patch(pre, model)
    REUSE.run(model, nxt, carry=carry)
    assert carry[0]["reused"] == model.cfg.n_image_tokens - 1
    assert torch.equal(carry[0]["frames"]["image"], nxt["image"])          # the changed patch's reference renewed


@pytest.mark.parametrize("family", ["llava", "qwen2_vl", "smolvlm"])
def test_prefill_reuse_of_scattered_rows_on_an_unchanged_frame_equals_the_full_prefill(family):
    """The 4-D mask path: reused keys and values between recomputed rows, at their own (M-RoPE) positions."""
    model = tiny(family)
    P = model.cfg.prefix_len
    pre = random_prefix(model.cfg, 2, seed=8)
    full, ref = model.prefill(pre)
    rows = torch.tensor(sorted({*range(model.cfg.perception.start, P, 3), P - 1}))
    part, cache = model.prefill_reuse(pre, ref, rows)
    torch.testing.assert_close(part, full, rtol=0, atol=1e-10)
    assert cache.length == P and ref.length == P
    tok = torch.randint(0, 256, (2, 5))
    torch.testing.assert_close(model.forward(tok, cache, P), model.forward(tok, ref, P), rtol=0, atol=1e-10)


def test_one_forward_fused_prefill_block_equals_prefill_then_forward():
    model = tiny("qwen2_vl")
    pre = random_prefix(model.cfg, 3, seed=9)
    tok = torch.randint(0, 256, (3, 7))
    fused, cache = model.prefill_block(pre, tok)
    first, ref = model.prefill(pre)
    torch.testing.assert_close(fused, torch.cat([first[:, None], model.forward(tok, ref, ref.length)], 1),
                               rtol=0, atol=1e-10)
    assert cache.length == ref.length
    assert torch.equal(get_decoder("one_forward").run(model, pre, sigma=9)[0].tokens, ar_tokens(model, pre))


@pytest.mark.parametrize("argv,needle", [
    (["--hf", "llama", "--hf-vlm", "llava"], "--hf and --hf-vlm name two models — valid: one of --checkpoint, --hf"),
    (["--hf-vlm", "llava", "--size", "openvla"], "--size: size 'openvla' is GPU only"),
    (["--hf-vlm", "llava", "--size", "3m"], "--size: unknown VLM size '3m' — valid: tiny, 1b, openvla"),
    (["--hf-vlm", "paligemma", "--methods", "ar,fastv:k=1"], "'sdpa' attention does not return"),
])
def test_micro_refuses_bad_vlm_flags_before_any_work(argv, needle, capsys):
    from bench.tools import micro
    assert micro.main(argv) == 2
    assert needle in capsys.readouterr().err


def test_bad_inputs_are_refused_with_what_is_valid():
    model = tiny("llava")
    pre = random_prefix(model.cfg, 1, seed=0)
    with pytest.raises(ValueError, match=r"valid: uint8 frames \(batch, 64, 64, 3\)"):
        model.prefill(dict(pre, image=pre["image"][:, :32]))
    with pytest.raises(ValueError, match="valid: uint8 frames"):
        model.prefill(dict(pre, image=pre["image"].float()))
    with pytest.raises(ValueError, match=r"must lie in \[0, 1024\)"):
        model.prefill(dict(pre, instruction=pre["instruction"] + 1024))
    with pytest.raises(ValueError, match="unknown VLM family 'gemma3'; valid: llava, paligemma"):
        VLMConfig(family="gemma3")
    with pytest.raises(ValueError, match="valid: a multiple of patch x merge = 14"):
        VLMConfig(family="qwen2_vl", vision_size=49)
    with pytest.raises(ValueError, match="valid: a multiple of 8"):
        VLMConfig(family="llava", image_size=60)
    with pytest.raises(ValueError, match="GPU only: .*valid: --device cuda"):
        random_vlm_model("llava", "openvla")
    with pytest.raises(KeyError, match="valid families for it: llava"):
        random_vlm_model("qwen2_vl", "openvla", device="cuda")
    with pytest.raises(KeyError, match="valid: tiny, 1b, openvla"):
        random_vlm_model("llava", "huge")
    with pytest.raises(ValueError, match="placeholder rule gives 64 image tokens, the config 16"):
        HFVLMModel(VLMConfig(family="llava", vision_size=28), vlm=model.lm)
    with pytest.raises(NotImplementedError, match="random weights only"):
        model.forward_train(pre, torch.zeros(1, 8, dtype=torch.long))
    pali = tiny("paligemma")
    with pytest.raises(ValueError, match="token reuse needs a causal prefix, and paligemma attends bidirectionally"):
        REUSE.run(pali, random_prefix(pali.cfg, 1), carry=[{}])
    with pytest.raises(ValueError, match="rows must be sorted"):
        model.prefill_reuse(pre, model.prefill(pre)[1], torch.tensor([3, 2, model.cfg.prefix_len - 1]))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine (torch.cuda.is_available() "
                                                          "is False)")
@pytest.mark.parametrize("family", ["llava", "qwen2_vl"])
def test_on_gpu_ar_equals_generate_built_on_cpu_then_moved(family):
    model = random_vlm_model(family, weight_std=0.1, chunk=2, action_dim=4).to("cuda")   # buffers move along
    c = compare(model, random_prefixes(model.cfg, 8, 2, seed=0, device="cuda"), sigmas=(1,))
    assert c["ar_vs_generate"] == 0 and c["early_exit_over_sigma"] == 0, c
    assert c["jacobi_vs_ar"] <= 0.05 * c["tokens"], c     # block vs 1-token kernels: numerics only
