"""Consistency distillation (CEED-VLA Section 4.2):  python -m training.distill --suite metaworld

Stage 1, `trajectories`: run the teacher's Jacobi decoding (random initial guesses) on the training observations
and store every intermediate state with its fixed point (the seed's Appendix B), plus the L1 distance between the
teacher's action and the demonstration's. Stage 2, `train`: initialise the student from the teacher and minimise
L_C + w * L_AR, where
  L_C  = sum over positions of KL( Q_stopgrad(. | Y*_<i, x) || Q(. | Y_<i, x) ) for a random state Y of a
         trajectory with fixed point Y* (Eq. 5; positions before the first disagreement have identical inputs on
         both sides, so their KL is exactly zero, as CLLM's mask makes it);
  L_AR = cross-entropy on mixed labels: the teacher's fixed point, replaced by the demonstration's tokens where the
         teacher's action is farther than delta_max (L1) from the demonstration (Eq. 6 with mixed labels).
Both stages resume: stage 1 appends shards to its HDF5 file (stage 2 reads a finished file only); stage 2 writes
its training state every --save-every steps and `--resume` continues it.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from common.cli import Parser, Refused, command, int_at_least, number_in, output_path, refusing
from common.provenance import git_revision
from decoders.base import end_token, finish
from decoders.jacobi import decode_jacobi
from models.checkpoint import SHIPPED, checkpoint_path, load_checkpoint, recorded_path, save_checkpoint
from models.device import add_device_args, check_device, model_device
from models.prefix import action_tokens, to_prefix, tokens_to_actions
from training.checks import checkpoint, demo_files, known_suite, resume_state
from training.data import load_samples
from training.train import evaluate, load_train_state, save_train_state

LABELS = ("mixed", "teacher", "gt")


class TrajectoryFileError(ValueError):
    pass


def _prefix_batch(data: dict, idx, device="cpu") -> dict:
    return to_prefix({k: data[k][idx] for k in data if k not in ("task", "demo", "actions")}, device)


def no_dropout(model: nn.Module) -> None:
    """Every dropout of any token model off (ours: Block.dropout; transformers: nn.Dropout modules and the
    attention modules' attention_dropout), so L_C's stop-gradient target and its prediction see one network."""
    for m in model.modules():
        if isinstance(m, nn.Dropout):
            m.p = 0.0
        for attr in ("dropout", "attention_dropout"):
            v = getattr(m, attr, None)
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                setattr(m, attr, 0.0)


def collect_trajectories(teacher, atok, data: dict, gt_tokens: torch.Tensor, idx: np.ndarray, path: Path,
                         batch: int = 256, seed: int = 0) -> Path:
    """Append Jacobi trajectories of `idx` samples to `path` (HDF5), shard by shard; skips shards already there."""
    n = teacher.tokens_per_chunk
    R = n + 2                                             # rows: initial guess + at most n+1 passes
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "a") as f:
        if "sample" not in f:
            f.attrs.update(n=n, complete=False, teacher_rev=git_revision())
            f.create_dataset("planned", data=idx)
            for name, shape, dt in (("sample", (), "i8"), ("passes", (), "i4"), ("trajectory", (R, n), "i2"),
                                    ("fixed_point", (n,), "i2"), ("gt", (n,), "i2"), ("teacher_l1", (), "f4")):
                f.create_dataset(name, (0, *shape), maxshape=(None, *shape), dtype=dt, chunks=True)
        elif not np.array_equal(f["planned"][:], idx):
            raise TrajectoryFileError(f"{path} was started on other samples; valid: another --traj, or delete it")
        done = f["sample"].shape[0]
        bar = tqdm(total=len(idx), initial=done, desc="jacobi trajectories", mininterval=2)
        for s in range(done, len(idx), batch):
            b = idx[s:s + batch]
            pre = _prefix_batch(data, b, model_device(teacher))
            res = decode_jacobi(teacher, teacher.prefill(pre), n, init="random", seed=seed + s)
            if end_token(teacher) is not None:       # a FAST chunk's fixed point: end tokens after its first
                res.tokens = finish(res.tokens, end_token(teacher))[0]
            traj = res.trajectory.cpu().numpy()
            traj = np.concatenate([traj, np.repeat(traj[:, -1:], R - traj.shape[1], 1)], 1)
            teacher_act = tokens_to_actions(atok, res.tokens, teacher.cfg.action_dim)
            l1 = np.abs(teacher_act - data["actions"][b]).reshape(len(b), -1).mean(1)
            rows = {"sample": b, "passes": res.forward_passes.numpy(), "trajectory": traj,
                    "fixed_point": res.tokens.cpu().numpy(), "gt": gt_tokens[b].numpy(), "teacher_l1": l1}
            for k, v in rows.items():
                ds = f[k]
                ds.resize(ds.shape[0] + len(b), 0)
                ds[-len(b):] = v
            f.flush()
            bar.update(len(b))
        bar.close()
        f.attrs["complete"] = True
    return path


def load_trajectories(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise TrajectoryFileError(f"trajectory file missing: {path}; valid: the file `python -m training.distill "
                                  "--stage trajectories` writes (run it first; it resumes where it stopped)")
    try:
        with h5py.File(path, "r") as f:
            if not f.attrs.get("complete", False):
                raise TrajectoryFileError(f"{path} is incomplete ({f['sample'].shape[0]} of {len(f['planned'])} "
                                          "samples); valid: a finished file (rerun the trajectories stage)")
            return {k: f[k][:] for k in ("sample", "passes", "trajectory", "fixed_point", "gt", "teacher_l1")}
    except (OSError, KeyError) as e:
        raise TrajectoryFileError(f"{path}: corrupt trajectory file ({type(e).__name__}: {e}); valid: a file the "
                                  "trajectories stage wrote (delete this one and rerun it)") from e


def with_student_states(traj: dict[str, np.ndarray], states: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Stage 2 with --student-states (not in the seed): the teacher's trajectories plus a student's Jacobi
    trajectories of the same samples. The student's rows are the states its own decoding visits (after one pass it
    is mostly right, a few translation tokens off), which the teacher's trajectories rarely contain; they join L_C
    with the teacher's fixed point, labels and distances, so L_AR and delta_max see each sample the same way."""
    if not np.array_equal(states["sample"], traj["sample"]):
        raise TrajectoryFileError("the student-state trajectories cover other samples than the teacher's; valid: "
                                  "both collected with the same --data and --every")
    extra = {k: (states[k] if k in ("passes", "trajectory") else traj[k]) for k in traj}
    return {k: np.concatenate([traj[k], extra[k]]) for k in traj}


def mixed_labels(fixed_point, gt, teacher_l1, delta_max: float, labels: str = "mixed"):
    """AR labels per sample: the teacher's fixed point, or the demonstration where teacher L1 > delta_max."""
    if labels not in LABELS:
        raise ValueError(f"unknown labels {labels!r}; valid: {', '.join(LABELS)}")
    if labels == "teacher":
        return fixed_point.copy()
    if labels == "gt":
        return gt.copy()
    return np.where((teacher_l1 > delta_max)[:, None], gt, fixed_point)


TARGETS = ("student", "teacher")


def consistency_loss(student, prefix: dict, y_state: torch.Tensor, y_star: torch.Tensor, teacher=None) -> torch.Tensor:
    """Eq. 5: sum over positions of KL(Q_sg(.|Y*_<i, x) || Q(.|Y_<i, x)), averaged over the batch. With `teacher`
    (not the seed's), the target is the frozen teacher's distribution given Y*_<i instead of the student's own, so
    the fixed point the student converges to cannot drift away from the teacher's while L_C pulls every
    intermediate state towards it."""
    with torch.no_grad():
        target = F.log_softmax((teacher if teacher is not None else student).forward_train(prefix, y_star), -1)
    logq = F.log_softmax(student.forward_train(prefix, y_star, action_inputs=y_state), -1)
    return F.kl_div(logq, target, log_target=True, reduction="none").sum(-1).sum(-1).mean()


def fused_states(states: torch.Tensor, first_rows: torch.Tensor, share: float, vocab: int,
                 g: torch.Generator) -> torch.Tensor:
    """--fused-share (not the seed's): a `share` of the batch's L_C states (B, n) become the state one_forward's
    fused pass starts from, a whole random guess. A Jacobi trajectory's row 0 (`first_rows`) is a random guess whose
    token 0 is already the prefill's final token; one_forward guesses token 0 too, so its position 1 reads a random
    token the seed's trajectories never hold. The chosen rows become row 0 with token 0 redrawn uniformly."""
    pick = torch.rand(states.shape[0], generator=g) < share
    fused = first_rows.clone()
    fused[:, 0] = torch.randint(0, vocab, (states.shape[0],), generator=g)
    return torch.where(pick[:, None], fused, states)


def ar_loss(student, prefix: dict, labels: torch.Tensor) -> torch.Tensor:
    """Eq. 6 with the labels given: teacher-forced cross-entropy summed over positions, averaged over the batch."""
    logits = student.forward_train(prefix, labels)
    return F.cross_entropy(logits.flatten(0, 1), labels.flatten(), reduction="sum") / len(labels)


@torch.no_grad()
def mean_jacobi_passes(model, data: dict, idx: np.ndarray, batch: int = 256, seed: int = 0) -> float:
    model.eval()
    passes = []
    for s in range(0, len(idx), batch):
        pre = _prefix_batch(data, idx[s:s + batch], model_device(model))
        passes.append(decode_jacobi(model, model.prefill(pre), model.tokens_per_chunk, seed=seed + s)
                      .forward_passes.float())
    return float(torch.cat(passes).mean())


def split_samples(data: dict, teacher_record: dict, every: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """-> (training, validation) sample indices: every `every`-th observation of the demonstrations the teacher
    trained on, and every 4th of those it held out (its record's `val_demos`), the validation passes' set."""
    is_val = np.isin(data["demo"], np.array(teacher_record.get("val_demos", []), dtype=int))
    return np.nonzero(~is_val)[0][::every], np.nonzero(is_val)[0][::4]


def require_same_shape(what: str, model, tok, teacher, teacher_tok, teacher_path: Path,
                       valid: str = "a student distilled from that teacher") -> None:
    """A student continued (--init) or decoded for its states (--student-states) must be the teacher's shape and
    tokenizer: its tokens and trajectories are read against the teacher's (and two interpolated students alike)."""
    if model.cfg != teacher.cfg or tok.state_dict() != teacher_tok.state_dict():
        raise ValueError(f"{what}: its model or action tokenizer differs from {teacher_path}'s; valid: {valid}")


def today_folder(path) -> Path:
    """A checkpoint path as a record gives it, as the folder it is today: a shipped checkpoint recorded under a
    former name (names.json's aliases, e.g. teacher_objects = teacher) resolves to the folder it is now."""
    p = Path(path)
    if Path(recorded_path(p.parent.parent)) == Path(recorded_path(SHIPPED)):
        p = checkpoint_path(p.parent.name, p.name)
    return p.resolve()


def require_student_of(init_path: Path, init_cfg: dict, teacher_path: Path) -> None:
    """--init continues a student of the teacher being distilled, not of another one."""
    init_teacher = init_cfg.get("record", {}).get("teacher")
    if init_teacher is not None and today_folder(init_teacher) != today_folder(teacher_path):
        raise ValueError(f"--init {init_path} was distilled from {init_teacher}, not from {teacher_path}; valid: a "
                         "student of the teacher being distilled")


def states_file(traj_path: Path, model_path: Path) -> Path:
    """Where --student-states keeps that model's trajectories, beside the teacher's."""
    return traj_path.with_name(f"{traj_path.stem}_states_{model_path.name}.h5")


def load_student(teacher_path: Path, init_path: Path | None, data: dict, val_idx: np.ndarray, device):
    """-> (the teacher, its action and instruction tokenizers, its mean Jacobi passes on the validation samples, the
    student to train: a fresh copy of the teacher or of --init's student, and the record of the students --init
    continues, None without --init)."""
    teacher, atok, itok, _ = load_checkpoint(teacher_path, device=device)
    teacher_passes = mean_jacobi_passes(teacher.eval(), data, val_idx)
    student, init_tok, _, icfg = load_checkpoint(init_path or teacher_path, device=device)  # a fresh copy
    init_chain = None
    if init_path is not None:
        require_same_shape(f"--init {init_path}", student, init_tok, teacher, atok, teacher_path)
        require_student_of(init_path, icfg, teacher_path)
        # the chain of students this one continues, so the record says how many steps and which w came before
        init_chain = {k: icfg.get("record", {}).get(k) for k in ("w", "steps", "labels", "trajectories", "git_rev",
                                                                 "init", "init_record")}
    return teacher, atok, itok, teacher_passes, student, init_chain


@dataclass
class StudentSteps:
    """What every stage-2 step reads: the trajectories as tensors, their AR labels, and the loss's settings."""
    samples: np.ndarray             # (N,) the training sample each trajectory decodes
    labels: torch.Tensor            # (N, n) L_AR's labels (mixed_labels)
    y_star: torch.Tensor            # (N, n) each trajectory's fixed point
    trajectory: torch.Tensor        # (N, R, n) its states, row 0 the initial guess
    passes: torch.Tensor            # (N,) its passes: rows 0..passes are states it visited
    batch: int
    w: float
    consistency: bool
    fused_share: float
    teacher: nn.Module | None       # L_C's target model with --target teacher, else None (the student itself)


def student_step(student, data: dict, st: StudentSteps, opt, sched, g: torch.Generator, device, amp_dtype):
    """One optimiser step of L_C + w L_AR on a batch drawn from `g`. -> (L_C, L_AR)"""
    b = torch.randint(len(st.labels), (st.batch,), generator=g)
    pre = _prefix_batch(data, st.samples[b.numpy()], device)
    with torch.autocast(torch.device(device).type, dtype=amp_dtype, enabled=amp_dtype != torch.float32):
        loss_ar = ar_loss(student, pre, st.labels[b].to(device))
        loss_c = torch.zeros((), device=device)
        if st.consistency:
            j = (torch.rand(st.batch, generator=g) * (st.passes[b] + 1).float()).long()     # a random row 0..passes
            state = st.trajectory[b, j]
            if st.fused_share:          # drawn only when set, so the seed's recipe keeps its random stream
                state = fused_states(state, st.trajectory[b, 0], st.fused_share, student.vocab_size, g)
            loss_c = consistency_loss(student, pre, state.to(device), st.y_star[b].to(device), st.teacher)
    loss = loss_c.float() + st.w * loss_ar.float()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(student.parameters(), 1.0)
    opt.step()
    sched.step()
    return loss_c, loss_ar


def student_optimiser(student, lr: float, steps: int, seed: int):
    """The student in training mode without dropout, its optimiser and schedule, and the generator its batches and
    states are drawn from. -> (optimiser, schedule, generator)"""
    no_dropout(student)
    student.train()
    opt = torch.optim.AdamW(student.parameters(), lr=lr, weight_decay=0.01)
    # a valid warm-up share for any step count: OneCycleLR divides by warm * steps - 1, zero at 0.5 of 2 steps
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps,
                                                pct_start=min(0.45, max(0.05, 2 / steps)))
    return opt, sched, torch.Generator().manual_seed(seed)


def train_student(teacher_path: Path, out: Path, data: dict, traj: dict, val_idx: np.ndarray, steps: int,
                  batch: int, lr: float, w: float, labels: str, consistency: bool, delta_q: float, seed: int,
                  record_extra: dict, state_path: Path | None = None, save_every: int = 0,
                  resume: bool = False, target: str = "student", init_path: Path | None = None,
                  device="cpu", amp_dtype=torch.float32, fused_share: float = 0.0) -> dict:
    """Stage 2. With `state_path` and `save_every`, every `save_every` steps the training state is written, and
    `resume` continues from it bit for bit (the settings must match). `init_path` (not the seed's) starts the
    student from an earlier student of the same teacher instead of the teacher itself: more consistency steps
    without repeating the first ones; the trajectories, labels and the reference passes stay the teacher's.
    `fused_share` (not the seed's): that share of L_C's states is one_forward's fused-pass state (`fused_states`)."""
    if target not in TARGETS:
        raise ValueError(f"unknown consistency target {target!r}; valid: {', '.join(TARGETS)}")
    teacher, atok, itok, teacher_passes, student, init_chain = load_student(teacher_path, init_path, data, val_idx,
                                                                            device)
    delta_max = float(np.quantile(traj["teacher_l1"], delta_q))
    st = StudentSteps(traj["sample"], torch.as_tensor(mixed_labels(traj["fixed_point"], traj["gt"], traj["teacher_l1"],
                                                                   delta_max, labels)).long(),
                      torch.as_tensor(traj["fixed_point"]).long(), torch.as_tensor(traj["trajectory"]).long(),
                      torch.as_tensor(traj["passes"]).long(), batch, w, consistency, fused_share,
                      teacher if target == "teacher" else None)
    opt, sched, g = student_optimiser(student, lr, steps, seed)
    hyper = {"steps": steps, "batch": batch, "lr": lr, "w": w, "labels": labels, "consistency": consistency,
             "delta_quantile": delta_q, "teacher": recorded_path(teacher_path), "n_traj": int(len(st.labels)),
             # the options below only when set, so older training states still resume
             **({"target": target} if target != "student" else {}),
             **({"init": recorded_path(init_path)} if init_path is not None else {}),
             **({"fused_share": fused_share} if fused_share else {}),
             # mixed precision changes the result: part of the settings
             **({"dtype": str(amp_dtype).removeprefix("torch.")} if amp_dtype != torch.float32 else {})}
    t0, history, start = time.time(), [], 0
    if resume:
        start, history, elapsed = load_train_state(state_path, student, opt, sched, g, hyper, seed)
        t0 -= elapsed
        print(f"resumed from {state_path} at step {start}")
    bar = tqdm(range(start, steps), desc="distill", mininterval=2, initial=start, total=steps)
    for step in bar:
        loss_c, loss_ar = student_step(student, data, st, opt, sched, g, device, amp_dtype)
        bar.set_postfix(l_c=f"{loss_c.item():.3f}", l_ar=f"{loss_ar.item():.3f}")
        if (step + 1) % 250 == 0 or step + 1 == steps:
            history.append({"step": step + 1, "l_c": loss_c.item(), "l_ar": loss_ar.item(),
                            "wall_s": round(time.time() - t0, 1)})
            tqdm.write(json.dumps(history[-1]))
        if state_path is not None and save_every and (step + 1) % save_every == 0 and step + 1 < steps:
            save_train_state(state_path, step + 1, student, opt, sched, g, hyper, seed, history, time.time() - t0)
    student.eval()
    val_gt = evaluate(student, data, action_tokens(atok, data["actions"]), val_idx)
    student_passes = mean_jacobi_passes(student, data, val_idx)
    record = {"kind": "student", "objective": "L_C + w L_AR (consistency distillation, mixed labels)",
              "teacher": recorded_path(teacher_path), "labels": labels, "w": w, "consistency": consistency,
              "consistency_target": target, "fused_share": fused_share,
              "init": recorded_path(init_path) if init_path else None,
              "init_record": init_chain, "delta_max": delta_max, "delta_quantile": delta_q,
              "gt_label_share": float((traj["teacher_l1"] > delta_max).mean()) if labels == "mixed" else None,
              "steps": steps, "batch": batch, "lr": lr, "seed": seed, "git_rev": git_revision(),
              "torch_threads": torch.get_num_threads(), "train_wall_s": round(time.time() - t0, 1),
              "val_jacobi_passes": {"teacher": teacher_passes, "student": student_passes},
              "val_gt": val_gt, "history": history, **record_extra}
    save_checkpoint(out, student, atok, itok, record)
    return record


def check_distill(a, teacher_path: Path, traj_path: Path, out: Path, state_path: Path):
    """Every path and option of the command, before any work. -> the teacher, loaded (model, action tokenizer,
    instruction tokenizer, config)."""
    known_suite(a.suite)
    teacher = checkpoint("--teacher", teacher_path, suite=a.suite)
    model, atok = teacher[0], teacher[1]
    obs_keys = teacher[3].get("record", {}).get("hyper", {}).get("obs_keys")
    if obs_keys is None:
        raise Refused(f"--teacher {teacher_path}: its record names no observation keys",
                      "a teacher written by `python -m training.train`")
    demo_files("--data", a.data or f"data/{a.suite}_demos.hdf5", obs_keys)
    for flag, name in (("--init", a.init), ("--student-states", a.student_states)):
        if name:
            path = checkpoint_path(a.suite, name)
            other, otok, _, ocfg = checkpoint(flag, path, suite=a.suite)
            with refusing():
                require_same_shape(f"{flag} {path}", other, otok, model, atok, teacher_path)
                if flag == "--init":
                    require_student_of(path, ocfg, teacher_path)
    if a.stage == "train":          # stage 2 alone reads what stage 1 wrote
        with refusing("--stage train: "):
            traj = load_trajectories(traj_path)
            if a.student_states:
                with_student_states(traj, load_trajectories(states_file(traj_path,
                                                                        checkpoint_path(a.suite, a.student_states))))
    if a.resume:
        resume_state(state_path)
    output_path("--out", out)
    output_path("--traj", traj_path, kind="file")
    return teacher


def parse(argv) -> argparse.Namespace:
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--stage", choices=("all", "trajectories", "train"), default="all")
    ap.add_argument("--teacher", help="a folder, or a name shipped for the suite (models/checkpoints/<suite>/NAME); "
                                      "default teacher")
    ap.add_argument("--data", help="demos HDF5, or comma-separated files (default data/<suite>_demos.hdf5)")
    ap.add_argument("--traj", help="trajectory file (default runs/distill/<suite>/trajectories.h5)")
    ap.add_argument("--out", help="default models/checkpoints/<suite>/student")
    ap.add_argument("--every", type=int_at_least(1), default=2, help="use every k-th training step as an observation")
    ap.add_argument("--steps", type=int_at_least(1), default=2500)
    ap.add_argument("--batch", type=int_at_least(1), default=64)
    ap.add_argument("--lr", type=number_in(0, lo_open=True), default=1e-3)
    ap.add_argument("--w", type=number_in(0), default=1.0, help="weight of L_AR")
    ap.add_argument("--labels", choices=LABELS, default="mixed")
    ap.add_argument("--no-consistency", action="store_true", help="ablation: L_AR only")
    ap.add_argument("--target", choices=TARGETS, default="student",
                    help="L_C's target given Y*: the stop-gradient student (the seed's Eq. 5) or the frozen teacher")
    ap.add_argument("--delta-quantile", type=number_in(0, 1), default=0.9,
                    help="delta_max = this quantile of teacher-vs-demo L1 (0.9: the farthest 10%% use the demo)")
    ap.add_argument("--init", help="stage 2: start the student from this student of the same teacher (a folder "
                                   "or a shipped name) instead of the teacher")
    ap.add_argument("--fused-share", type=number_in(0, 1), default=0.0,
                    help="share of L_C's states that are a whole random guess, token 0 included: the state "
                         "one_forward's fused pass starts from (not the seed's; 0: its recipe)")
    ap.add_argument("--student-states", help="also collect this student's Jacobi trajectories on the same "
                                             "observations; its intermediate states join L_C's (not the seed's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int_at_least(0), default=0)
    ap.add_argument("--save-every", type=int_at_least(0), default=250,
                    help="stage 2: write the training state every N steps")
    ap.add_argument("--resume", action="store_true", help="stage 2: continue an interrupted training")
    add_device_args(ap, "the teacher's decoding and the student's training")
    return ap.parse_args(argv)


@command
def main(argv=None):
    a = parse(argv)
    with refusing():
        device, amp_dtype = check_device(a.device, a.dtype)
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    teacher_path = checkpoint_path(a.suite, a.teacher or "teacher")
    traj_path = Path(a.traj or f"runs/distill/{a.suite}/trajectories.h5")
    out = Path(a.out or f"models/checkpoints/{a.suite}/student")
    state_path = Path(f"runs/distill/{a.suite}/{Path(a.out or 'student').name}_state.pt")
    # every path and option checked before any work; the teacher loaded there is the one used
    teacher, atok, itok, tcfg = check_distill(a, teacher_path, traj_path, out, state_path)
    teacher = teacher.to(device)
    obs_keys = tuple(tcfg["record"]["hyper"]["obs_keys"])
    data, _ = load_samples(a.data or f"data/{a.suite}_demos.hdf5", teacher.cfg.chunk, itok, obs_keys)
    train_idx, val_idx = split_samples(data, tcfg["record"], a.every)
    gt = action_tokens(atok, data["actions"])
    states_model = checkpoint_path(a.suite, a.student_states) if a.student_states else None
    states_path = states_file(traj_path, states_model) if states_model is not None else None
    if a.stage in ("all", "trajectories"):
        collect_trajectories(teacher, atok, data, gt, train_idx, traj_path, seed=a.seed)
        if states_path is not None:
            smodel = load_checkpoint(states_model, device=device)[0]   # its shape was checked against the teacher's
            # other random guesses than the teacher's, so row 0 is not the teacher's row 0 again
            collect_trajectories(smodel.eval(), atok, data, gt, train_idx, states_path, seed=a.seed + 7919)
    if a.stage in ("all", "train"):
        traj = load_trajectories(traj_path)
        extra = {"trajectories": str(traj_path), "n_samples": len(traj["sample"]),
                 "teacher_mean_passes_train": float(traj["passes"].mean())}
        if states_path is not None:
            states = load_trajectories(states_path)
            traj = with_student_states(traj, states)
            extra.update(student_states=str(states_path), student_states_mean_passes=float(states["passes"].mean()))
        rec = train_student(teacher_path, out, data, traj, val_idx, a.steps, a.batch, a.lr, a.w, a.labels,
                            not a.no_consistency, a.delta_quantile, a.seed, extra, state_path=state_path,
                            save_every=a.save_every, resume=a.resume, target=a.target,
                            init_path=checkpoint_path(a.suite, a.init) if a.init else None,
                            device=device, amp_dtype=amp_dtype, fused_share=a.fused_share)
        print(json.dumps({k: rec[k] for k in ("val_jacobi_passes", "val_gt", "delta_max", "train_wall_s")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
