"""How well a camera policy's image tokens locate the objects: the object-pose probe trained beside it
(training/aux_objects.py, kept in the training state, not the checkpoint) on held-out demonstrations, in centimetres.

    python -m experiments.probes.object_probe_error models/checkpoints/libero_long/teacher_pixels runs/train/libero_long_teacher_pixels.pt [DEMOS]

Reads every 5th frame of the first DEMOS (default 12) held-out demonstrations of the checkpoint's record; prints the
median and 90th percentile of the error of each object's position and of its position relative to the hand.
"""
import json
import sys

import h5py
import numpy as np
import torch

from training.aux_objects import ObjectProbe
from models.checkpoint import load_checkpoint
from models.prefix import to_prefix
from suites.demos import load_demos

ck, state = sys.argv[1], sys.argv[2]
n_demos = int(sys.argv[3]) if len(sys.argv) > 3 else 12
torch.set_num_threads(2)
rec = json.load(open(f"{ck}/config.json"))["record"]
demos = load_demos(rec["data"], obs_keys=["proprio", "objects"])
model, atok, itok, _ = load_checkpoint(ck)
weights = {k[len("probe."):]: v for k, v in torch.load(state, weights_only=False)["model"].items()
           if k.startswith("probe.")}
probe = ObjectProbe(model.cfg.d_model, weights["queries"].shape[0], weights["out.weight"].shape[0])
probe.load_state_dict(weights)
probe.eval()
pos, rel = [], []
for i in rec["val_demos"][:n_demos]:
    d = demos[i]
    idx = np.arange(0, len(d["actions"]), 5)
    with h5py.File(d["file"]) as f:
        o = f["data"][d["name"]]["obs"]
        frames = {"image": o["image"][()][idx],
                  **({"wrist_image": o["wrist_image"][()][idx]} if model.cfg.wrist_size else {})}
    objs = d["obs"]["objects"][idx]
    pre = to_prefix({"instruction": np.repeat(itok.encode(d["instruction"])[None], len(idx), 0),
                     "proprio": d["obs"]["proprio"][idx], **frames})
    with torch.no_grad():                      # the training pass's last-layer perception states (forward_train)
        x = model.embed_prefix(pre)
        for blk in model.blocks:
            x, _ = blk(x, None, 0, 0)
        pred = (probe(x[:, model.cfg.perception]) * probe.std + probe.mean).numpy()
    occ = objs[..., 0] > 0                     # columns: kind, pos(3), quat(4), pos - hand(3), joint, has_joint
    pos.append(np.linalg.norm((pred[..., 0:3] - objs[..., 1:4])[occ], axis=-1))
    rel.append(np.linalg.norm((pred[..., 7:10] - objs[..., 8:11])[occ], axis=-1))
pos, rel = 100 * np.concatenate(pos), 100 * np.concatenate(rel)
print(f"{len(pos)} object rows of {n_demos} held-out demonstrations: position error median {np.median(pos):.1f} cm, "
      f"p90 {np.percentile(pos, 90):.1f}; object - hand error median {np.median(rel):.1f} cm, p90 {np.percentile(rel, 90):.1f}")
