"""Training the perception stage (models/perception.py) on camera demonstrations, and composing it into a policy.

The stage is a regression on the simulator's object rows: every occupied slot's pose (smooth L1 in the stage's
normalised units, the joint only where the object has one) from the agent view and wrist frames, proprioception
and the task. With --slot-maps one agent-view heatmap per (task, slot) is also trained toward where that object
projects in the frame (suites/libero_long/camera.py's project_agent through the files' aimed camera).

    python -m training.perception --data A.hdf5,B.hdf5 --out runs/ckpt/perception --steps 6000
    python -m training.perception compose --teacher models/checkpoints/libero_long/teacher \\
        --perception runs/ckpt/perception --out runs/ckpt/teacher_perceived

experiments/pixels.sh holds the shipped stages' recipes (STAGE=perception, compose).

Training resumes (--resume) from the state it writes every --save-every steps.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from common.cli import Parser, Refused, command, int_at_least, number_in, output_path, refusing
from common.files import atomic_path
from common.provenance import git_revision
from models.checkpoint import save_checkpoint
from models.compose import compose
from models.perception import POSE, ObjectPerception, init_from, load_perception, save_perception
from suites.demos import check_demo_file, load_demos
from suites.libero_long.camera import project_agent
from training.data import object_stats, render_record, split_demos

FRAMES = ("image", "wrist_image")
COLLECT_WRIST = "`python -m suites.collect --image-size 128 --wrist`"


# --- data: frames, object rows and the error measures -------------------------------------------------------------

def load_frames(path, every: int):
    """Every `every`-th frame of each demonstration: agent and wrist frames, proprio, object rows, task and demo
    index per frame, plus the demonstrations' instructions in order of first appearance."""
    demos = load_demos(path, obs_keys=["proprio", "objects"])
    n = sum(len(range(0, len(d["actions"]), every)) for d in demos)
    with h5py.File(demos[0]["file"], "r") as f:
        first = f["data"][demos[0]["name"]]["obs"]
        shapes = {k: first[k].shape[1:] for k in FRAMES if k in first}
    if len(shapes) < 2:
        raise ValueError(f"{demos[0]['file']} holds {sorted(shapes) or 'no'} frames; valid: demonstrations collected "
                         f"with --wrist (agent view and wrist frames, {COLLECT_WRIST})")
    out = {k: np.empty((n, *s), np.uint8) for k, s in shapes.items()}
    proprio, objects, task, demo, instructions, at = [], [], [], [], [], 0
    for i, d in enumerate(demos):
        if d["instruction"] not in instructions:
            instructions.append(d["instruction"])
        with h5py.File(d["file"], "r") as f:
            obs = f["data"][d["name"]]["obs"]
            missing = [k for k in out if k not in obs]
            if missing or "objects" not in d["obs"]:
                raise ValueError(f"demo {d['name']} of {d['file']} has no {missing or ['objects']}; valid: "
                                 "demonstrations collected with --wrist (agent view and wrist frames) and object rows")
            for k in out:
                x = obs[k][()][::every]      # whole then strided: a strided read of gzip chunks is 10x slower
                out[k][at:at + len(x)] = x
        m = len(x)
        proprio.append(d["obs"]["proprio"][::every])
        objects.append(d["obs"]["objects"][::every])
        task += [instructions.index(d["instruction"])] * m
        demo += [i] * m
        at += m
    out.update(proprio=np.concatenate(proprio).astype(np.float32), objects=np.concatenate(objects),
               task=np.array(task), demo=np.array(demo))
    return out, instructions, len(demos)


def slot_errors_cm(rows, true: np.ndarray) -> np.ndarray:
    """Perceived rows against the true ones (N, slots, 13): the 3-D position error of every occupied slot, in cm."""
    occ = true[..., 0] > 0
    return 100 * np.linalg.norm((np.asarray(rows)[..., 1:4] - true[..., 1:4])[occ], axis=-1)


def position_error_cm(model: ObjectPerception, data: dict, idx: np.ndarray, batch: int = 256) -> np.ndarray:
    """Per occupied slot of the frames `idx`: the 3-D error of the predicted position, in centimetres."""
    errs = []
    model.eval()
    for s in range(0, len(idx), batch):
        j = idx[s:s + batch]
        rows = model.rows(*(torch.from_numpy(data[k][j]) for k in ("image", "wrist_image", "proprio", "task")))
        errs.append(slot_errors_cm(rows.numpy(), data["objects"][j]))
    model.train()
    return np.concatenate(errs)


# --- the command: parse -> validate -> load data -> build -> train steps -> record --------------------------------

def parse(argv) -> argparse.Namespace:
    p = Parser(prog="python -m training.perception", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="demonstration files with image, wrist_image and objects")
    p.add_argument("--out", required=True, help="the stage's folder to write")
    p.add_argument("--steps", type=int_at_least(1), default=6000)
    p.add_argument("--batch", type=int_at_least(1), default=64)
    p.add_argument("--lr", type=number_in(0, lo_open=True), default=1e-3)
    p.add_argument("--every", type=int_at_least(1), default=2, help="use every N-th frame of each demonstration")
    p.add_argument("--keypoints", type=int_at_least(1), default=32)
    p.add_argument("--width", type=int_at_least(8), default=32, help="conv channels, a multiple of 8")
    p.add_argument("--hidden", type=int_at_least(1), default=512)
    p.add_argument("--film", action="store_true", help="condition both cameras' last conv blocks on the task (FiLM)")
    p.add_argument("--slot-maps", action="store_true", help="one agent-view heatmap per (task, object slot), "
                   "trained to the object's projected position (--slot-loss) and read by the head")
    p.add_argument("--slot-head", action="store_true", help="with --slot-maps: a per-slot correction of the head's "
                   "pose from that slot's keypoint and its ray's meeting with the table (starts at zero)")
    p.add_argument("--slot-loss", type=number_in(0), default=1.0,
                   help="weight of the slot keypoints' image-plane loss")
    p.add_argument("--lr-new", type=number_in(0, lo_open=True),
                   help="peak lr of the parameters --init's stage lacks (default --lr)")
    p.add_argument("--init", help="start from this stage's weights and normalisation (the same tasks, keypoints and "
                   "width); parameters it lacks (--film's, which start at zero) start as new")
    p.add_argument("--val-share", type=number_in(0, 1, hi_open=True), default=0.05,
                   help="held-out demonstrations (training.train's split)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int_at_least(1), default=2)
    p.add_argument("--eval-every", type=int_at_least(1), default=500)
    p.add_argument("--save-every", type=int_at_least(0), default=250,
                   help="resumable training state every N steps (0: never)")
    p.add_argument("--state", help="training-state file (default runs/train/perception_<out folder name>.pt)")
    p.add_argument("--resume", action="store_true")
    return p.parse_args(argv)


def agent_camera(data_path) -> dict:
    """The one aimed agent camera the data files were rendered through (their render records)."""
    cams = {json.dumps(r.get("render", {}).get("agentview")) for r in render_record(data_path).values()}
    if len(cams) != 1 or "null" in cams:
        raise Refused(f"--slot-maps: the data files' agent cameras are {sorted(cams)}",
                      "files rendered through one aimed agent view (suites.collect --image-size N)")
    return json.loads(cams.pop())


def validate(a) -> dict:
    """Every option and path, before the frames load (minutes, gigabytes). -> what the run needs of them."""
    with refusing():
        output_path("--out", a.out)
        state = output_path("--state", a.state or Path("runs/train") / f"perception_{Path(a.out).name}.pt", "file")
        if a.width % 8:
            raise Refused(f"--width {a.width}", "a multiple of 8 (4 norm groups over half the channels)")
        if a.slot_head and not a.slot_maps:
            raise Refused("--slot-head corrects the slot keypoints, and this run has none", "--slot-head with "
                          "--slot-maps")
        if a.lr_new is not None and not a.init:
            raise Refused("--lr-new is the lr of what --init's stage lacks, and this run has no --init",
                          "--init STAGE")
        for q in [q for q in str(a.data).split(",") if q]:
            with refusing("--data: "):
                check_demo_file(q, FRAMES + ("proprio", "objects"))
        if a.init:
            with refusing("--init: "):
                load_perception(a.init)
        camera = agent_camera(a.data) if a.slot_maps else None
    return {"state": state, "agent_camera": camera}


def split(data: dict, n_demos: int, val_share: float, seed: int):
    """Held-out demonstrations (training.train's split) -> (their indices, training frames, every 3rd held-out
    frame: the evaluation's)."""
    val = split_demos(n_demos, val_share, seed)
    is_val = np.isin(data["demo"], val)
    return val, np.flatnonzero(~is_val), np.flatnonzero(is_val)[::3]


def stage_config(a, data: dict, instructions: list[str], camera: dict | None) -> dict:
    """The stage's config: sizes from the frames, each task's objects (kinds, which have a joint) from its first
    frame, the network's options from the command line."""
    occ = data["objects"][..., 0]
    kinds = [occ[data["task"] == t][0].tolist() for t in range(len(instructions))]
    joints = [data["objects"][data["task"] == t][0, :, 12].tolist() for t in range(len(instructions))]
    cfg = {"image_size": data["image"].shape[1], "wrist_size": data["wrist_image"].shape[1],
           "slots": data["objects"].shape[1], "keypoints": a.keypoints, "width": a.width, "hidden": a.hidden,
           "film": a.film, "slot_maps": a.slot_maps, "slot_head": a.slot_head,
           "instructions": instructions, "kinds": kinds, "has_joint": joints}
    if camera is not None:   # the camera its image-plane targets are projected through (and --slot-head reads back)
        cfg["agent_camera"] = camera
    return cfg


def build(a, cfg: dict, data: dict, train_idx: np.ndarray) -> tuple[ObjectPerception, list[str]]:
    """The stage, from --init's weights and normalisation or normalised by the training frames. -> (it, the names
    of the parameters --init's stage lacks: they train at --lr-new)."""
    with refusing():
        model = ObjectPerception(cfg)
        if a.init:      # its normalisation too: the head's outputs are in that stage's units
            return model, init_from(model, a.init)
    mean, std = object_stats(data["objects"][train_idx])
    tr_pro = torch.from_numpy(data["proprio"][train_idx])
    with torch.no_grad():
        model.pose_mean.copy_(mean[POSE]), model.pose_std.copy_(std[POSE])
        model.proprio_mean.copy_(tr_pro.mean(0)), model.proprio_std.copy_(tr_pro.std(0).clamp_min(1e-3))
    return model, []


def optimiser(a, model: ObjectPerception, new: list[str]):
    """AdamW with one-cycle schedules: the inherited parameters at --lr, the new ones at --lr-new."""
    groups = [[q for n, q in model.named_parameters() if (n in new) == fresh] for fresh in (False, True)]
    lrs = [a.lr, a.lr_new or a.lr]
    opt = torch.optim.AdamW([{"params": g, "lr": lr} for g, lr in zip(groups, lrs) if g], weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, [lr for g, lr in zip(groups, lrs) if g], total_steps=a.steps,
                                                pct_start=0.05)
    return opt, sched


def targets(data: dict, cfg: dict) -> dict:
    """Per frame: the pose numbers, their loss weights (occupied slots only, the joint only where the object has one)
    and, with slot maps, each occupied slot's projected position in the agent view and its weight."""
    objects = data["objects"]
    weight = torch.from_numpy(objects[..., 0] > 0).float()[..., None].repeat(1, 1, len(POSE))
    weight[..., 7] *= torch.from_numpy(objects[..., 12] > 0).float()
    out = {"pose": torch.from_numpy(objects[..., 1:][..., POSE]).float(), "weight": weight}
    if cfg["slot_maps"]:   # the image-plane target: where each occupied slot is in the frame
        uv = torch.from_numpy(project_agent(objects[..., 1:4], cfg["agent_camera"], cfg["image_size"] // 4))
        out["uv_weight"] = (torch.from_numpy(objects[..., 0] > 0) & (uv.abs() <= 1).all(-1)).float()   # inf fails
        out["uv"] = uv.nan_to_num(0, posinf=0, neginf=0)      # points behind the camera: weight 0, no inf * 0
    return out


def step_loss(a, model: ObjectPerception, data: dict, tg: dict, j: np.ndarray):
    """The batch `j`'s loss -> (it, the slot keypoints' image-plane term or None)."""
    pred = model(*(torch.from_numpy(data[k][j]) for k in ("image", "wrist_image", "proprio", "task")),
                 slot_xy=a.slot_maps)
    if a.slot_maps:
        pred, xy = pred
    target = (tg["pose"][j] - model.pose_mean) / model.pose_std
    w = tg["weight"][j]
    loss = (F.smooth_l1_loss(pred, target, reduction="none", beta=0.1) * w).sum() / w.sum().clamp_min(1)
    if not a.slot_maps:
        return loss, None
    uv_w = tg["uv_weight"][j]       # one cell is 1/16 of the grid at 128 px: beta a quarter cell
    e = F.smooth_l1_loss(xy, tg["uv"][j], reduction="none", beta=0.03).sum(-1) * uv_w
    slot_term = e.sum() / uv_w.sum().clamp_min(1)
    return loss + a.slot_loss * slot_term, slot_term


def resume(a, state_file: Path, model, opt, sched) -> tuple[int, list]:
    """-> (the step to go on from, the evaluation history so far): 0 and [] unless --resume finds a state."""
    if not (a.resume and state_file.is_file()):
        return 0, []
    st = torch.load(state_file, weights_only=False)
    model.load_state_dict(st["model"]), opt.load_state_dict(st["opt"]), sched.load_state_dict(st["sched"])
    print(f"resumed at step {st['step']}")
    return st["step"], st["history"]


def save_state(state_file: Path, model, opt, sched, step: int, history: list) -> None:
    state_file.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(state_file) as tmp:           # a kill while saving leaves the last state whole
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                    "step": step, "history": history}, tmp)


def train_steps(a, model, opt, sched, data: dict, tg: dict, train_idx, val_idx,
                state_file: Path) -> tuple[list, float]:
    """Train to --steps, evaluating every --eval-every and saving the state every --save-every. -> (the evaluation
    history, this session's training seconds)."""
    step, history = resume(a, state_file, model, opt, sched)
    g = np.random.default_rng(a.seed + step)
    t0, running, running_slot = time.time(), [], []
    while step < a.steps:
        loss, slot_term = step_loss(a, model, data, tg, g.choice(train_idx, a.batch))
        if slot_term is not None:
            running_slot.append(slot_term.item())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        step += 1
        running.append(loss.item())
        if len(val_idx) and (step % a.eval_every == 0 or step == a.steps):
            e = position_error_cm(model, data, val_idx)
            history.append({"step": step, "train_loss": float(np.mean(running)), "val_pos_median_cm":
                            float(np.median(e)), "val_pos_p90_cm": float(np.percentile(e, 90)),
                            "wall_s": round(time.time() - t0, 1)})
            if running_slot:
                history[-1]["train_slot_loss"] = float(np.mean(running_slot))
            running, running_slot = [], []
            print(json.dumps(history[-1]), flush=True)
        if a.save_every and (step % a.save_every == 0 or step == a.steps):
            save_state(state_file, model, opt, sched, step, history)
    return history, time.time() - t0


def run_record(a, model, n_demos: int, val, train_idx, load_s: float, history: list, train_s: float) -> dict:
    """What the stage's perception.json keeps of how it was made."""
    return {"data": a.data, "render": render_record(a.data), "init": a.init, "film": a.film,
            "slot_maps": a.slot_maps, "slot_head": a.slot_head, "slot_loss": a.slot_loss if a.slot_maps else None,
            "lr_new": a.lr_new, "n_demos": n_demos, "val_demos": val.tolist(), "frames_every": a.every,
            "train_frames": int(len(train_idx)), "steps": a.steps, "batch": a.batch, "lr": a.lr,
            "threads": a.threads, "load_s": round(load_s, 1), "train_wall_s": round(train_s, 1),
            "history": history, "n_params": sum(p.numel() for p in model.parameters()), "git_rev": git_revision()}


def compose_main(argv) -> int:
    """`compose`: the object-state teacher with the perception stage inside it (models/compose.py), saved as a
    checkpoint that runs on pixels, proprioception and the instruction alone."""
    p = Parser(prog="python -m training.perception compose", description=compose_main.__doc__)
    p.add_argument("--teacher", required=True, help="an object-token checkpoint")
    p.add_argument("--perception", required=True, help="a folder `python -m training.perception` wrote")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    with refusing():
        out = output_path("--out", a.out)
        with refusing("--teacher/--perception: "):
            parts = compose(a.teacher, a.perception)
    print(f"saved {save_checkpoint(out, *parts)}")
    return 0


@command
def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["compose"]:
        return compose_main(argv[1:])
    a = parse(argv)
    run = validate(a)
    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    t0 = time.time()
    with refusing("--data: "):
        data, instructions, n_demos = load_frames(a.data, a.every)
    load_s = time.time() - t0
    val, train_idx, val_idx = split(data, n_demos, a.val_share, a.seed)
    model, new = build(a, stage_config(a, data, instructions, run["agent_camera"]), data, train_idx)
    opt, sched = optimiser(a, model, new)
    history, train_s = train_steps(a, model, opt, sched, data, targets(data, model.cfg), train_idx, val_idx,
                                   run["state"])
    save_perception(a.out, model, run_record(a, model, n_demos, val, train_idx, load_s, history, train_s))
    print(f"saved {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
