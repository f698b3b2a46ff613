"""Teacher training on tiny Meta-World data built here: deterministic for a seed, resumable bit for bit, and
reading demos split over several files (collections run in parallel on disjoint task sets)."""
import json

import pytest
from safetensors.torch import load_file

from models import train
from suites.collect import collect, load_demos

TINY = ["--d-model", "32", "--layers", "1", "--heads", "2", "--batch", "8", "--steps", "6", "--eval-every", "3",
        "--threads", "1"]


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    collect("metaworld", ["reach"], 2, d / "a.hdf5", progress=False)
    collect("metaworld", ["push"], 2, d / "b.hdf5", progress=False)
    return f"{d / 'a.hdf5'},{d / 'b.hdf5'}"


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


def test_resume_refuses_other_settings_or_missing_state(demo_files, tmp_path):
    common = ["--suite", "metaworld", "--data", demo_files, *TINY, "--save-every", "3", "--out", str(tmp_path / "m"),
              "--state", str(tmp_path / "s.pt")]
    with pytest.raises(SystemExit, match="no training state"):
        train.main([*common, "--resume"])
    train.main(common)
    with pytest.raises(SystemExit, match="other settings"):
        train.main([*common, "--lr", "0.01", "--resume"])


def test_state_vectors_of_different_tasks_are_zero_padded():
    import numpy as np
    from models.data import build_samples, pad_features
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
