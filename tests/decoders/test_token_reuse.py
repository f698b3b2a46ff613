"""Token reuse (decoders/token_reuse.py, TokenModel.prefill_reuse): an unchanged frame gives the full prefill's tokens;
the exact mode gives AR's chunk whatever changed; a patch is compared with the patch its keys and values were computed
on (a slow drift is caught); batches reuse what is unchanged in every row; bad uses are refused."""
import numpy as np
import pytest
import torch

from bench.execution.policy import TokenPolicy, warm_up
from decoders import get_decoder
from models.synthetic import random_model, random_prefix
from models.tokenizers import ActionTokenizer, InstructionTokenizer

REUSE = get_decoder("token_reuse")


def camera_model(seed=0):
    return random_model("tiny", 0.3, seed=seed, dtype=torch.float64, state_dim=0, image_size=16, wrist_size=8,
                        patch=4, image_encoder="conv")


def ar_tokens(m, pre):
    return get_decoder("ar").run(m, pre)[0].tokens


def moved(pre, seed):
    """The next call's prefix: new proprioception, the same frames."""
    g = torch.Generator().manual_seed(seed)
    return dict(pre, proprio=pre["proprio"] + torch.randn(pre["proprio"].shape, generator=g, dtype=pre["proprio"].dtype))


@pytest.mark.parametrize("exact", [False, True])
def test_an_unchanged_frame_reuses_every_camera_token_and_gives_the_full_prefills_tokens(exact):
    m = camera_model()
    carry = [{}]
    pre = random_prefix(m.cfg, 1, 0)
    first, _, _ = REUSE.run(m, pre, carry=carry, exact=exact)
    assert carry[0]["reused"] == 0 and torch.equal(first.tokens, ar_tokens(m, pre))
    for call in range(3):
        nxt = moved(pre, call)
        with torch.no_grad():
            full, _ = m.prefill(nxt)
            part, _ = m.prefill_reuse(nxt, carry[0]["cache"], torch.tensor([m.cfg.prefix_len - 1]))
        torch.testing.assert_close(part, full, rtol=0, atol=1e-10)
        res, _, _ = REUSE.run(m, nxt, carry=carry, exact=exact)
        assert carry[0]["reused"] == m.cfg.n_image_tokens == 20
        assert torch.equal(res.tokens, ar_tokens(m, nxt))


@pytest.mark.parametrize("seed", range(3))
def test_the_exact_mode_gives_ars_chunk_and_reuses_only_what_precedes_the_first_change(seed):
    m = camera_model(seed)
    carry = [{}]
    pre = random_prefix(m.cfg, 1, seed)
    REUSE.run(m, pre, carry=carry, exact=True)
    nxt = moved(pre, 9)
    img = nxt["image"].clone()
    img[0, 8:12, 4:8] = 255 - img[0, 8:12, 4:8]              # patch (2, 1) of the 4 x 4 agent view: token 9
    nxt["image"] = img
    res, _, _ = REUSE.run(m, nxt, carry=carry, exact=True)
    assert carry[0]["reused"] == 9
    assert torch.equal(res.tokens, ar_tokens(m, nxt))
    # the approximate mode reuses every unchanged token (19 of 20); its chunk is not promised to be AR's
    carry = [{}]
    REUSE.run(m, pre, carry=carry)
    REUSE.run(m, nxt, carry=carry)
    assert carry[0]["reused"] == 19


def test_a_patch_is_compared_with_the_patch_its_keys_and_values_were_computed_on():
    m = camera_model()
    carry = [{}]
    pre = random_prefix(m.cfg, 1, 0)
    pre["image"] = torch.full_like(pre["image"], 100)
    REUSE.run(m, pre, carry=carry, threshold=3.0)
    for call, (level, reused) in enumerate([(102, 20), (104, 19), (106, 20), (108, 19)]):
        nxt = moved(pre, call)
        img = nxt["image"].clone()
        img[0, :4, :4] = level                               # token 0 drifts by 2 per call
        nxt["image"] = img
        REUSE.run(m, nxt, carry=carry, threshold=3.0)
        # 2 from 100: reused; 4 from 100: recomputed (reference 104); 2 from 104: reused; 4 from 104: recomputed
        assert carry[0]["reused"] == reused, call


def test_a_batch_reuses_what_is_unchanged_in_every_row_and_exact_rows_are_ars():
    m = camera_model(1)
    pre = random_prefix(m.cfg, 2, 3)
    carry = [{}, {}]
    REUSE.run(m, pre, carry=carry, exact=True)
    nxt = moved(pre, 4)
    img = nxt["image"].clone()
    img[1, 12:, 12:] = 0                                     # row 1, last agent-view patch (token 15)
    nxt["image"] = img
    res, _, _ = REUSE.run(m, nxt, carry=carry, exact=True)
    assert [c["reused"] for c in carry] == [15, 15]
    assert torch.equal(res.tokens, ar_tokens(m, nxt))
    assert carry[0]["cache"].batch == carry[1]["cache"].batch == 1


def test_the_policy_empties_its_carry_at_reset_and_after_warm_up():
    m = camera_model()
    tok = ActionTokenizer(np.full(7, -1.0), np.full(7, 1.0))
    pol = TokenPolicy(m, tok, InstructionTokenizer(max_len=m.cfg.instr_len), "token_reuse", {"threshold": 1.0})
    task = type("T", (), {"instruction": "put the cube in the drawer", "name": "t"})()
    pre = random_prefix(m.cfg, 1, 0)
    obs = {"image": pre["image"][0].numpy(), "wrist_image": pre["wrist_image"][0].numpy(),
           "proprio": pre["proprio"][0].float().numpy()}
    pol.reset(task)
    warm_up(pol, obs, 3)
    assert pol._carry == {}
    pol.act(obs)
    assert pol.last["reused_tokens"] == 0
    pol.act(obs)
    assert pol.last["reused_tokens"] == 20
    pol.reset(task)
    pol.act(obs)
    assert pol.last["reused_tokens"] == 0


def test_bad_uses_are_refused():
    with pytest.raises(ValueError, match="token_reuse: option threshold=0.0 is invalid; valid: a float >= 0"):
        REUSE.resolve(random_model("tiny"))                  # no camera tokens
    with pytest.raises(ValueError, match="threshold=-1.0 is invalid"):
        REUSE.resolve(camera_model(), threshold=-1.0)
    m = camera_model()
    pre = random_prefix(m.cfg, 1, 0)
    with pytest.raises(ValueError, match="run it through a policy"):
        REUSE.run(m, pre)
    _, cache = m.prefill(pre)
    with pytest.raises(ValueError, match="rows must be sorted distinct prefix positions ending at the last one"):
        m.prefill_reuse(pre, cache, torch.tensor([3, 2, m.cfg.prefix_len - 1]))
    with pytest.raises(ValueError, match="rows must be sorted distinct prefix positions ending at the last one"):
        m.prefill_reuse(pre, cache, torch.tensor([3]))
    with pytest.raises(ValueError, match="reference holds 1 batch rows, the prefix 2"):
        m.prefill_reuse(random_prefix(m.cfg, 2, 0), cache, torch.tensor([m.cfg.prefix_len - 1]))


def test_method_labels_with_a_boolean_option_round_trip():
    from bench.methods import parse_method
    m = parse_method("libero_long", "token_reuse(exact=true)@teacher_pixels")
    assert m.opts == {"exact": True} and parse_method("libero_long", m.label) == m
    with pytest.raises(ValueError, match="option exact='yes' must be bool; valid: true or false"):
        parse_method("libero_long", "token_reuse(exact=yes)@teacher_pixels")
