"""How well a perception stage (models/perception.py) locates each kind of object: the median 3-D position error on
every 5th frame of held-out demonstrations (the stage's record's val_demos) and, for comparison, of as many training
demonstrations, per object kind and per quarter of the episode, in centimetres.

    python -m experiments.probes.perception_error models/checkpoints/libero_long/perception_pixels_v5 [N_DEMOS] [OUT.md]
        [--heldout-of OTHER_STAGE] [--demos FILES] [--every N] [--median W]

N_DEMOS (default 28: all held-out ones) per split; OUT.md gets the table too. With --heldout-of, the held-out
demonstrations are those neither stage trained on (the other stage's held-out ones that this one did not train on
either, a demonstration outside a stage's data files counting as held out), so two stages trained on different
collections are compared on the same demonstrations: run it once for each with the other as OTHER_STAGE. With
--demos, the held-out demonstrations are those files' (`STAGE=heldout experiments/pixels.sh`; refused if the stage
trained on any of them). Rows split the objects the task's goal names from its distractors, and a goal object's
frames before it is first moved (within 2 cm of where it started) from those after. --median W reads every position
as the median of the last W frames read (a causal filter: with --every 4, the last W calls of a 4-step-chunk
policy), to tell an error that averages out over calls from one that stays for the episode.
"""
import argparse
import json
import os
import sys

import h5py
import numpy as np
import torch

from models.perception import load_perception
from suites.demos import load_demos
from suites.libero_long.tasks import KINDS, TASKS
from training.perception import slot_errors_cm

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("folder")
ap.add_argument("n", nargs="?", type=int, default=28)
ap.add_argument("out", nargs="?")
ap.add_argument("--heldout-of", help="another stage's folder: compare on the demonstrations neither trained on")
ap.add_argument("--demos", help="demonstration files no stage trained on: the held-out demonstrations")
ap.add_argument("--every", type=int, default=5, help="every N-th frame of each demonstration (default 5)")
ap.add_argument("--median", type=int, default=1, help="causal median over the last W frames read (default 1: none)")
a = ap.parse_args()
if a.every < 1 or a.median < 1:
    sys.exit(f"--every {a.every}, --median {a.median}: valid: whole numbers >= 1")
folder, n = a.folder, a.n
torch.set_num_threads(2)
stage = load_perception(folder)


def demos_of(stage_folder):
    """A stage's demonstrations and the (file, name) keys of those it trained on."""
    rec = json.load(open(f"{stage_folder}/perception.json"))["record"]
    ds, val = load_demos(rec["data"], obs_keys=["proprio", "objects"]), set(rec["val_demos"])
    return ds, {(d["file"], d["name"]) for i, d in enumerate(ds) if i not in val}, rec


rec = json.load(open(f"{folder}/perception.json"))["record"]
data_files = set(rec["data"].split(","))
absent = sorted(p for p in data_files if not os.path.isfile(p))
if absent and (not a.demos or a.heldout_of):
    sys.exit(f"{folder} trained on {absent}, not on this machine; valid: collect them again (experiments/pixels.sh) or "
             "give --demos without --heldout-of (held-out files only; the training column is then left out)")
if absent:      # --demos alone: the held-out files, no training column
    demos, trained, val, own, n_train = [], set(), np.array([], int), np.array([], int), 0
else:
    demos, trained, _ = demos_of(folder)
    val = np.array(rec["val_demos"])
    own = np.setdiff1d(np.arange(len(demos)), val)     # the demonstrations this stage trained on
    n_train = n
if a.heldout_of:
    other, other_trained, _ = demos_of(a.heldout_of)
    pool = {(d["file"], d["name"]): d for d in demos + other}          # one order whichever stage is evaluated
    either_trained = other_trained | trained
    both_held = [pool[k] for k in sorted(pool) if k not in either_trained]
    if not both_held:
        sys.exit(f"no demonstration is held out of both {folder} and {a.heldout_of}")
    demos = demos + both_held
    val = np.arange(len(demos) - len(both_held), len(demos))
if a.demos:
    extra = load_demos(a.demos, obs_keys=["proprio", "objects"])
    overlap = sorted(data_files & {d["file"] for d in extra})
    if overlap:
        sys.exit(f"--demos {a.demos}: {folder} trained on {overlap}; valid: files outside its record's data")
    demos = demos + extra
    val = np.arange(len(demos) - len(extra), len(demos))
train = np.random.default_rng(0).choice(own, n_train, replace=False)


def causal_median(pos: np.ndarray, w: int) -> np.ndarray:
    """(T, slots, 3) -> each frame's median of itself and the w - 1 frames before it."""
    return np.stack([np.median(pos[max(0, t - w + 1):t + 1], 0) for t in range(len(pos))])


SPEC = {t.instruction: t for t in TASKS}
STILL_M = 0.02      # an object within 2 cm of where it started has not been moved yet


def in_goal(instruction: str, slots: int) -> np.ndarray:
    """Per object slot: True where the task's goal names the item (slot i holds the task's item i), False for a
    distractor or an empty slot."""
    spec = SPEC[instruction]
    return np.array([i < len(spec.items) and spec.items[i].name not in spec.distractors for i in range(slots)])


table = {}
for split, sel in (("held-out", val[:n]), ("training", train)):
    err, kind, phase, still = [], [], [], []
    for i in sel:
        d = demos[i]
        idx = np.arange(0, len(d["actions"]), a.every)
        with h5py.File(d["file"]) as f:
            o = f["data"][d["name"]]["obs"]
            frames = [torch.from_numpy(o[k][()][idx]) for k in ("image", "wrist_image")]
        task = torch.full((len(idx),), stage.task_index(d["instruction"]))
        rows = stage.rows(*frames, torch.from_numpy(d["obs"]["proprio"][idx]).float(), task).numpy()
        if a.median > 1:
            rows[..., 1:4] = causal_median(rows[..., 1:4], a.median)
        true = d["obs"]["objects"][idx]
        occ = true[..., 0] > 0
        err.append(slot_errors_cm(rows, true))
        goal = np.broadcast_to(in_goal(d["instruction"], occ.shape[1]), occ.shape)
        kind.append(np.where(goal, 1, -1)[occ] * true[..., 0][occ].astype(int))     # sign: in the goal or not
        phase.append(np.broadcast_to((4 * np.arange(len(idx)) // len(idx))[:, None], occ.shape)[occ])
        still.append((np.linalg.norm(true[..., 1:4] - true[:1, :, 1:4], axis=-1) < STILL_M)[occ])
    table[split] = tuple(np.concatenate(x) if x else np.array([], int) for x in (err, kind, phase, still))
held = f"{min(n, len(val))} held-out" + (f" (held out of `{a.heldout_of}` too)" if a.heldout_of else "") + \
    (f" (of {a.demos})" if a.demos else "")
filt = f", each position the median of the last {a.median} read" if a.median > 1 else ""
lines = [f"Perception stage `{folder}`: median position error, cm (p90 in brackets), every {a.every}th frame of {held} "
         f"and {n_train} training demonstrations{filt}", "", "| | held-out | training |", "|---|---|---|"]


def cell(e):
    return f"{np.median(e):.1f} [{np.percentile(e, 90):.1f}] (n={len(e)})" if len(e) else "-"


lines.append(f"| all objects | {cell(table['held-out'][0])} | {cell(table['training'][0])} |")
lines.append("| objects the goal names | " + " | ".join(cell(e[kk > 0]) for e, kk, _, _ in table.values()) + " |")
lines.append("| distractors | " + " | ".join(cell(e[kk < 0]) for e, kk, _, _ in table.values()) + " |")
lines.append("| objects the goal names, before they are moved | " +
             " | ".join(cell(e[(kk > 0) & st]) for e, kk, _, st in table.values()) + " |")
lines.append("| objects the goal names, once moved | " +
             " | ".join(cell(e[(kk > 0) & ~st]) for e, kk, _, st in table.values()) + " |")
kinds_seen = sorted(set(np.abs(table["held-out"][1])) | set(np.abs(table["training"][1])))
for k in kinds_seen:
    lines.append(f"| {KINDS[k]} | " + " | ".join(cell(e[np.abs(kk) == k]) for e, kk, _, _ in table.values()) + " |")
for k in kinds_seen:
    lines.append(f"| {KINDS[k]}, where the goal names it | " + " | ".join(cell(e[kk == k]) for e, kk, _, _ in table.values()) + " |")
for k in sorted(set(table["held-out"][1][table["held-out"][1] > 0])):
    lines.append(f"| {KINDS[k]}, where the goal names it, before it is moved | " +
                 " | ".join(cell(e[(kk == k) & st]) for e, kk, _, st in table.values()) + " |")
for q in range(4):
    lines.append(f"| quarter {q + 1} of the episode | " + " | ".join(cell(e[p == q]) for e, _, p, _ in table.values()) + " |")
print("\n".join(lines))
if a.out:
    open(a.out, "w").write("\n".join(lines) + "\n")
