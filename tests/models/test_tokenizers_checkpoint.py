"""Tokenizer round trips and checkpoint errors."""
import json

import numpy as np
import pytest
import torch

from models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from models.synthetic import random_model, random_prefix
from models.tokenizers import ActionTokenizer, InstructionTokenizer


def test_round_trip_within_half_a_bin():
    rng = np.random.default_rng(0)
    acts = rng.normal(size=(5000, 7)) * [0.3, 0.5, 1, 2, 0.1, 0.1, 1]
    tok = ActionTokenizer.fit(acts, binary_dims=(6,))
    inside = acts[np.all((acts >= tok.q01) & (acts <= tok.q99), axis=1)]
    back = tok.decode(tok.encode(inside))
    err = np.abs(back - inside)[:, :6]
    assert (err <= tok.bin_width[:6] / 2 + 1e-6).all()
    assert set(np.unique(back[:, 6])) <= {-1.0, 1.0}
    assert (np.sign(inside[:, 6]) == back[:, 6]).all()
    toks = tok.encode(acts)
    assert toks.min() >= 0 and toks.max() <= 255
    assert (tok.decode(tok.encode(np.full((1, 7), 1e6)))[0, :6] <= tok.q99[:6]).all()   # clipped


def test_tokenizer_errors_and_state_dict():
    tok = ActionTokenizer.fit(np.random.default_rng(1).normal(size=(100, 4)))
    with pytest.raises(ValueError, match="expects 4"):
        tok.encode(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"\[0, 256\)"):
        tok.decode(np.full((1, 4), 256))
    tok2 = ActionTokenizer.from_state_dict(json.loads(json.dumps(tok.state_dict())))
    a = np.random.default_rng(2).normal(size=(10, 4))
    assert np.array_equal(tok.encode(a), tok2.encode(a))


def test_instruction_tokenizer_is_deterministic_and_padded():
    it = InstructionTokenizer(vocab_size=1024, max_len=8)
    a = it.encode("Pick up the puck, and place it at the goal!")
    assert np.array_equal(a, it.encode("pick up the puck and place it at the goal"))
    assert len(a) == 8 and a.min() >= 1
    b = it.encode("open the drawer")
    assert b[3:].tolist() == [0] * 5 and b[:3].min() >= 1


@pytest.fixture
def ckpt(tmp_path):
    m = random_model("tiny", suite="metaworld", action_dim=4)
    tok = ActionTokenizer.fit(np.random.default_rng(0).normal(size=(50, 4)))
    return save_checkpoint(tmp_path / "ck", m, tok, InstructionTokenizer(), {"note": "test"}), m


def test_checkpoint_round_trip(ckpt):
    path, m = ckpt
    m2, tok, itok, cfg = load_checkpoint(path, suite="metaworld", action_dim=4)
    pre = random_prefix(m.cfg, 2)
    assert torch.equal(m.prefill(pre)[0], m2.prefill(pre)[0])
    assert cfg["record"]["note"] == "test"


def test_checkpoint_errors_name_file_and_mismatch(ckpt):
    path, _ = ckpt
    with pytest.raises(CheckpointError, match="trained for suite 'metaworld', not 'libero_long'"):
        load_checkpoint(path, suite="libero_long")
    with pytest.raises(CheckpointError, match="action_dim 4, the suite needs 7"):
        load_checkpoint(path, action_dim=7)
    with pytest.raises(CheckpointError, match="missing.*nowhere"):
        load_checkpoint(path.parent / "nowhere")
    w = path / "model.safetensors"
    w.write_bytes(w.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="cannot read weights"):
        load_checkpoint(path)
    (path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(path)


def test_checkpoint_weights_config_mismatch(ckpt, tmp_path):
    path, _ = ckpt
    cfg = json.loads((path / "config.json").read_text())
    cfg["model"]["d_model"] = 96
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="do not match config.json"):
        load_checkpoint(path)
