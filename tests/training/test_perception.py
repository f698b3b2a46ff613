"""Training the perception stage (training/perception.py) on a small demonstration file written here: the stage it
saves reads the files' tasks and objects, --slot-maps takes the files' aimed camera, --init grows a stage, a killed
run resumes, bad input is refused in one line before the frames load, `compose` writes a pixel policy, and
distilling such a policy leaves its stage as it was."""
import json
import re

import h5py
import numpy as np
import pytest
import torch

from models.checkpoint import load_checkpoint, save_checkpoint
from models.compose import with_perception
from models.perception import ObjectPerception, load_perception
from models.synthetic import random_model
from models.tokenizers import ActionTokenizer, InstructionTokenizer
from suites.libero_long.camera import AGENTVIEW
import training.perception as tp
from training.distill import collect_trajectories, load_trajectories, train_student

INSTRUCTIONS = ["put the cube in", "open the drawer"]
KINDS = [[3, 5, 0], [2, 0, 0]]
SMALL = ["--steps", "4", "--batch", "4", "--threads", "1", "--keypoints", "4", "--width", "8", "--hidden", "16",
         "--eval-every", "2", "--save-every", "0", "--val-share", "0.25"]


def frames_file(path, camera=AGENTVIEW, wrist=True, demos=4, steps=12, size=32, seed=0):
    """Demonstrations as suites.collect --wrist writes them: frames, proprio, object rows, the render record."""
    g = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["image_size"] = size
        data.attrs["render"] = json.dumps({"agentview": camera, "image_size": size})
        for i in range(demos):
            d = data.create_group(f"demo_{i}")
            d.attrs["task"], d.attrs["instruction"] = f"task{i % 2}", INSTRUCTIONS[i % 2]
            d.create_dataset("actions", data=g.uniform(-1, 1, (steps, 7)).astype(np.float32))
            obs = d.create_group("obs")
            for k in ("image", "wrist_image")[:1 + wrist]:
                obs.create_dataset(k, data=g.integers(0, 255, (steps, size, size, 3), dtype=np.uint8))
            obs.create_dataset("proprio", data=g.normal(size=(steps, 9)).astype(np.float32))
            rows = np.zeros((steps, 3, 13), np.float32)
            rows[..., 0] = KINDS[i % 2]
            rows[..., 1:3] = g.uniform(-0.3, 0.3, (steps, 3, 2))
            rows[..., 3] = 0.83 + g.uniform(0, 0.05, (steps, 3))
            rows[..., 4:8] = g.normal(size=(steps, 3, 4))
            rows[..., 11] = g.uniform(0, 1, (steps, 3))
            rows[:, 0, 12] = i % 2                            # the second task's first object has a joint
            obs.create_dataset("objects", data=rows * (rows[..., :1] > 0))
    return str(path)


@pytest.fixture
def frames(tmp_path):
    return frames_file(tmp_path / "frames.hdf5")


def test_a_trained_stage_reads_the_files_tasks_and_records_how_it_was_made(tmp_path, frames, capsys):
    assert tp.main(["--data", frames, "--out", str(tmp_path / "p"), *SMALL]) == 0
    stage = load_perception(tmp_path / "p")
    assert stage.cfg["instructions"] == INSTRUCTIONS and stage.cfg["kinds"] == KINDS
    assert stage.cfg["has_joint"] == [[0, 0, 0], [1, 0, 0]] and "agent_camera" not in stage.cfg
    rec = json.loads((tmp_path / "p" / "perception.json").read_text())["record"]
    assert rec["render"][frames]["render"]["agentview"] == json.loads(json.dumps(AGENTVIEW))
    assert rec["n_demos"] == 4 and len(rec["val_demos"]) == 1 and rec["train_frames"] == 18    # 3 demos x 6 frames
    assert [h["step"] for h in rec["history"]] == [2, 4] and rec["history"][0]["val_pos_median_cm"] > 0
    assert rec["git_rev"] and rec["init"] is None
    data, instructions, n = tp.load_frames(frames, 2)
    rows = stage.rows(*(torch.from_numpy(data[k][:3]) for k in ("image", "wrist_image", "proprio", "task")))
    assert rows[:, :, 0].tolist() == [KINDS[0]] * 3                          # the task's own kinds
    assert "saved" in capsys.readouterr().out


def test_slot_maps_take_the_files_camera_and_grow_from_an_init_stage(tmp_path, frames):
    assert tp.main(["--data", frames, "--out", str(tmp_path / "p"), *SMALL]) == 0
    grown = ["--data", frames, "--out", str(tmp_path / "s"), *SMALL, "--slot-maps", "--slot-head",
             "--init", str(tmp_path / "p"), "--lr-new", "2e-3"]
    assert tp.main(grown) == 0
    stage = load_perception(tmp_path / "s")
    assert stage.cfg["agent_camera"] == json.loads(json.dumps(AGENTVIEW)) and stage.slot_head is not None
    assert json.loads((tmp_path / "s" / "perception.json").read_text())["record"]["init"] == str(tmp_path / "p")


def test_a_killed_run_resumes_from_its_last_state(tmp_path, frames, monkeypatch, capsys):
    """A kill right after the step-2 state is saved: --resume goes on from step 2, keeping that evaluation."""
    save = tp.save_state

    def save_then_die(*args):
        save(*args)
        raise KeyboardInterrupt
    state = tmp_path / "state.pt"
    argv = ["--data", frames, "--out", str(tmp_path / "p"), *SMALL, "--save-every", "2", "--state", str(state)]
    monkeypatch.setattr(tp, "save_state", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        tp.main(argv)
    assert torch.load(state, weights_only=False)["step"] == 2 and not (tmp_path / "p").exists()
    assert not state.with_name(state.name + ".tmp").exists()
    monkeypatch.setattr(tp, "save_state", save)
    assert tp.main([*argv, "--resume"]) == 0
    assert "resumed at step 2" in capsys.readouterr().out
    history = json.loads((tmp_path / "p" / "perception.json").read_text())["record"]["history"]
    assert [h["step"] for h in history] == [2, 4]


@pytest.mark.parametrize("extra, message", [
    (["--slot-head"], "--slot-head corrects the slot keypoints.* — valid: --slot-head with --slot-maps"),
    (["--lr-new", "1e-3"], "--lr-new is the lr of what --init's stage lacks.* — valid: --init STAGE"),
    (["--width", "12"], "--width 12 — valid: a multiple of 8"),
    (["--init", "nowhere"], "--init: nowhere/perception.json missing — valid: a folder `python -m "
                            "training.perception` wrote"),
    (["--data", "missing.hdf5"], "--data: demonstration file missing.hdf5 does not exist — valid:"),
])
def test_bad_input_is_refused_in_one_line_before_the_frames_load(tmp_path, frames, monkeypatch, capsys, extra,
                                                                 message):
    monkeypatch.setattr(tp, "load_frames", lambda *a: pytest.fail("loaded the frames before refusing"))
    assert tp.main(["--data", frames, "--out", str(tmp_path / "p"), *SMALL, *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.match("error: " + message, err), err
    assert not (tmp_path / "p").exists()


def test_files_without_wrist_frames_or_with_two_cameras_or_other_tasks_are_refused(tmp_path, frames, capsys):
    no_wrist = frames_file(tmp_path / "no_wrist.hdf5", wrist=False)
    assert tp.main(["--data", no_wrist, "--out", str(tmp_path / "p"), *SMALL]) == 2
    assert "no observation wrist_image" in capsys.readouterr().err
    other = frames_file(tmp_path / "other_camera.hdf5", camera={**AGENTVIEW, "fovy": 45.0})
    assert tp.main(["--data", f"{frames},{other}", "--out", str(tmp_path / "p"), *SMALL, "--slot-maps"]) == 2
    assert "--slot-maps: the data files' agent cameras are" in capsys.readouterr().err
    assert tp.main(["--data", frames, "--out", str(tmp_path / "p"), *SMALL]) == 0
    with h5py.File(other, "a") as f:                       # the same sizes, other tasks
        for i in range(4):
            f["data"][f"demo_{i}"].attrs["instruction"] = "stack the cubes"
    assert tp.main(["--data", other, "--out", str(tmp_path / "q"), *SMALL, "--init", str(tmp_path / "p")]) == 2
    assert "instructions differ" in capsys.readouterr().err


def test_slot_errors_count_occupied_slots_in_centimetres():
    true = np.zeros((1, 3, 13))
    true[0, :2, 0] = 1
    rows = true.copy()
    rows[0, 0, 1:4] += [0.03, 0.04, 0]                      # 5 cm off
    rows[0, 2, 1:4] = 9                                     # an empty slot: not counted
    assert np.allclose(tp.slot_errors_cm(rows, true), [5.0, 0.0])


def _object_teacher(tmp_path):
    atok, itok = ActionTokenizer(np.full(7, -1.0), np.full(7, 1.0)), InstructionTokenizer(max_len=16)
    teacher = random_model("tiny", weight_std=0.3, state_dim=0, object_slots=3, object_cols=12, proprio_dim=9)
    return teacher, atok, itok, save_checkpoint(tmp_path / "teacher", teacher, atok, itok, {"kind": "teacher"})


def test_compose_writes_a_policy_that_reads_pixels_and_refuses_one_without_object_rows(tmp_path, frames, capsys):
    assert tp.main(["--data", frames, "--out", str(tmp_path / "p"), *SMALL]) == 0
    teacher, atok, itok, path = _object_teacher(tmp_path)
    assert tp.main(["compose", "--teacher", str(path), "--perception", str(tmp_path / "p"),
                    "--out", str(tmp_path / "c")]) == 0
    model, _, _, cfg = load_checkpoint(tmp_path / "c")
    assert model.cfg.frames == {"image": 32, "wrist_image": 32} and cfg["record"]["render"][frames]["image_size"] == 32
    plain = save_checkpoint(tmp_path / "plain", random_model("tiny", state_dim=0, proprio_dim=9), atok, itok, {})
    assert tp.main(["compose", "--teacher", str(plain), "--perception", str(tmp_path / "p"),
                    "--out", str(tmp_path / "bad")]) == 2
    assert "reads no object rows" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_distilling_a_composed_teacher_keeps_its_perception_stage(tmp_path):
    """training.distill on a pixel policy (a teacher with the stage inside): the student learns, the stage it reads
    the frames with stays the teacher's, weight for weight (its rows carry no gradient, so nothing trains it)."""
    plain, atok, itok, _ = _object_teacher(tmp_path)
    torch.manual_seed(2)
    cfg = {"image_size": 32, "wrist_size": 32, "slots": 3, "keypoints": 4, "width": 8, "hidden": 32,
           "instructions": INSTRUCTIONS, "kinds": KINDS, "has_joint": [[0, 1, 0], [1, 0, 0]]}
    teacher = with_perception(plain, ObjectPerception(cfg).eval(), itok).eval()
    path = save_checkpoint(tmp_path / "composed", teacher, atok, itok, {"hyper": {"obs_keys": ["proprio", "image"]}})
    n, g = 24, np.random.default_rng(0)
    data = {"instruction": np.stack([itok.encode(INSTRUCTIONS[i % 2]) for i in range(n)]),
            "image": g.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
            "wrist_image": g.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
            "proprio": g.normal(size=(n, 9)).astype(np.float32),
            "actions": g.uniform(-1, 1, (n, teacher.cfg.chunk, 7)).astype(np.float32)}
    gt = torch.as_tensor(atok.encode(data["actions"]).reshape(n, -1))
    traj = load_trajectories(collect_trajectories(teacher, atok, data, gt, np.arange(n), tmp_path / "t.h5", batch=8))
    train_student(path, tmp_path / "student", data, traj, np.arange(n), steps=3, batch=8, lr=1e-2, w=1.0,
                  labels="teacher", consistency=True, delta_q=0.9, seed=0, record_extra={})
    student = load_checkpoint(tmp_path / "student")[0]
    t, s = teacher.state_dict(), student.state_dict()
    assert all(torch.equal(t[k], s[k]) for k in t if k.startswith("perceive"))
    assert not all(torch.equal(t[k], s[k]) for k in t if not k.startswith("perceive"))
