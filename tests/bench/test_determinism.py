"""The same command gives the same run: every decoder usable on Meta-World, and the random policy, run again, at
--workers 2 and at --batch-envs 4 give the same episode outcomes and, call for call, the same token ids and
iterations (an episode's seed and each call's initial-guess seed depend on the episode, not on the worker, the
order or the batch). One tiny run of all the methods together per setting."""
import numpy as np
import pandas as pd
import pytest
import torch
from conftest import tiny_model

from bench import run as bench_run
from decoders import REGISTRY
from models.checkpoint import save_checkpoint
from models.tokenizers import ActionTokenizer, InstructionTokenizer

# each registered decoder as it runs on the tiny 2-layer model (FastV's default layer k=2 needs 3 layers)
ON_METAWORLD = {"ar": "ar", "early_exit": "early_exit", "fastv": "fastv(k=1)", "jacobi": "jacobi",
                "jacobi_commit": "jacobi_commit", "one_forward": "one_forward", "relaxed": "relaxed",
                "speculative": "speculative(draft={draft})"}    # a second tiny model of other weights drafts
# the discrete-diffusion decoders, on the tiny checkpoint made a chunk-attention model
ON_METAWORLD_CHUNK = {"mask_predict": "mask_predict(steps=3)", "parallel": "parallel",
                      "block_diffusion": "block_diffusion(block=2)"}
NEEDS_CAMERA = {"token_reuse"}          # reuses camera tokens, which no Meta-World model has
EPISODE = ["method", "task", "episode"]


@pytest.fixture(scope="module")
def tiny_draft(tmp_path_factory):
    """The tiny checkpoint's shape and tokenizers with other weights: a draft that is sometimes wrong."""
    torch.manual_seed(1)
    model = tiny_model()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return save_checkpoint(tmp_path_factory.mktemp("draft") / "tiny_draft", model,
                           ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0)), InstructionTokenizer(max_len=12))


def run(tiny_ckpt, tiny_draft, out, *more, chunk_ckpt=None) -> int:
    methods = [f"{spec.format(draft=tiny_draft)}@{tiny_ckpt}" for spec in ON_METAWORLD.values()] + ["random"]
    methods += [f"{spec}@{chunk_ckpt}" for spec in ON_METAWORLD_CHUNK.values()] if chunk_ckpt else []
    return bench_run.main(["--suite", "metaworld", "--no-plots", "--tasks", "reach", "--episodes", "4",
                           "--out", str(out), "--methods", *methods, *more])


def outcomes(folder) -> list:
    eps = pd.read_parquet(folder / "episodes.parquet")
    assert not eps.duplicated(EPISODE).any() and eps["error"].isna().all()
    return eps[[*EPISODE, "seed", "steps", "success", "subgoals", "decode_rows"]].sort_values(EPISODE).values.tolist()


def calls(folder) -> list:
    decs = pd.read_parquet(folder / "decodes.parquet").sort_values([*EPISODE, "step"])
    return [(m, t, e, s, None if pd.isna(i) else int(i), None if ids is None else tuple(ids))
            for m, t, e, s, i, ids in decs[[*EPISODE, "step", "iterations", "token_ids"]].itertuples(index=False)]


@pytest.fixture(scope="module")
def first(tiny_ckpt, tiny_draft, tiny_chunk_ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("determinism") / "first"
    assert run(tiny_ckpt, tiny_draft, out, "--workers", "1", chunk_ckpt=tiny_chunk_ckpt) == 0
    return out


def test_every_registered_decoder_is_covered_or_refused_on_metaworld(tiny_ckpt, tmp_path, capsys):
    assert set(REGISTRY) == set(ON_METAWORLD) | set(ON_METAWORLD_CHUNK) | NEEDS_CAMERA
    for name in NEEDS_CAMERA:
        assert bench_run.main(["--suite", "metaworld", "--decoder", name, "--model", str(tiny_ckpt), "--tasks",
                               "reach", "--episodes", "1", "--out", str(tmp_path / name)]) == 2
        assert "on a model with camera tokens" in capsys.readouterr().err and not (tmp_path / name).exists()


def test_the_first_run_has_every_method_with_token_ids(first):
    decs = pd.read_parquet(first / "decodes.parquet")
    assert decs["method"].nunique() == len(ON_METAWORLD) + len(ON_METAWORLD_CHUNK) + 1
    tokens = decs[decs["method"] != "random"]
    assert tokens["token_ids"].map(len).eq(tokens["tokens"]).all()        # each call's ids, all of them
    assert decs.loc[decs["method"] == "random", "token_ids"].isna().all()


@pytest.mark.parametrize("setting", [["--workers", "1"], ["--workers", "2"], ["--workers", "1", "--batch-envs", "4"]],
                         ids=["again", "workers2", "batch4"])
def test_the_same_command_gives_the_same_run(tiny_ckpt, tiny_draft, tiny_chunk_ckpt, first, tmp_path, setting):
    out = tmp_path / "run"
    assert run(tiny_ckpt, tiny_draft, out, *setting, chunk_ckpt=tiny_chunk_ckpt) == 0
    assert outcomes(out) == outcomes(first)
    assert calls(out) == calls(first)
