"""How well a perception stage (models/perception.py) locates each kind of object: the median 3-D position error on
every 5th frame of held-out demonstrations (the stage's record's val_demos) and, for comparison, of as many training
demonstrations, per object kind and per quarter of the episode, in centimetres.

    python scripts/perception_error.py models/checkpoints/libero_long/perception_pixels [N_DEMOS] [OUT.md]
        [--heldout-of OTHER_STAGE]

N_DEMOS (default 28: all held-out ones) per split; OUT.md gets the table too. With --heldout-of, the held-out
demonstrations are those neither stage trained on (the other stage's held-out ones that this one did not train on
either, a demonstration outside a stage's data files counting as held out), so two stages trained on different
collections are compared on the same demonstrations: run it once for each with the other as OTHER_STAGE.
"""
import argparse
import json
import sys

import h5py
import numpy as np
import torch

sys.path.insert(0, ".")
from models.perception import load_perception, slot_errors_cm  # noqa: E402
from suites.collect import load_demos  # noqa: E402
from suites.libero_long.tasks import KINDS  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("folder")
ap.add_argument("n", nargs="?", type=int, default=28)
ap.add_argument("out", nargs="?")
ap.add_argument("--heldout-of", help="another stage's folder: compare on the demonstrations neither trained on")
a = ap.parse_args()
folder, n = a.folder, a.n
torch.set_num_threads(2)
stage = load_perception(folder)


def demos_of(stage_folder):
    """A stage's demonstrations and the (file, name) keys of those it trained on."""
    rec = json.load(open(f"{stage_folder}/perception.json"))["record"]
    ds, val = load_demos(rec["data"], obs_keys=["proprio", "objects"]), set(rec["val_demos"])
    return ds, {(d["file"], d["name"]) for i, d in enumerate(ds) if i not in val}, rec


demos, trained, rec = demos_of(folder)
val = np.array(rec["val_demos"])
own = np.setdiff1d(np.arange(len(demos)), val)     # the demonstrations this stage trained on
if a.heldout_of:
    other, other_trained, _ = demos_of(a.heldout_of)
    pool = {(d["file"], d["name"]): d for d in demos + other}          # one order whichever stage is evaluated
    either_trained = other_trained | trained
    both_held = [pool[k] for k in sorted(pool) if k not in either_trained]
    if not both_held:
        sys.exit(f"no demonstration is held out of both {folder} and {a.heldout_of}")
    demos = demos + both_held
    val = np.arange(len(demos) - len(both_held), len(demos))
train = np.random.default_rng(0).choice(own, n, replace=False)
table = {}
for split, sel in (("held-out", val[:n]), ("training", train)):
    err, kind, phase = [], [], []
    for i in sel:
        d = demos[i]
        idx = np.arange(0, len(d["actions"]), 5)
        with h5py.File(d["file"]) as f:
            o = f["data"][d["name"]]["obs"]
            frames = [torch.from_numpy(o[k][()][idx]) for k in ("image", "wrist_image")]
        task = torch.full((len(idx),), stage.task_index(d["instruction"]))
        rows = stage.rows(*frames, torch.from_numpy(d["obs"]["proprio"][idx]).float(), task).numpy()
        true = d["obs"]["objects"][idx]
        occ = true[..., 0] > 0
        err.append(slot_errors_cm(rows, true))
        kind.append(true[..., 0][occ].astype(int))
        phase.append(np.broadcast_to((4 * np.arange(len(idx)) // len(idx))[:, None], occ.shape)[occ])
    table[split] = (np.concatenate(err), np.concatenate(kind), np.concatenate(phase))
held = f"{min(n, len(val))} held-out" + (f" (held out of `{a.heldout_of}` too)" if a.heldout_of else "")
lines = [f"Perception stage `{folder}`: median position error, cm (p90 in brackets), every 5th frame of {held} "
         f"and {n} training demonstrations", "", "| | held-out | training |", "|---|---|---|"]


def cell(e):
    return f"{np.median(e):.1f} [{np.percentile(e, 90):.1f}] (n={len(e)})" if len(e) else "-"


lines.append(f"| all objects | {cell(table['held-out'][0])} | {cell(table['training'][0])} |")
for k in sorted(set(table["held-out"][1]) | set(table["training"][1])):
    lines.append(f"| {KINDS[k]} | " + " | ".join(cell(e[kk == k]) for e, kk, _ in table.values()) + " |")
for q in range(4):
    lines.append(f"| quarter {q + 1} of the episode | " + " | ".join(cell(e[p == q]) for e, _, p in table.values()) + " |")
print("\n".join(lines))
if a.out:
    open(a.out, "w").write("\n".join(lines) + "\n")
