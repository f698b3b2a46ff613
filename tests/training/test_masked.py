"""The masked-chunk objective (training/masked.py, `training.train --objective mask`): the masking it draws is what
it says, the loss reads only masked slots, a diffusion policy trains, resumes bit for bit and loads as a
chunk-attention model, an AR teacher warm-starts one, and what cannot combine is refused."""
import json

import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN
from safetensors.torch import load_file

from models.checkpoint import load_checkpoint
from models.synthetic import random_model, random_prefix
from training import train
from training.masked import block_widths, mask_batch, masked_loss

TINY = TINY_TRAIN


@pytest.fixture(scope="module")
def demos(train_demo_files):
    return train_demo_files


def test_mask_batch_draws_blocks_of_whole_steps_and_masks_within_each():
    g = torch.Generator().manual_seed(0)
    tokens = torch.randint(0, 256, (400, 16), generator=g)
    inputs, masked, width = mask_batch(tokens, 256, 4, 4, g)
    assert set(width.tolist()) == {4, 8, 16} and block_widths(4, 4) == [4, 8, 16]
    assert torch.equal(inputs[masked], torch.full_like(inputs[masked], 256))
    assert torch.equal(inputs[~masked], tokens[~masked])
    for b in range(400):
        w = int(width[b])
        per_block = masked[b].view(-1, w).sum(1)
        assert (per_block >= 1).all()                   # every block has something to predict
    share = (width == 16).float().mean()
    assert 0.4 < share < 0.6                            # half the samples see the whole chunk (BLOCK_SHARE)
    ratio = masked[width == 16].float().mean()
    assert 0.55 < ratio < 0.75                          # E[cos(pi u / 2)] = 2 / pi, plus the ceiling's rounding


def test_the_loss_reads_masked_slots_only():
    m = random_model("tiny", 0.3, attention="chunk").train()
    pre = random_prefix(m.cfg, 8, 0)
    tokens = torch.randint(0, 256, (8, m.tokens_per_chunk))
    l1 = masked_loss(m, pre, tokens, torch.Generator().manual_seed(3))
    inputs, masked, _ = mask_batch(tokens, m.cfg.mask_id, m.cfg.action_dim, m.cfg.chunk,
                                   torch.Generator().manual_seed(3))
    other = torch.where(masked, torch.randint(0, 256, tokens.shape), tokens)   # change only the masked targets...
    l2 = masked_loss(m, pre, other, torch.Generator().manual_seed(3))
    assert l1.item() != pytest.approx(l2.item())          # ...and the loss moves: it reads them
    # by hand: cross-entropy of the masked slots' logits against their tokens, nothing else
    logits = m.forward_masked(pre, inputs, mask_batch(tokens, m.cfg.mask_id, m.cfg.action_dim, m.cfg.chunk,
                                                      torch.Generator().manual_seed(3))[2])
    by_hand = torch.nn.functional.cross_entropy(logits[masked], tokens[masked])
    assert l1.item() == pytest.approx(by_hand.item(), rel=1e-6)


def test_a_diffusion_policy_trains_resumes_and_loads(demos, tmp_path):
    common = ["--suite", "metaworld", "--data", demos, *TINY, "--objective", "mask", "--save-every", "3"]
    assert train.main([*common, "--out", str(tmp_path / "full"), "--state", str(tmp_path / "full.pt")]) == 0
    # the state written at step 3 is what an interrupted run leaves; a resumed run finishes it bit for bit (the
    # masks are drawn from the run's generator, which the state keeps)
    assert train.main([*common, "--out", str(tmp_path / "half"), "--state", str(tmp_path / "full.pt"),
                       "--resume"]) == 0
    cfg = json.loads((tmp_path / "full" / "config.json").read_text())
    assert cfg["model"]["attention"] == "chunk" and cfg["record"]["kind"] == "diffusion"
    assert "masked-chunk" in cfg["record"]["objective"] and "val_token_acc" in cfg["record"]["history"][-1]
    model = load_checkpoint(tmp_path / "full")[0]
    assert model.attention == "chunk" and model.action_emb.weight.shape[0] == model.vocab_size + 1
    a, b = (load_file(str(tmp_path / f / "model.safetensors")) for f in ("full", "half"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    resumed = json.loads((tmp_path / "half" / "config.json").read_text())["record"]["history"]
    assert [h["val_loss"] for h in resumed] == [h["val_loss"] for h in cfg["record"]["history"]]


def test_an_ar_teacher_warm_starts_a_diffusion_policy_and_bad_combinations_are_refused(demos, tmp_path, capsys):
    base = ["--suite", "metaworld", "--data", demos, *TINY]
    assert train.main([*base, "--out", str(tmp_path / "ar"), "--state", str(tmp_path / "ar.pt")]) == 0
    assert train.main([*base, "--objective", "mask", "--init", str(tmp_path / "ar"), "--steps", "1",
                       "--out", str(tmp_path / "mask"), "--state", str(tmp_path / "mask.pt")]) == 0
    ar, mask = (load_file(str(tmp_path / f / "model.safetensors")) for f in ("ar", "mask"))
    assert mask["action_emb.weight"].shape[0] == ar["action_emb.weight"].shape[0] + 1
    rec = json.loads((tmp_path / "mask" / "config.json").read_text())["record"]
    assert rec["init_from"]["attention"] == "causal -> chunk (mask token added)"
    capsys.readouterr()
    assert train.main([*base, "--objective", "mask", "--arch", "llama", "--out", str(tmp_path / "x")]) == 2
    assert "--objective mask trains our transformer's chunk attention" in capsys.readouterr().err
    assert train.main([*base, "--objective", "mask", "--init", str(tmp_path / "ar"), "--keep", "1",
                       "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "cannot be combined with --keep" in err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    assert np.isfinite(rec["train_wall_s"])
