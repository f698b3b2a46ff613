"""Consistency distillation: L_C, mixed labels, a tiny end-to-end run, trajectory-file errors and resume."""
import h5py
import numpy as np
import pytest
import torch

from common.cli import Refused
from models.checkpoint import SHIPPED, checkpoint_path, recorded_path, save_checkpoint
from training.distill import (TrajectoryFileError, collect_trajectories, consistency_loss, fused_states,
                              load_trajectories, mean_jacobi_passes, mixed_labels, train_student, with_student_states)
from models.synthetic import random_model, random_prefix
from models.tokenizers import ActionTokenizer, InstructionTokenizer


def synthetic_data(cfg, n: int, seed: int = 0) -> dict:
    pre = random_prefix(cfg, n, seed)
    rng = np.random.default_rng(seed)
    return {"instruction": pre["instruction"].numpy(), "state": pre["state"].numpy(),
            "proprio": pre["proprio"].numpy(), "actions": rng.uniform(-1, 1, (n, cfg.chunk, cfg.action_dim)),
            "demo": np.arange(n) // 10, "task": np.array(["t"] * n)}


def test_consistency_loss_zero_at_fixed_point_positive_elsewhere():
    m = random_model("tiny", 0.3, seed=0)
    pre = random_prefix(m.cfg, 4)
    y_star = torch.randint(0, 256, (4, m.tokens_per_chunk))
    assert consistency_loss(m, pre, y_star.clone(), y_star).item() == 0.0
    y = y_star.clone()
    y[:, 3] = (y[:, 3] + 1) % 256                  # one wrong token changes the inputs of positions 4..n-1
    assert consistency_loss(m, pre, y, y_star).item() > 0.0
    y2 = y_star.clone()
    y2[:, -1] = (y2[:, -1] + 7) % 256              # the last token is never an input: no change
    assert consistency_loss(m, pre, y2, y_star).item() == 0.0


def test_teacher_target_compares_with_the_frozen_teacher():
    m = random_model("tiny", 0.3, seed=0)
    other = random_model("tiny", 0.3, seed=5)
    pre = random_prefix(m.cfg, 4)
    y_star = torch.randint(0, 256, (4, m.tokens_per_chunk))
    assert consistency_loss(m, pre, y_star.clone(), y_star, teacher=m).item() == pytest.approx(0.0, abs=1e-6)
    # a student that differs from its teacher pays at the fixed point too: the target does not follow the student
    assert consistency_loss(m, pre, y_star.clone(), y_star, teacher=other).item() > 0.0


def test_mixed_labels_pick_demo_exactly_beyond_delta_max():
    fp = np.array([[1, 1], [2, 2], [3, 3], [4, 4]])
    gt = np.array([[9, 9], [8, 8], [7, 7], [6, 6]])
    l1 = np.array([0.1, 0.5, 0.50001, 2.0])
    lab = mixed_labels(fp, gt, l1, delta_max=0.5)
    assert lab.tolist() == [[1, 1], [2, 2], [7, 7], [6, 6]]
    assert mixed_labels(fp, gt, l1, 0.5, "teacher").tolist() == fp.tolist()
    assert mixed_labels(fp, gt, l1, 0.5, "gt").tolist() == gt.tolist()
    with pytest.raises(ValueError, match="valid: mixed, teacher, gt"):
        mixed_labels(fp, gt, l1, 0.5, "soft")


@pytest.fixture
def teacher(tmp_path):
    m = random_model("tiny", 0.3, seed=1, action_dim=4, chunk=3)
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    path = save_checkpoint(tmp_path / "teacher", m, tok, InstructionTokenizer(max_len=m.cfg.instr_len),
                           {"hyper": {"obs_keys": ["state", "proprio"]}})
    return path, m, tok


@pytest.mark.parametrize("target", ["student", "teacher"])
def test_tiny_distillation_lowers_jacobi_iterations(teacher, tmp_path, target):
    path, m, tok = teacher
    data = synthetic_data(m.cfg, 96)
    gt = torch.as_tensor(tok.encode(data["actions"]).reshape(96, -1))
    idx = np.arange(96)
    tpath = collect_trajectories(m, tok, data, gt, idx, tmp_path / "traj.h5", batch=32)
    traj = load_trajectories(tpath)
    assert traj["trajectory"].shape == (96, m.tokens_per_chunk + 2, m.tokens_per_chunk)
    before = mean_jacobi_passes(m, data, idx)
    rec = train_student(path, tmp_path / "student", data, traj, idx, steps=150, batch=32, lr=3e-3, w=1.0,
                        labels="teacher", consistency=True, delta_q=0.9, seed=0, record_extra={}, target=target)
    assert rec["consistency_target"] == target
    assert rec["val_jacobi_passes"]["teacher"] == pytest.approx(before)
    assert rec["val_jacobi_passes"]["student"] < 0.8 * before, rec["val_jacobi_passes"]
    with pytest.raises(ValueError, match="valid: student, teacher"):
        train_student(path, tmp_path / "s2", data, traj, idx, steps=1, batch=8, lr=1e-3, w=1.0, labels="teacher",
                      consistency=True, delta_q=0.9, seed=0, record_extra={}, target="self")
    if target != "student":
        return
    # --init: a second stage starts from the first student (its passes, not the teacher's), while the reference
    # passes stay the teacher's; a model of another shape is refused
    kw = dict(data=data, traj=traj, val_idx=idx, steps=1, batch=8, lr=1e-9, w=1.0, labels="teacher",
              consistency=True, delta_q=0.9, seed=0, record_extra={})
    rec2 = train_student(path, tmp_path / "again", init_path=tmp_path / "student", **kw)
    assert rec2["init"] == str(tmp_path / "student") and rec2["init_record"]["steps"] == 150
    assert rec2["val_jacobi_passes"]["teacher"] == pytest.approx(before)
    assert rec2["val_jacobi_passes"]["student"] == pytest.approx(rec["val_jacobi_passes"]["student"], abs=0.05)
    other = random_model("tiny", 0.3, seed=2, action_dim=4, chunk=2)
    save_checkpoint(tmp_path / "other", other, tok, InstructionTokenizer(max_len=other.cfg.instr_len), {})
    with pytest.raises(ValueError, match="differs from .*teacher.s; valid: a student distilled"):
        train_student(path, tmp_path / "x", init_path=tmp_path / "other", **kw)
    save_checkpoint(tmp_path / "foreign", m, tok, InstructionTokenizer(max_len=m.cfg.instr_len),
                    {"kind": "student", "teacher": str(tmp_path / "another_teacher")})
    with pytest.raises(ValueError, match="not from"):
        train_student(path, tmp_path / "x", init_path=tmp_path / "foreign", **kw)


def test_fused_states_redraw_token_0_of_the_first_row_only():
    g = torch.Generator().manual_seed(0)
    states, first = torch.randint(0, 256, (64, 6)), torch.randint(0, 256, (64, 6))
    all_fused = fused_states(states, first, 1.0, 256, g)
    assert torch.equal(all_fused[:, 1:], first[:, 1:])              # the random guess's other tokens kept
    assert (all_fused[:, 0] != first[:, 0]).sum() > 55              # token 0 redrawn (equal by chance ~1/256)
    assert torch.equal(fused_states(states, first, 0.0, 256, g), states)
    half = fused_states(states, first, 0.5, 256, g)
    from_first = (half[:, 1:] == first[:, 1:]).all(1)
    assert torch.equal(half[~from_first], states[~from_first]) and 16 < int(from_first.sum()) < 48


def test_fused_share_trains_the_one_forward_pass(teacher, tmp_path):
    """Token 1 is where one_forward's pass differs from Jacobi's first (it reads a guessed token 0): a student trained
    with every L_C state a whole random guess gets it right after the single pass far more often than the seed's
    recipe does, on the same data, steps and seed (tiny model: 0.16 -> 0.76 of samples)."""
    from decoders.one_forward import decode_one_forward, prefill_one_forward
    from models.checkpoint import load_checkpoint
    from training.distill import _prefix_batch
    path, m, tok = teacher
    data = synthetic_data(m.cfg, 96)
    gt = torch.as_tensor(tok.encode(data["actions"]).reshape(96, -1))
    idx = np.arange(96)
    traj = load_trajectories(collect_trajectories(m, tok, data, gt, idx, tmp_path / "traj.h5", batch=32))
    kw = dict(data=data, traj=traj, val_idx=idx, steps=150, batch=32, lr=3e-3, w=1.0, labels="teacher",
              consistency=True, delta_q=0.9, seed=0, record_extra={})
    agree = {}
    for share in (0.0, 1.0):
        rec = train_student(path, tmp_path / f"s{share}", fused_share=share, **kw)
        assert rec["fused_share"] == share
        student = load_checkpoint(tmp_path / f"s{share}")[0].eval()
        with torch.no_grad():
            pre = _prefix_batch(data, idx)
            out = decode_one_forward(student, prefill_one_forward(student, pre, seed=3), m.tokens_per_chunk)
        agree[share] = float((out.tokens[:, 1] == torch.as_tensor(traj["fixed_point"])[:, 1]).float().mean())
    assert agree[1.0] > agree[0.0] + 0.3, agree


def test_trajectory_file_errors_and_resume(teacher, tmp_path):
    path, m, tok = teacher
    with pytest.raises(TrajectoryFileError, match="missing.*--stage trajectories"):
        load_trajectories(tmp_path / "none.h5")
    data = synthetic_data(m.cfg, 40)
    gt = torch.as_tensor(tok.encode(data["actions"]).reshape(40, -1))
    tpath = tmp_path / "t.h5"
    collect_trajectories(m, tok, data, gt, np.arange(40), tpath, batch=16)
    full = load_trajectories(tpath)
    with h5py.File(tpath, "a") as f:              # simulate a crash after the first shard
        for k in ("sample", "passes", "trajectory", "fixed_point", "gt", "teacher_l1"):
            f[k].resize(16, 0)
        f.attrs["complete"] = False
    with pytest.raises(TrajectoryFileError, match="incomplete.*16 of 40"):
        load_trajectories(tpath)
    collect_trajectories(m, tok, data, gt, np.arange(40), tpath, batch=16)   # resumes
    again = load_trajectories(tpath)
    assert np.array_equal(again["sample"], full["sample"]) and np.array_equal(again["passes"], full["passes"])
    with pytest.raises(TrajectoryFileError, match="other samples"):
        collect_trajectories(m, tok, data, gt, np.arange(30), tpath, batch=16)
    tpath.write_bytes(b"not an hdf5 file")
    with pytest.raises(TrajectoryFileError, match="corrupt"):
        load_trajectories(tpath)


def test_student_states_join_consistency_with_the_teachers_fixed_point(teacher, tmp_path):
    path, m, tok = teacher
    data = synthetic_data(m.cfg, 24)
    gt = torch.as_tensor(tok.encode(data["actions"]).reshape(24, -1))
    other = random_model("tiny", 0.3, seed=3, action_dim=4, chunk=3)      # stands in for a student
    traj = load_trajectories(collect_trajectories(m, tok, data, gt, np.arange(24), tmp_path / "t.h5", batch=8))
    states = load_trajectories(collect_trajectories(other, tok, data, gt, np.arange(24), tmp_path / "s.h5",
                                                    batch=8, seed=5))
    assert not np.array_equal(states["fixed_point"], traj["fixed_point"])
    both = with_student_states(traj, states)
    assert len(both["sample"]) == 48
    assert np.array_equal(both["trajectory"][24:], states["trajectory"])    # the student's rows ...
    assert np.array_equal(both["passes"][24:], states["passes"])
    for k in ("sample", "fixed_point", "gt", "teacher_l1"):                  # ... with the teacher's targets
        assert np.array_equal(both[k][24:], traj[k]) and np.array_equal(both[k][:24], traj[k])
    rec = train_student(path, tmp_path / "st", data, both, np.arange(24), steps=2, batch=8, lr=1e-3, w=1.0,
                        labels="mixed", consistency=True, delta_q=0.9, seed=0, record_extra={})
    assert rec["val_jacobi_passes"]["student"] > 0
    fewer = load_trajectories(collect_trajectories(other, tok, data, gt, np.arange(20), tmp_path / "f.h5", batch=8))
    with pytest.raises(TrajectoryFileError, match="other samples"):
        with_student_states(traj, fewer)


def test_student_training_resumes_bit_for_bit(teacher, tmp_path):
    from safetensors.torch import load_file
    path, m, tok = teacher
    data = synthetic_data(m.cfg, 32)
    gt = torch.as_tensor(tok.encode(data["actions"]).reshape(32, -1))
    traj = load_trajectories(collect_trajectories(m, tok, data, gt, np.arange(32), tmp_path / "t.h5", batch=16))
    kw = dict(data=data, traj=traj, val_idx=np.arange(32), steps=8, batch=8, lr=3e-3, w=1.0, labels="mixed",
              consistency=True, delta_q=0.9, seed=0, record_extra={}, state_path=tmp_path / "s.pt", save_every=4)
    train_student(path, tmp_path / "full", **kw)            # leaves the state of step 4, as an interrupt would
    train_student(path, tmp_path / "resumed", resume=True, **kw)
    a, b = load_file(str(tmp_path / "full/model.safetensors")), load_file(str(tmp_path / "resumed/model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(Refused, match="other settings"):
        train_student(path, tmp_path / "x", resume=True, **{**kw, "w": 10.0})


def test_teacher_is_a_folder_or_a_shipped_name(tmp_path):
    assert checkpoint_path("metaworld", str(tmp_path)) == tmp_path
    assert checkpoint_path("libero_long", "teacher_objects") == SHIPPED / "libero_long" / "teacher"   # former name
    assert checkpoint_path("libero_long", "student_seed") == SHIPPED / "libero_long" / "student"
    assert checkpoint_path("metaworld", "teacher") == SHIPPED / "metaworld" / "teacher"
    assert checkpoint_path("metaworld", "no_such") == SHIPPED / "metaworld" / "no_such"    # where it was looked for
    # records name a shipped checkpoint the same way on every clone, any other folder as given
    assert recorded_path(checkpoint_path("libero_long", "teacher_objects")) == "models/checkpoints/libero_long/teacher"
    assert recorded_path(tmp_path) == str(tmp_path)


def test_interpolated_student_lies_between_its_endpoints(teacher, tmp_path):
    from models.checkpoint import load_checkpoint
    from training.interpolate import interpolate
    path, m, tok = teacher
    itok = InstructionTokenizer(max_len=m.cfg.instr_len)
    rec = {"kind": "student", "teacher": str(path)}
    a, b = (random_model("tiny", 0.3, seed=s, action_dim=4, chunk=3) for s in (4, 5))
    for name, model in (("a", a), ("b", b)):
        save_checkpoint(tmp_path / name, model, tok, itok, rec)
    for alpha in (0.0, 0.25, 1.0):
        interpolate(tmp_path / "a", tmp_path / "b", alpha, tmp_path / f"mix{alpha}")
        mix = load_checkpoint(tmp_path / f"mix{alpha}")[0].state_dict()
        for k, v in a.state_dict().items():
            want = (1 - alpha) * v.float() + alpha * b.state_dict()[k].float()
            assert torch.allclose(mix[k].float(), want, atol=1e-6), k
    assert load_checkpoint(tmp_path / "mix0.25")[3]["record"]["alpha"] == 0.25
    with pytest.raises(ValueError, match=r"valid values lie in \[0, 1\]"):
        interpolate(tmp_path / "a", tmp_path / "b", 1.5, tmp_path / "x")
    with pytest.raises(ValueError, match="students of one teacher"):     # the teacher itself has no teacher
        interpolate(tmp_path / "a", path, 0.5, tmp_path / "x")
    other = random_model("tiny", 0.3, seed=2, action_dim=4, chunk=2)
    save_checkpoint(tmp_path / "other", other, tok, InstructionTokenizer(max_len=other.cfg.instr_len), rec)
    with pytest.raises(ValueError, match="differs from .*a.s; valid: a student of --a.s teacher"):
        interpolate(tmp_path / "a", tmp_path / "other", 0.5, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_a_student_recorded_under_its_teachers_former_name_is_its_student():
    from pathlib import Path
    from training.distill import require_student_of
    record = {"record": {"teacher": "models/checkpoints/libero_long/teacher_objects"}}    # the teacher's old name
    require_student_of(Path("s"), record, Path("models/checkpoints/libero_long/teacher"))
    with pytest.raises(ValueError, match="not from .*teacher_camera; valid: a student of the teacher"):
        require_student_of(Path("s"), record, Path("models/checkpoints/libero_long/teacher_camera"))
