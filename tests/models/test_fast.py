"""FAST-style action tokens (models/fast.py): DCT + scale + round + BPE with an end token. The coefficients survive
encode -> decode exactly, so the only round-trip error is the rounding's (bounded by the scale); ids are ended and
padded; what cannot be read is counted and decoded as FAST's decoder does; the tokenizer saves and loads; and a
policy trained with it (training.train --action-tokenizer fast) runs through the harness, its records counting
tokens and malformed chunks."""
import json

import numpy as np
import pytest

from models.fast import FastTokenizer, load_action_tokenizer
from models.tokenizers import ActionTokenizer


def smooth_chunks(n=600, T=4, D=4, seed=0):
    """Chunks like a controller's: a level and a slope per dimension, clipped, the last dimension a gripper."""
    g = np.random.default_rng(seed)
    level, slope = g.uniform(-1, 1, (n, 1, D)), g.normal(0, 0.1, (n, 1, D))
    a = np.clip(level + slope * np.arange(T)[None, :, None], -1, 1)
    a[..., -1] = np.sign(level[..., -1])
    return a


@pytest.fixture(scope="module")
def tok():
    return FastTokenizer.fit(smooth_chunks(), binary_dims=(3,), vocab=128)


def test_coefficients_round_trip_exactly_and_the_error_is_the_roundings(tok):
    a = smooth_chunks(200, seed=1)
    ids = tok.encode_chunks(a)
    rec, bad = tok.decode_chunks(ids)
    assert not bad.no_end.any() and not bad.undecodable.any()
    # the string survives BPE: decoding the ids gives back the very coefficients (clipped to the fitted range)
    s = ["".join(tok._strings[t] for t in row[: n - 1]) for row, n in zip(ids, tok.lengths(ids))]
    assert s == tok._strings_of(tok.coefficients(a))
    # orthonormal DCT: the rounding's error (<= 0.5 / scale per coefficient) bounds the error of each chunk in L2
    x_err = np.linalg.norm((rec - a)[..., :3] / 1.0, axis=1)            # the normalised range is [-1, 1] here
    assert (x_err <= 0.5 / tok.scale * np.sqrt(4) + 1e-9).all()
    assert np.array_equal(rec[..., 3], a[..., 3])                       # the binary dimension by its sign


def test_ids_end_and_pad_with_the_end_token_and_compress(tok):
    ids = tok.encode_chunks(smooth_chunks(200, seed=2))
    n = tok.lengths(ids)
    assert ids.shape == (200, tok.max_tokens) and (n <= tok.max_tokens).all()
    for row, k in zip(ids, n):
        assert row[k - 1] == tok.end_token and (row[k:] == tok.end_token).all()
        assert (row[: k - 1] < tok.n_bpe).all()
    assert n.mean() < 16                      # fewer tokens than the 16 bins of a 4 x 4 chunk
    assert tok.vocab_size == tok.n_bpe + 1 == 128 + 1


def test_malformed_output_is_counted_and_decoded_as_fasts_decoder_does(tok):
    good = tok.encode_chunks(smooth_chunks(3, seed=3))
    no_end = good.copy()
    no_end[0, :] = good[0, 0]                 # the first token repeated to the maximum: no end, wrong length
    cut = good.copy()
    cut[1, 0] = tok.end_token                 # ended at once: no coefficients
    out_of_vocab = good.copy()
    out_of_vocab[2, 0] = -1
    bad_ids = np.concatenate([no_end[:1], cut[1:2], out_of_vocab[2:3], good[:1]])
    actions, bad = tok.decode_chunks(bad_ids)
    assert bad.no_end.tolist() == [True, False, False, False]
    assert bad.undecodable.tolist() == [True, True, True, False]
    mid = (tok.norm.q01 + tok.norm.q99) / 2
    assert np.allclose(actions[1, :, :3], mid[:3])      # zero coefficients: the middle of every range
    assert np.allclose(actions[3], tok.decode_chunks(good[:1])[0][0])


def test_saved_and_loaded_it_encodes_the_same(tok):
    state = json.loads(json.dumps(tok.state_dict()))
    back = load_action_tokenizer(state)
    a = smooth_chunks(50, seed=4)
    assert np.array_equal(back.encode_chunks(a), tok.encode_chunks(a))
    assert isinstance(load_action_tokenizer(ActionTokenizer(np.zeros(2), np.ones(2)).state_dict()), ActionTokenizer)


def test_bad_inputs_are_refused_with_what_is_valid(tok):
    with pytest.raises(ValueError, match=r"valid: \(N, 4, 4\) chunks"):
        tok.encode_chunks(np.zeros((2, 5, 4)))
    with pytest.raises(ValueError, match="smaller than its"):
        FastTokenizer.fit(smooth_chunks(), vocab=4)
    wild = smooth_chunks(1, seed=5)
    wild[0, :, 0] = [-1, 1, -1, 1]            # all high frequency: more tokens than any training chunk
    short = FastTokenizer(tok.norm, tok.chunk, tok.scale, tok.lo, tok.hi, tok.bpe_json, max_tokens=2)
    with pytest.raises(ValueError, match="more than max_tokens"):
        short.encode_chunks(wild)


def test_a_fast_policy_trains_and_runs_through_the_harness(tmp_path, train_demo_files, capsys):
    from bench.execution.policy import TokenPolicy
    from bench.execution.rollout import run_episode
    from models.checkpoint import load_checkpoint
    from suites import get_suite
    from tests.conftest import TINY_TRAIN
    from training.train import main as train
    out = tmp_path / "fast"
    train(["--suite", "metaworld", "--data", train_demo_files, "--out", str(out), "--state", str(tmp_path / "s.pt"),
           "--action-tokenizer", "fast", "--fast-vocab", "64", *TINY_TRAIN])
    model, atok, itok, cfg = load_checkpoint(out, suite="metaworld")
    assert atok.kind == "fast" and model.end_token == model.vocab_size - 1 == atok.end_token
    assert model.tokens_per_chunk == atok.max_tokens
    figures = cfg["record"]["action_tokens"]
    assert figures["train"]["tokens_mean"] <= figures["max_tokens"] and figures["train"]["undecodable"] == 0
    suite = get_suite("metaworld")
    task = suite.task("reach")
    for dec in ("ar", "jacobi", "early_exit", "speculative"):
        opts = {"draft": "prev"} if dec == "speculative" else {}
        pol = TokenPolicy(model.double(), atok, itok, dec, opts, check_ar=True)
        _, decs = run_episode(task.make_env(), pol, task, suite.seed("reach", "eval", 0), max_steps=12)
        assert len(decs) == 3
        for d in decs:                        # the decode rows count the chunk's tokens and what was malformed
            assert 1 <= d["tokens"] <= model.tokens_per_chunk
            assert d["no_end"] in (0, 1) and d["undecodable"] in (0, 1)
            assert d["no_end"] or d["token_ids"][d["tokens"] - 1] == atok.end_token
            if dec != "early_exit":
                assert d["agreement_ar"] == 1.0
    capsys.readouterr()                       # FAST is for our transformer: refused before any work
    assert train(["--suite", "metaworld", "--data", train_demo_files, "--out", str(tmp_path / "x"),
                  "--action-tokenizer", "fast", "--arch", "llama", *TINY_TRAIN]) == 2
    assert "--action-tokenizer fast is for our transformer" in capsys.readouterr().err
    assert train(["--suite", "metaworld", "--data", train_demo_files, "--out", str(tmp_path / "y"),
                  "--fast-scale", "5", *TINY_TRAIN]) == 2
    assert "valid: --action-tokenizer fast with them" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
