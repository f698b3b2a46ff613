"""Teacher training on tiny Meta-World data built here: deterministic for a seed, resumable bit for bit, and
reading demos split over several files (collections run in parallel on disjoint task sets)."""
import json

import numpy as np
import pytest
from safetensors.torch import load_file

import h5py
from conftest import TINY_TRAIN
from training import train
from suites.demos import load_demos

TINY = TINY_TRAIN


@pytest.fixture(scope="module")
def demo_files(train_demo_files):
    return train_demo_files


def weights(path):
    return load_file(str(path / "model.safetensors"))


def test_comma_separated_files_concatenate(demo_files):
    demos = load_demos(demo_files)
    assert [d["task"] for d in demos] == ["reach", "reach", "push", "push"]
    with pytest.raises(FileNotFoundError, match="suites.collect"):
        load_demos(demo_files + ",missing.hdf5")


def test_resume_continues_bit_for_bit(demo_files, tmp_path):
    common = ["--suite", "metaworld", "--data", demo_files, *TINY, "--save-every", "3"]
    train.main([*common, "--out", str(tmp_path / "full"), "--state", str(tmp_path / "full.pt")])
    # the state written at step 3 is what an interrupted run leaves; a second, resumed run finishes it
    train.main([*common, "--out", str(tmp_path / "resumed"), "--state", str(tmp_path / "full.pt"), "--resume"])
    a, b = weights(tmp_path / "full"), weights(tmp_path / "resumed")
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    rec_a = json.loads((tmp_path / "full" / "config.json").read_text())["record"]
    rec_b = json.loads((tmp_path / "resumed" / "config.json").read_text())["record"]
    assert [h["step"] for h in rec_b["history"]] == [3, 6] and "partial" not in rec_b
    assert [h["val_loss"] for h in rec_a["history"]] == [h["val_loss"] for h in rec_b["history"]]


def test_resume_refuses_other_settings_or_missing_state(demo_files, tmp_path, capsys):
    common = ["--suite", "metaworld", "--data", demo_files, *TINY, "--save-every", "3", "--out", str(tmp_path / "m"),
              "--state", str(tmp_path / "s.pt")]
    assert train.main([*common, "--resume"]) == 2
    assert "error: --resume: no training state" in capsys.readouterr().err
    assert train.main(common) == 0
    assert train.main([*common, "--lr", "0.01", "--resume"]) == 2
    assert "other settings" in capsys.readouterr().err


def test_state_vectors_of_different_tasks_are_zero_padded():
    import numpy as np
    from models.prefix import pad_features
    from training.data import build_samples
    from models.tokenizers import InstructionTokenizer
    demos = [{"instruction": "a", "task": "a", "actions": np.zeros((3, 2), np.float32),
              "obs": {"state": np.ones((3, 4)), "proprio": np.ones((3, 2))}},
             {"instruction": "b", "task": "b", "actions": np.zeros((2, 2), np.float32),
              "obs": {"state": np.full((2, 6), 2.0), "proprio": np.ones((2, 2))}}]
    s = build_samples(demos, 2, InstructionTokenizer(max_len=4))
    assert s["state"].shape == (5, 6)
    assert (s["state"][:3, 4:] == 0).all() and (s["state"][:3, :4] == 1).all() and (s["state"][3:] == 2).all()
    with pytest.raises(ValueError, match="7 features, the model takes at most 6"):
        pad_features(np.zeros((1, 7)), 6)


def test_prev_action_is_the_demo_action_one_step_earlier():
    import numpy as np
    from training.data import build_samples
    from models.tokenizers import InstructionTokenizer
    acts = np.arange(8, dtype=np.float32).reshape(4, 2)
    demos = [{"instruction": "a", "task": "a", "actions": acts, "obs": {"proprio": np.ones((4, 3))}}] * 2
    s = build_samples(demos, 2, InstructionTokenizer(max_len=4), ("proprio", "prev_action"))
    assert s["prev_action"].shape == (8, 2)
    for d in range(2):       # each demo starts from zeros: no action leaks across demo boundaries
        assert (s["prev_action"][4 * d] == 0).all() and (s["prev_action"][4 * d + 1:4 * d + 4] == acts[:3]).all()


def test_prev_action_model_uses_it_and_policy_feeds_its_last_action():
    import numpy as np
    import torch
    from bench.execution.policy import TokenPolicy
    from models.synthetic import random_model, random_prefix
    from models.tokenizers import ActionTokenizer, InstructionTokenizer
    model = random_model("tiny", weight_std=0.2, prev_action=True)
    pre = random_prefix(model.cfg, 4)
    a = model.prefill(pre)[0]
    b = model.prefill({**pre, "prev_action": -pre["prev_action"]})[0]
    assert not torch.allclose(a, b)                      # the input reaches the logits
    with pytest.raises(ValueError, match="prev_action has 3 values, model expects 7"):
        model.prefill({**pre, "prev_action": pre["prev_action"][:, :3]})
    with pytest.raises(ValueError, match="proprio_dim > 0"):
        random_model("tiny", prev_action=True, proprio_dim=0)

    seen = []
    real = model.prefill
    model.prefill = lambda prefix, *a, **k: (seen.append(prefix["prev_action"].clone()), real(prefix, *a, **k))[1]
    atok = ActionTokenizer.fit(np.random.default_rng(0).uniform(-1, 1, (200, 7)), binary_dims=(6,))
    policy = TokenPolicy(model, atok, InstructionTokenizer(max_len=model.cfg.instr_len), "ar")
    task = type("T", (), {"name": "t", "instruction": "do it"})()
    obs = {"state": np.zeros(model.cfg.state_dim, np.float32), "proprio": np.zeros(model.cfg.proprio_dim, np.float32)}
    policy.reset(task)
    first = policy.act(obs)
    policy.act(obs)
    policy.reset(task)
    policy.act(obs)
    assert (seen[0] == 0).all() and (seen[2] == 0).all()           # zeros after every reset
    assert np.allclose(seen[1][0].numpy(), first[-1])              # then the last action of the previous chunk


def test_object_tokens_reach_the_logits_and_are_checked():
    import numpy as np
    import torch
    from bench.execution.policy import TokenPolicy
    from decoders import get_decoder
    from models.synthetic import random_model, random_prefix
    from models.tokenizers import ActionTokenizer, InstructionTokenizer
    model = random_model("tiny", weight_std=0.2, state_dim=0, object_slots=6, object_cols=12)
    c = model.cfg
    assert c.perception == slice(c.instr_len, c.instr_len + 6) and c.prefix_len == c.instr_len + 7
    pre = random_prefix(c, 3)
    base = model.prefill(pre)[0]
    moved = pre["objects"].clone()
    moved[:, 2, 1:4] += 0.5                                   # one object's position
    assert not torch.allclose(base, model.prefill({**pre, "objects": moved})[0])
    other = pre["objects"].clone()
    other[:, 2, 0] = (other[:, 2, 0] + 1) % c.object_kinds   # the same numbers, another kind of object
    assert not torch.allclose(base, model.prefill({**pre, "objects": other})[0])
    ar, _, _ = get_decoder("ar").run(model, pre)
    jac, _, _ = get_decoder("jacobi").run(model, pre)
    assert torch.equal(ar.tokens, jac.tokens)                 # the decoders do not care which perception it is
    with pytest.raises(ValueError, match=r"objects is \(5, 13\), model expects \(6, 13\)"):
        model.prefill({**pre, "objects": pre["objects"][:, :5]})
    bad = pre["objects"].clone()
    bad[0, 0, 0] = c.object_kinds
    with pytest.raises(ValueError, match="object kind index outside 0..63"):
        model.prefill({**pre, "objects": bad})
    atok = ActionTokenizer.fit(np.random.default_rng(0).uniform(-1, 1, (200, 7)), binary_dims=(6,))
    policy = TokenPolicy(model, atok, InstructionTokenizer(max_len=c.instr_len), "ar")
    assert policy.keys == ["objects", "proprio"]
    policy.reset(type("T", (), {"name": "t", "instruction": "do it"})())
    obs = {"objects": pre["objects"][0].numpy(), "proprio": np.zeros(c.proprio_dim, np.float32)}
    assert policy.act(obs).shape == (c.chunk, c.action_dim)


def test_warm_start_keeps_tokenizer_and_weights_and_refuses_other_configs(demo_files, tmp_path, capsys):
    common = ["--suite", "metaworld", "--data", demo_files, *TINY, "--save-every", "0"]
    train.main([*common, "--out", str(tmp_path / "a")])
    train.main([*common, "--out", str(tmp_path / "b"), "--init", str(tmp_path / "a"), "--lr", "1e-9",
                "--data", demo_files.split(",")[0]])                 # other data: the tokenizer is not refitted
    ca = json.loads((tmp_path / "a" / "config.json").read_text())
    cb = json.loads((tmp_path / "b" / "config.json").read_text())
    assert ca["action_tokenizer"] == cb["action_tokenizer"]
    assert cb["record"]["init_from"]["path"] == str(tmp_path / "a") and cb["record"]["init_from"]["steps"] == 6
    wa, wb = weights(tmp_path / "a"), weights(tmp_path / "b")
    assert all((wa[k] - wb[k]).abs().max() < 1e-3 for k in wa)        # started from a's weights (lr ~ 0)
    train.main([*common, "--out", str(tmp_path / "d"), "--init", str(tmp_path / "b")])
    chain = json.loads((tmp_path / "d" / "config.json").read_text())["record"]["init_from"]
    assert chain["path"] == str(tmp_path / "b") and chain["init_from"]["path"] == str(tmp_path / "a")
    assert train.main([*common, "--out", str(tmp_path / "c"), "--init", str(tmp_path / "a"), "--d-model", "16"]) == 2
    assert "d_model 32 there vs 16 here" in capsys.readouterr().err and not (tmp_path / "c").exists()


def test_prev_action_config_trains_and_dropout_is_range_checked(demo_files, tmp_path, capsys):
    common = ["--suite", "metaworld", "--data", demo_files, *TINY, "--save-every", "0", "--obs",
              "state,proprio,prev_action"]
    train.main([*common, "--out", str(tmp_path / "m"), "--prev-action-dropout", "0.5"])
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    assert cfg["model"]["prev_action"] and cfg["record"]["hyper"]["prev_action_dropout"] == 0.5
    assert train.main([*common, "--out", str(tmp_path / "n"), "--prev-action-dropout", "1"]) == 2
    assert "--prev-action-dropout 1 is out of range — valid: a number >= 0 and < 1" in capsys.readouterr().err


def test_keep_holds_the_policy_near_its_init_and_needs_one(demo_files, tmp_path, capsys):
    import torch
    common = ["--suite", "metaworld", "--data", demo_files, *TINY, "--save-every", "0"]
    train.main([*common, "--out", str(tmp_path / "a")])
    assert train.main([*common, "--out", str(tmp_path / "k0"), "--keep", "1"]) == 2
    assert "--keep keeps the policy near the --init checkpoint" in capsys.readouterr().err
    assert train.main([*common, "--out", str(tmp_path / "k0"), "--init", str(tmp_path / "a"), "--keep", "0"]) == 2
    train.main([*common, "--out", str(tmp_path / "k"), "--init", str(tmp_path / "a"), "--keep", "2"])
    rec = json.loads((tmp_path / "k" / "config.json").read_text())["record"]
    assert rec["hyper"]["keep"] == 2 and "2 x KL(--init || policy)" in rec["objective"]
    assert all(h["keep_kl"] >= 0 for h in rec["history"])
    # the divergence itself: zero against the policy's own logits, positive once they move
    from models.checkpoint import load_checkpoint
    from models.synthetic import random_prefix
    ref = load_checkpoint(tmp_path / "a", suite="metaworld")[0].eval()
    pre = random_prefix(ref.cfg, 3)
    tok = torch.randint(0, ref.cfg.vocab_size, (3, ref.tokens_per_chunk))
    with torch.no_grad():
        own = ref.forward_train(pre, tok)
    assert train.keep_divergence(ref, pre, tok, own).abs() < 1e-5
    assert train.keep_divergence(ref, pre, tok, own + torch.randn_like(own)) > 1e-3


# What the code before issue 44 split training.train.main into steps gave for these runs on synthetic_demos (its
# history's losses and the sum of |weights|): the split must train bit for bit as it did. A change in the order the
# run draws from its random streams (initialisation, batches, prev_action dropout, frame shifts, the probe) moves
# every number; another torch or numpy build moves them by float rounding only, well inside the tolerance.
REFERENCE = {
    "prev_action": {"abs_sum": 1346.305555845787, "history": [
        {"step": 3, "train_loss": 5.519009590148926, "val_loss": 5.587606302897135, "val_token_acc": 0.0},
        {"step": 6, "train_loss": 5.464144229888916, "val_loss": 5.585269165039063, "val_token_acc": 0.0},
    ]},
    "camera": {"abs_sum": 1549.864050902147, "history": [
        {"step": 3, "train_loss": 5.562985420227051, "aux_objects_loss": 0.9731924533843994,
         "val_loss": 5.550380706787109, "val_token_acc": 0.008928571428571428},
        {"step": 6, "train_loss": 5.48433256149292, "aux_objects_loss": 1.3164286613464355,
         "val_loss": 5.548717498779297, "val_token_acc": 0.011160714285714286},
    ]},
    "keep": {"abs_sum": 1369.1619764360744, "history": [
        {"step": 3, "train_loss": 5.392687797546387, "keep_kl": 0.0020588163752108812,
         "val_loss": 5.5768381754557295, "val_token_acc": 0.004166666666666667},
        {"step": 6, "train_loss": 5.426060199737549, "keep_kl": 0.006564442999660969, "val_loss": 5.571836344401041,
         "val_token_acc": 0.008333333333333333},
    ]},
}
PINNED_RUNS = {
    "prev_action": ["--obs", "state,proprio,prev_action", "--prev-action-dropout", "0.5", "--save-every", "3"],
    "camera": ["--obs", "image,proprio", "--aug-shift", "2", "--aux-objects", "0.5", "--image-encoder", "conv",
               "--val-share", "0.34", "--seed", "1"],
    "keep": ["--obs", "state,proprio,prev_action", "--init", "{prev_action}", "--keep", "1", "--lr", "3e-3"],
}


def synthetic_demos(path, n_demos: int = 6, seed: int = 0):
    """Demonstrations drawn from numpy's seeded generator alone (its streams are stable across numpy releases), in
    the demonstration file's layout: state, proprio, a 16 px camera frame and object rows per step."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        f.attrs["suite"] = "metaworld"
        data = f.create_group("data")
        for i in range(n_demos):
            T = 12 + i
            g = data.create_group(f"demo_{i}")
            obs = g.create_group("obs")
            obs["state"] = rng.normal(size=(T, 6)).astype(np.float32)
            obs["proprio"] = rng.normal(size=(T, 3)).astype(np.float32)
            obs["image"] = rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8)
            objects = rng.normal(size=(T, 2, 5)).astype(np.float32)
            objects[:, :, 0] = (1, 2)                                    # two occupied slots, kinds 1 and 2
            obs["objects"] = objects
            g["actions"] = rng.uniform(-1, 1, (T, 4)).astype(np.float32)
            g.attrs.update(task=f"t{i % 2}", instruction=f"task {i % 2}", num_samples=T, complete=True)
    return path


@pytest.mark.parametrize("name", list(PINNED_RUNS))
def test_training_gives_the_weights_the_code_before_the_split_gave(tmp_path, name):
    data = synthetic_demos(tmp_path / "demos.hdf5")
    folders = {k: str(tmp_path / k) for k in PINNED_RUNS}
    for run in ("prev_action", name) if name == "keep" else (name,):     # keep continues prev_action's checkpoint
        extra = [x.format(**folders) for x in PINNED_RUNS[run]]
        assert train.main(["--suite", "metaworld", "--data", str(data), *TINY, *extra, "--out", folders[run],
                           "--state", str(tmp_path / f"{run}.pt")]) == 0
    rec = json.loads((tmp_path / name / "config.json").read_text())["record"]
    got = [{k: v for k, v in h.items() if k != "wall_s"} for h in rec["history"]]
    want = REFERENCE[name]["history"]
    assert [h.keys() for h in got] == [h.keys() for h in want]
    assert all(np.allclose(list(g.values()), list(w.values()), rtol=1e-5, atol=1e-7) for g, w in zip(got, want)), got
    abs_sum = float(sum(v.double().abs().sum() for v in weights(tmp_path / name).values()))
    assert abs_sum == pytest.approx(REFERENCE[name]["abs_sum"], rel=1e-6)
