"""DAgger (Ross, Gordon & Bagnell 2011) with a suite's scripted expert: the policy drives, the expert labels.

    python -m training.dagger --suite libero_long --model teacher_state --episodes 20 --beta 0.25 \
        --seed-offset 2000 --out data/libero_long_dagger1.hdf5 [--tasks a,b]

Each episode (demo split, so no evaluation initial state is ever visited) is driven chunk by chunk: with probability
`beta` the next chunk is the expert's own actions, otherwise the policy's AR-decoded chunk. Whoever drives, the
expert's action on every visited observation is what the file records as the action (the expert is Markov in its
observation, so it can label states it never led to). Behaviour cloning on these files next to the demonstrations
(`python -m training.train ... --data demos.hdf5,dart.hdf5,dagger1.hdf5 --init <checkpoint>`) teaches the policy the
way back from the states its own errors lead to -- the states where the closed-loop diagnosis
(experiments/probes/label_closed_loop.py) finds it off its expert.

Every episode is kept, successful or not (truncated at the first success, as the runner ends episodes there), in the
layout of suites/demos.py, so training.train reads it as it reads demonstrations. Per demo attrs add `success`,
`policy_share` (share of steps the policy drove) and `expert_disagreement` (share of policy-driven steps whose action
was off the label by > 0.5 on some dimension). Resumable: the episodes already in the file are skipped.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import h5py
import numpy as np
import torch
from tqdm import tqdm

from bench.execution.policy import TokenPolicy
from common.cli import Parser, Refused, command, int_at_least, number_in, output_path, refusing
from common.files import atomic_path
from models.checkpoint import checkpoint_path, load_checkpoint
from models.prefix import IMAGE_KEYS
from suites import get_suite
from suites.demos import check_resumable, demo_names, finalize, open_output, write_demo

BIG_ERROR = 0.5          # an action off its label by more than this on a dimension (also experiments/probes/label_closed_loop.py)


def drive_episode(env, expert, policy, task, seed: int, beta: float, rng: np.random.Generator):
    """One episode driven by policy and expert chunk by chunk; -> (obs list, expert labels, rewards, stats)."""
    obs, _ = env.reset(seed=seed)
    expert.reset()
    policy.reset(task, seed)
    obs_l, lab_l, rew_l = [], [], []
    queue: list = []
    by_expert = False
    policy_steps = off = 0
    success_step = None
    for t in range(task.max_steps):
        label = np.asarray(expert.act(obs), dtype=np.float32)
        if not queue:
            by_expert = rng.random() < beta
            queue = [None] * policy.chunk if by_expert else list(policy.act(obs))
        a = queue.pop(0)
        if by_expert:
            a = label
        else:
            policy_steps += 1
            off += int(np.abs(np.asarray(a) - label).max() > BIG_ERROR)
        obs_l.append(obs)
        lab_l.append(label)
        obs, r, terminated, truncated, info = env.step(np.asarray(a, dtype=np.float32))
        rew_l.append(float(r))
        if info.get("success", False):
            success_step = t + 1
            break
        if terminated or truncated:
            break
    stats = {"success": success_step is not None, "success_step": success_step or -1,
             "policy_share": policy_steps / len(lab_l),
             "expert_disagreement": off / policy_steps if policy_steps else 0.0}
    return obs_l, lab_l, rew_l, stats


def check_dagger(suite_name: str, model: str, episodes: int, beta: float, out_path, seed_offset: int,
                 tasks=None, seed: int = 0):
    """Everything `dagger` checks before it collects (read-only: a refusal leaves --out as it was). -> (suite, task
    names, the policy, the run's record: its model, beta, seeds and decoder)."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"--beta {beta}: out of range; valid: the chance the expert drives a chunk, in [0, 1]")
    if episodes < 1:
        raise ValueError(f"--episodes {episodes}; valid: an integer >= 1")
    suite = get_suite(suite_name)
    task_names = [suite.task(t).name for t in tasks] if tasks else list(suite.tasks)   # aliases too
    for t in task_names:
        suite.task(t)                       # KeyError listing valid names before any work
    ck = checkpoint_path(suite_name, model)
    net, atok, itok, _ = load_checkpoint(ck, suite=suite_name, action_dim=suite.action_dim)
    if net.cfg.image_size:
        raise ValueError(f"{ck} is a camera policy; valid: an object-state policy (DAgger here drives envs "
                         "without images)")
    run_info = {"model": str(ck), "beta": beta, "seed_offset": seed_offset, "seed": seed, "decoder": "ar"}
    out = output_path("--out", out_path, kind="file")
    if out.exists():
        check_resumable(out, suite, 0, None, images=False)
        with h5py.File(out, "r") as f:
            old = f["data"].attrs.get("dagger")
        if old is not None and json.loads(old) != run_info:
            raise ValueError(f"{out} was collected by another DAgger run ({old}); valid: another --out")
    policy = TokenPolicy(net, atok, itok, "ar", seed=seed)
    policy.chunk = net.cfg.chunk
    return suite, task_names, policy, run_info


def dagger(suite_name: str, model: str, episodes: int, beta: float, out_path: str, seed_offset: int,
           tasks=None, seed: int = 0, progress: bool = True, checked=None) -> dict:
    """`checked`: what check_dagger returned for these arguments (else it is called here)."""
    suite, task_names, policy, run_info = checked or check_dagger(suite_name, model, episodes, beta, out_path,
                                                                  seed_offset, tasks, seed)
    out = Path(out_path)
    f = open_output(out, suite, False, 0, None, images=False)
    per_task: dict[str, dict] = {}
    try:
        data = f["data"]
        data.attrs["dagger"] = json.dumps(run_info)
        names = demo_names(data)
        done = {(str(data[n].attrs["task"]), int(data[n].attrs["episode"])) for n in names}
        next_idx = (max(int(n.split("_")[1]) for n in names) + 1) if names else 0
        bar = tqdm(total=episodes * len(task_names), initial=sum(1 for t, _ in done if t in task_names),
                   unit="ep", disable=not progress, mininterval=2.0, dynamic_ncols=True)
        for tname in task_names:
            task = suite.task(tname)
            # image suites' envs skip their camera (state policies); other suites' envs take no options
            env = task.make_env(use_image=False) if suite.has_image else task.make_env()
            expert = task.make_expert()
            try:
                for ep in range(seed_offset, seed_offset + episodes):
                    if (tname, ep) in done:
                        continue
                    s = suite.seed(tname, "demo", ep)
                    rng = np.random.default_rng([s, 2])
                    obs_l, lab_l, rew_l, st = drive_episode(env, expert, policy, task, s, beta, rng)
                    write_demo(data, f"demo_{next_idx}", obs_l, lab_l, rew_l,
                               {"task": tname, "instruction": task.instruction, "seed": s, "episode": ep, **st})
                    next_idx += 1
                    f.flush()       # a kill loses at most the current episode
                    bar.update(1)
            finally:
                env.close()
        bar.close()
        for n in demo_names(data):
            a = data[n].attrs
            p = per_task.setdefault(str(a["task"]), {"episodes": 0, "successes": 0, "steps": 0, "disagreement": []})
            p["episodes"] += 1
            p["successes"] += int(a["success"])
            p["steps"] += int(a["num_samples"])
            p["disagreement"].append(float(a["expert_disagreement"]))
        for p in per_task.values():
            p["disagreement"] = round(float(np.mean(p["disagreement"])), 3)
        finalize(f, {"dagger": run_info, "tasks": per_task})
    finally:
        f.close()
    summary = {"suite": suite_name, "hdf5": str(out), **run_info, "episodes_per_task": episodes, "tasks": per_task}
    out.with_suffix(".dagger.json").write_text(json.dumps(summary, indent=2))
    return summary


def check_relabel(suite_name: str, src, dst) -> tuple:
    """-> (suite, source path, destination path), or the reason relabel would refuse them (nothing written)."""
    src_p, dst_p = Path(src), Path(dst)
    if not src_p.is_file():
        raise FileNotFoundError(f"--relabel {src_p}: no such file; valid: a demonstration or DAgger file")
    if src_p.resolve() == dst_p.resolve():
        raise ValueError(f"--out {dst_p} is the source; valid: a new file (relabel writes a copy, other than the "
                         "source)")
    suite = get_suite(suite_name)
    with h5py.File(src_p, "r") as f:
        if f.attrs.get("suite") != suite.name:
            raise ValueError(f"{src_p} holds suite {f.attrs.get('suite')!r}, not {suite.name!r}; valid: a file of "
                             f"suite {suite.name!r}, or --suite {f.attrs.get('suite')}")
    output_path("--out", dst_p, kind="file")
    return suite, src_p, dst_p


def relabel(suite_name: str, src: str, dst: str, progress: bool = True) -> dict:
    """Copy a demonstration or DAgger file with every action replaced by the suite's (Markov) expert's action on
    that step's observation -- how earlier files follow an expert change without being collected again. The
    source file is left as it is; `dst` records where its labels came from (data attrs "relabelled_from")."""
    suite, src_p, dst_p = check_relabel(suite_name, src, dst)   # checked before copying: a refusal writes nothing
    with atomic_path(dst_p) as tmp:     # the copy appears at dst only once every demo is relabelled
        shutil.copyfile(src_p, tmp)
        changed, total = _relabel_in_place(suite, tmp, src_p, progress)
    return {"src": str(src_p), "dst": str(dst_p), "steps": total, "changed_share": changed / max(total, 1)}


def _relabel_in_place(suite, path: Path, src_p: Path, progress: bool) -> tuple[int, int]:
    changed = total = 0
    with h5py.File(path, "a") as f:
        data = f["data"]
        experts = {}
        for n in tqdm(demo_names(data), disable=not progress, mininterval=2.0, desc=f"relabel {src_p.name}"):
            g = data[n]
            task = str(g.attrs["task"])
            ex = experts.setdefault(task, suite.task(task).make_expert())
            ex.reset()
            obs = {k: g["obs"][k][()] for k in g["obs"].keys() if k not in IMAGE_KEYS}
            old = g["actions"][()]
            new = np.stack([np.asarray(ex.act({k: v[t] for k, v in obs.items()}), np.float32)
                            for t in range(len(old))])
            changed += int((np.abs(new - old).max(1) > 1e-6).sum())
            total += len(old)
            g["actions"][...] = new
        data.attrs["relabelled_from"] = json.dumps({"file": str(src_p), "steps": total, "changed": changed})
    return changed, total


@command
def main(argv=None) -> int:
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", required=True)
    p.add_argument("--model", help="checkpoint name shipped for the suite (e.g. teacher_state) or folder")
    p.add_argument("--episodes", type=int_at_least(1), default=20, help="episodes per task")
    p.add_argument("--beta", type=number_in(0, 1), default=0.25,
                   help="chance the expert drives a chunk instead of the policy")
    p.add_argument("--seed-offset", type=int_at_least(0), default=2000, help="first demo-split episode index")
    p.add_argument("--tasks", default="", help="comma-separated task names (default: all)")
    p.add_argument("--out", required=True, help="output HDF5 (resumed if it exists)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--relabel", metavar="SRC", help="instead of collecting, write --out as a copy of SRC (a demo or "
                                                    "DAgger file) relabelled by the current expert")
    a = p.parse_args(argv)
    if a.relabel:
        with refusing():
            check_relabel(a.suite, a.relabel, a.out)
        print(json.dumps(relabel(a.suite, a.relabel, a.out, not a.no_progress)))
        return 0
    if not a.model:
        raise Refused("--model is missing", "--model NAME (a checkpoint shipped for the suite, or a folder), "
                                            "or --relabel SRC")
    torch.set_num_threads(1)
    args = (a.suite, a.model, a.episodes, a.beta, a.out, a.seed_offset, [t for t in a.tasks.split(",") if t] or None,
            a.seed)
    with refusing():
        checked = check_dagger(*args)
    s = dagger(*args, progress=not a.no_progress, checked=checked)
    for t, v in s["tasks"].items():
        print(f"{t:40s} {v['successes']:3d}/{v['episodes']:<3d} steps {v['steps']:6d} off-label {v['disagreement']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
