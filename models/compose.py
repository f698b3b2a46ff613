"""An object-token policy with a perception stage inside it (ModelConfig.perceive): its object rows come from the
camera frames, so the checkpoint runs on pixels, proprioception and the instruction alone, with every decoder.

Composition builds a TokenModel around a stage, so it lives above both: models/transformer.py holds the stage as a
module and models/perception.py knows nothing of token models. `python -m training.perception compose` is its
command; `training.train --perceive` trains a policy around a frozen stage.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from models.checkpoint import load_checkpoint, save_checkpoint
from models.perception import ObjectPerception, load_perception
from models.transformer import ModelConfig, TokenModel


def with_perception(model: TokenModel, stage: ObjectPerception, instr_tok) -> TokenModel:
    """An object-token TokenModel -> the same weights with `stage` inside it (ModelConfig.perceive), frozen: its
    object rows come from the frames. The stage's tasks are matched by this model's instruction tokens."""
    if not model.cfg.object_slots:
        raise ValueError("the model reads no object rows (object_slots 0); valid: an object-token model "
                         "(models/checkpoints/libero_long/teacher, or --obs objects,proprio)")
    composed = TokenModel(ModelConfig(**{**model.cfg.to_dict(), "perceive": stage.cfg}))
    missing, unexpected = composed.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(not k.startswith("perceive") for k in missing):
        raise ValueError(f"not an object-token model of this config: missing {missing}, unexpected {unexpected}; "
                         "valid: a checkpoint training.train wrote with --obs objects,proprio")
    composed.perceive.load_state_dict(stage.state_dict())
    composed.perceive.requires_grad_(False)
    with torch.no_grad():
        composed.perceive_instr.copy_(torch.stack([torch.as_tensor(instr_tok.encode(i))
                                                   for i in stage.cfg["instructions"]]))
    return composed.to(next(model.parameters()).dtype)


def compose(teacher, perception) -> tuple[TokenModel, object, object, dict]:
    """The policy at `teacher` with the stage at `perception` inside it, and the record its checkpoint keeps: both
    parts' provenance and how the stage's frames were rendered (the stage's own record of it, which training wrote
    from the same files; None for a stage older than that record). Reads only; `python -m training.perception
    compose` saves it. -> (model, action tokenizer, instruction tokenizer, record): save_checkpoint's arguments"""
    model, atok, itok, cfg = load_checkpoint(teacher)
    stage = load_perception(perception)
    model = with_perception(model, stage, itok)
    rec = json.loads((Path(perception) / "perception.json").read_text())["record"]
    record = {"kind": "composed", "objective": "none: the policy's weights and the perception stage's, unchanged",
              "policy": {"path": str(teacher), **{k: cfg["record"].get(k) for k in ("kind", "data", "git_rev",
                                                                                    "n_demos")}},
              "perception": {"path": str(perception), **{k: rec.get(k) for k in ("data", "git_rev", "steps",
                                                                                 "train_wall_s", "history")}},
              "data": rec["data"], "render": rec.get("render")}
    return model.eval(), atok, itok, record

