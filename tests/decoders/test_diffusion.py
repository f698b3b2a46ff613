"""Discrete-diffusion decoders (decoders/diffusion.py) on chunk-attention models (models/attention.py), float64:
the cached, fused decoding equals a plain re-implementation on the training pass (no cache), block by block; the
attention rule is what it says; the counts are the calls made; a model of the other kind is refused."""
import math

import pytest
import torch

from decoders import get_decoder
from decoders.diffusion import still_masked
from models.attention import chunk_mask
from models.synthetic import random_model, random_prefix

MP, PAR, BD = get_decoder("mask_predict"), get_decoder("parallel"), get_decoder("block_diffusion")


@pytest.fixture(scope="module")
def chunk_models():
    return [random_model(size, 0.3, seed=5, dtype=torch.float64, attention="chunk", image_size=16, patch=8)
            for size in ("tiny", "small")]


def reference(model, prefix, steps: int, block: int | None, remask: bool, schedule: str) -> torch.Tensor:
    """Mask-predict written plainly on forward_masked (the whole sequence, no cache, nothing fused): blocks left to
    right, later blocks masked (block-causal attention hides them anyway)."""
    n, M = model.tokens_per_chunk, model.mask_id
    w = n if block is None else block * model.action_dim
    B = prefix["instruction"].shape[0]
    tokens = torch.full((B, n), M, dtype=torch.long)
    for s in range(0, n, w):
        conf = torch.zeros(B, w, dtype=torch.float64)
        for k in range(1, steps + 1):
            logits = model.forward_masked(prefix, tokens, w)[:, s:s + w]
            p, pred = logits.softmax(-1).max(-1)
            blk = tokens[:, s:s + w]
            hidden = blk == M
            blk = torch.where(hidden, pred, blk)
            conf = torch.where(hidden, p, conf)
            m = still_masked(w, k, steps, schedule)
            for b in range(B):                       # the m least confident candidates of each row, one by one
                cand = conf[b] if remask else torch.where(hidden[b], conf[b], torch.tensor(math.inf))
                for i in cand.argsort()[:m]:
                    blk[b, i] = M
            tokens[:, s:s + w] = blk
    return tokens


CASES = [(1, None, True, "cosine"), (2, None, True, "cosine"), (4, None, True, "cosine"), (4, None, False, "cosine"),
         (3, None, True, "linear"), (1, 1, True, "cosine"), (2, 1, True, "cosine"), (3, 2, False, "linear"),
         (2, 4, True, "cosine")]


def check_against_reference(models: dict, rows, steps: int, block, remask: bool, schedule: str) -> int:
    """mask_predict (block None) or block_diffusion on every model and (batch, seed) of `rows` equal the plain
    reference, leave no mask token and make exactly blocks x steps calls; -> prefix rows checked."""
    checked = 0
    for name, m in models.items():
        for batch, seed in rows:
            pre = random_prefix(m.cfg, batch, seed)
            if block is None:
                res, _, _ = MP.run(m, pre, steps=steps, remask=remask, schedule=schedule)
            else:
                res, _, _ = BD.run(m, pre, block=block, steps=steps, remask=remask, schedule=schedule)
            ref = reference(m, pre, steps, block, remask, schedule)
            assert torch.equal(res.tokens, ref), (name, steps, block, remask, schedule, batch, seed)
            assert (res.tokens < m.vocab_size).all()              # no mask token left
            blocks = 1 if block is None else m.cfg.chunk // block
            assert (res.forward_passes == blocks * steps).all()   # every call, the fused first one included
            checked += batch
    return checked


@pytest.mark.parametrize("steps,block,remask,schedule", CASES)
def test_cached_fused_decoding_equals_the_plain_reference(chunk_models, steps, block, remask, schedule):
    rows = [(1, s) for s in range(6)] + [(5, 20 + s) for s in range(3)]
    assert check_against_reference(dict(enumerate(chunk_models)), rows, steps, block, remask, schedule) >= 40


def test_parallel_is_one_call_of_every_slots_argmax(chunk_models):
    for m in chunk_models:
        pre = random_prefix(m.cfg, 4, 3)
        res, _, _ = PAR.run(m, pre)
        masks = torch.full((4, m.tokens_per_chunk), m.mask_id)
        assert torch.equal(res.tokens, m.forward_masked(pre, masks).argmax(-1))
        assert (res.forward_passes == 1).all()
        one, _, _ = MP.run(m, pre, steps=1)
        assert torch.equal(one.tokens, res.tokens)


def test_instruction_cache_and_batch_rows_change_nothing(chunk_models):
    m = chunk_models[1]
    pre = random_prefix(m.cfg, 6, 9)
    cached = {**pre, "instruction_kv": m.encode_instruction(pre["instruction"])}
    for dec, opts in ((MP, {"steps": 3}), (BD, {"block": 2, "steps": 2}), (PAR, {})):
        a = dec.run(m, pre, **opts)[0].tokens
        assert torch.equal(a, dec.run(m, cached, **opts)[0].tokens)
        alone = torch.cat([dec.run(m, {k: v[i:i + 1] for k, v in pre.items()}, **opts)[0].tokens for i in range(6)])
        assert torch.equal(a, alone)


def test_the_attention_rule():
    m = chunk_mask(0, 7, 3, 2)            # prefix of 3, then two blocks of 2 and one of 2 (one cut short)
    expect = torch.tensor([[1, 0, 0, 0, 0, 0, 0],
                           [1, 1, 0, 0, 0, 0, 0],
                           [1, 1, 1, 0, 0, 0, 0],
                           [1, 1, 1, 1, 1, 0, 0],
                           [1, 1, 1, 1, 1, 0, 0],
                           [1, 1, 1, 1, 1, 1, 1],
                           [1, 1, 1, 1, 1, 1, 1]], dtype=torch.bool)
    assert torch.equal(m, expect)
    assert torch.equal(chunk_mask(3, 4, 3, 2), expect[3:])          # rows on top of a cache: the same rule
    per_sample = chunk_mask(0, 7, 3, torch.tensor([2, 4]))
    assert torch.equal(per_sample[0, 0], expect) and torch.equal(per_sample[1, 0], chunk_mask(0, 7, 3, 4))


def test_schedule_unmasks_at_least_one_slot_per_call_and_ends_empty():
    for w in (4, 7, 16, 28):
        for steps in (1, 2, 3, 4, 8, 40):
            for schedule in ("cosine", "linear"):
                left = [w] + [still_masked(w, k, steps, schedule) for k in range(1, steps + 1)]
                assert left[-1] == 0 and all(b <= a for a, b in zip(left, left[1:]))
                assert all(b < a for a, b in zip(left, left[1:]) if a > 0)


def test_a_model_of_the_other_kind_is_refused(chunk_models):
    causal = random_model("tiny", 0.3, seed=5)
    with pytest.raises(ValueError, match="chunk-attention"):
        MP.resolve(causal)
    with pytest.raises(ValueError, match="valid decoders for it: block_diffusion, mask_predict, parallel"):
        get_decoder("jacobi").resolve(chunk_models[0])
    with pytest.raises(ValueError, match="valid: a number of time steps dividing the chunk"):
        BD.resolve(chunk_models[0], block=3)


def test_through_the_policy_check_ar_compares_with_the_ar_model_on_its_own_prefix():
    """A diffusion policy's --check-ar decodes AR with another model (its suite's teacher by default): on the prefix
    without the diffusion model's cached instruction keys and values, which would be wrong for the teacher."""
    import numpy as np
    from conftest import tiny_model

    from bench.execution.policy import TokenPolicy
    from bench.execution.rollout import run_episode
    from models.tokenizers import ActionTokenizer, InstructionTokenizer
    from suites import get_suite

    suite = get_suite("metaworld")
    task = suite.task("reach")
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    teacher, diffusion = tiny_model().double().eval(), tiny_model(attention="chunk").double().eval()
    pol = TokenPolicy(diffusion, tok, InstructionTokenizer(max_len=12), "mask_predict", {"steps": 2},
                      check_ar=True, ar_model=teacher)
    alone = TokenPolicy(teacher, tok, InstructionTokenizer(max_len=12), "ar")
    _, decs = run_episode(task.make_env(), pol, task, suite.seed("reach", "eval", 0), max_steps=12)
    assert pol.instruction_cache and len(decs) == 3 and all(d["iterations"] == 2 for d in decs)
    assert all(0 <= d["agreement_ar"] <= 1 for d in decs)
    # the AR reference is the teacher's own AR output on the same observation
    env = task.make_env()
    obs, _ = env.reset(seed=suite.seed("reach", "eval", 0))
    pol.reset(task, 0)
    alone.reset(task, 0)
    pol.act(obs)
    alone.act(obs)
    want = (pol.last["token_ids"] == alone.last["token_ids"]).mean()
    assert pol.last["agreement_ar"] == pytest.approx(want)
