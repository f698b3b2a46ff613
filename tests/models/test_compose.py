"""Composition (models/compose.py): an object-token policy with a perception stage inside it reads the rows the stage
perceives, stays exact under Jacobi, asks the runner for frames, and keeps both parts' provenance."""
import numpy as np
import pytest
import torch

from bench.execution.policy import TokenPolicy
from decoders import get_decoder
from models.checkpoint import load_checkpoint, save_checkpoint
from models.compose import compose, with_perception
from models.perception import ObjectPerception, save_perception
from models.synthetic import random_model
from models.tokenizers import ActionTokenizer, InstructionTokenizer

INSTRUCTIONS = ["put the cube in", "open the drawer"]


def stage_cfg(size=32, slots=3):
    return {"image_size": size, "wrist_size": size, "slots": slots, "keypoints": 4, "width": 8, "hidden": 32,
            "instructions": INSTRUCTIONS, "kinds": [[3, 5, 0], [2, 0, 0]], "has_joint": [[0, 1, 0], [1, 0, 0]]}


def object_teacher():
    return random_model("tiny", weight_std=0.3, state_dim=0, object_slots=3, object_cols=12, proprio_dim=9)


def test_composed_teacher_reads_the_rows_the_stage_perceives(tmp_path):
    """compose(): its logits are the teacher's on the perceived rows, Jacobi stays exact on it, the record carries the
    stage's render settings, and a policy of it asks the runner for frames, not object rows."""
    teacher = object_teacher()
    atok, itok = ActionTokenizer(np.full(7, -1.0), np.full(7, 1.0)), InstructionTokenizer(max_len=16)
    save_checkpoint(tmp_path / "teacher", teacher, atok, itok, {"data": "x.hdf5", "kind": "teacher"})
    torch.manual_seed(2)
    stage = ObjectPerception(stage_cfg()).eval()
    render = {"frames.hdf5": {"image_size": 32, "wrist": True}}
    save_perception(tmp_path / "perc", stage, {"data": "frames.hdf5", "render": render, "steps": 7})
    model, atok2, itok2, record = compose(tmp_path / "teacher", tmp_path / "perc")
    assert record["kind"] == "composed" and record["render"] == render and record["data"] == "frames.hdf5"
    assert record["policy"]["kind"] == "teacher" and record["perception"]["steps"] == 7
    save_checkpoint(tmp_path / "composed", model, atok2, itok2, record)
    model, _, itok2, cfg = load_checkpoint(tmp_path / "composed")
    assert model.cfg.frames == {"image": 32, "wrist_image": 32} and cfg["record"]["kind"] == "composed"
    img = torch.randint(0, 255, (2, 32, 32, 3), dtype=torch.uint8)
    instr = torch.as_tensor(np.stack([itok2.encode("open the drawer"), itok2.encode("put the cube in")]))
    pre = {"instruction": instr, "image": img, "wrist_image": img.flip(1), "proprio": torch.randn(2, 9)}
    rows = stage.rows(pre["image"], pre["wrist_image"], pre["proprio"], torch.tensor([1, 0]))
    with torch.no_grad():
        want, _ = teacher.prefill({"instruction": instr, "objects": rows, "proprio": pre["proprio"]})
        got, _ = model.prefill(pre)
    assert torch.allclose(got, want, atol=1e-5)
    (a, _, _), (b, _, _) = get_decoder("ar").run(model, pre), get_decoder("jacobi").run(model, pre)
    assert torch.equal(a.tokens, b.tokens)
    with pytest.raises(ValueError, match="not one of the perception stage's tasks"):
        model.prefill({**pre, "instruction": torch.as_tensor(np.stack([itok2.encode("stack cubes")] * 2))})
    policy = TokenPolicy(model, atok, itok2, "ar")
    assert policy.keys == ["proprio", "image", "wrist_image"] and policy.env_kwargs == {"image_size": 32, "wrist": True}


def test_with_perception_freezes_the_stage_and_refuses_a_policy_without_object_rows():
    itok = InstructionTokenizer(max_len=16)
    stage = ObjectPerception(stage_cfg()).eval()
    model = with_perception(object_teacher(), stage, itok)
    assert not any(p.requires_grad for p in model.perceive.parameters())
    assert all(p.requires_grad for n, p in model.named_parameters() if not n.startswith("perceive"))
    assert torch.equal(model.perceive_instr[1], torch.as_tensor(itok.encode(INSTRUCTIONS[1])))
    with pytest.raises(ValueError, match="reads no object rows .* valid: an object-token model"):
        with_perception(random_model("tiny", state_dim=0, proprio_dim=9), stage, itok)
