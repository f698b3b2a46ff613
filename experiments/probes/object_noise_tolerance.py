"""How precisely a policy must know where the objects are: the per-object-token teacher (which reads the simulator's
object states) run on LIBERO-Long-like with Gaussian error added to every object's position before it sees it.
It says what a camera policy's perception must reach: a pixel policy is at best this teacher with its probe's error.

    python -m experiments.probes.object_noise_tolerance OUT_DIR SIGMA_CM[,SIGMA_CM...] [--episodes A-B] [--mode call|episode]
        [--model teacher] [--workers 2]

SIGMA_CM is the standard deviation per axis in centimetres (the 3-D error's median is about 1.54 x it). `call`
draws a fresh error at every policy call (perception noise), `episode` one offset per object per episode (a
perception bias, as a probe that misreads a scene tends to misread it every frame). The error moves an object's
position and its position relative to the hand together; orientation, joint and kind stay exact. Episodes are the
suite's evaluation initial states (`bench.run`'s), so rows pair with results/libero_long/teacher_objects_ar.
Writes OUT_DIR/episodes.csv (one row per sigma, task, episode) and prints success per sigma with a Wilson interval.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import zlib
from multiprocessing import Pool

import numpy as np
import torch

from bench.execution.rollout import run_episode
from bench.execution.worker import build_policy
from bench.methods import parse_method
from bench.report.summary import wilson
from suites import get_suite

POS, REL = slice(1, 4), slice(8, 11)     # suites/libero_long/env.py object_rows: kind, pos(3), quat(4), pos - hand(3)


class NoisyObjects:
    """A policy that sees object positions with Gaussian error; everything else passes through to the inner one."""

    def __init__(self, policy, sigma_m: float, mode: str):
        self.policy, self.sigma, self.mode = policy, sigma_m, mode
        self.rng, self.offset = None, None

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def reset(self, task, episode_seed: int = 0) -> None:
        self.rng = np.random.default_rng(zlib.crc32(f"noise/{self.sigma}/{task.name}/{episode_seed}".encode()))
        self.offset = None
        self.policy.reset(task, episode_seed)

    def act(self, obs):
        rows = np.array(obs["objects"], dtype=np.float32)
        occupied = rows[:, 0] > 0
        if self.mode == "episode":
            if self.offset is None:
                self.offset = self.rng.normal(0.0, self.sigma, (len(rows), 3)).astype(np.float32)
            e = self.offset
        else:
            e = self.rng.normal(0.0, self.sigma, (len(rows), 3)).astype(np.float32)
        rows[occupied, POS] += e[occupied]
        rows[occupied, REL] += e[occupied]
        return self.policy.act({**obs, "objects": rows})


_W: dict = {}      # per worker process: the suite, the policy (built once), environments by task


def _init_worker(model: str) -> None:
    torch.set_num_threads(1)
    suite = get_suite("libero_long")
    _W.update(suite=suite, envs={},
              policy=build_policy(parse_method("libero_long", f"ar@{model}"), suite, check_ar=False, seed=0))


def _run(job):
    sigma_cm, mode, model, task_name, episode = job
    suite, envs = _W["suite"], _W["envs"]
    task = suite.task(task_name)
    if task_name not in envs:
        envs[task_name] = task.make_env()
    seed = suite.seed(task_name, "eval", episode)
    policy = NoisyObjects(_W["policy"], sigma_cm / 100.0, mode) if sigma_cm > 0 else _W["policy"]
    ep, _ = run_episode(envs[task_name], policy, task, seed, warmup_calls=0)
    return {"sigma_cm": sigma_cm, "mode": mode, "model": model, "task": task_name, "episode": episode, "seed": seed,
            "success": int(ep["success"]), "subgoals": ep["subgoals"], "steps": ep["steps"],
            "error": ep["error"].splitlines()[0] if ep["error"] else ""}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("sigmas", help="comma-separated standard deviations per axis, cm (0 = no error)")
    ap.add_argument("--episodes", default="0-9", help="evaluation initial states per task, A-B inclusive")
    ap.add_argument("--mode", choices=("call", "episode"), default="call")
    ap.add_argument("--model", default="teacher")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    try:
        sigmas = [float(s) for s in a.sigmas.split(",")]
        lo, hi = (int(x) for x in a.episodes.split("-"))
    except ValueError:
        ap.error(f"sigmas must be numbers (got {a.sigmas!r}) and --episodes A-B (got {a.episodes!r})")
    if any(s < 0 for s in sigmas) or lo < 0 or hi < lo:
        ap.error("sigmas must be >= 0 and --episodes A-B with 0 <= A <= B")
    os.environ.setdefault("MUJOCO_GL", "egl")
    tasks = list(get_suite("libero_long").tasks)
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "episodes.csv")
    done = set()
    if os.path.exists(path):                 # resumable: episodes already written are not run again
        with open(path) as f:
            done = {(float(r["sigma_cm"]), r["mode"], r["model"], r["task"], int(r["episode"])) for r in csv.DictReader(f)}
    jobs = [(s, a.mode, a.model, t, e) for s in sigmas for e in range(lo, hi + 1) for t in tasks
            if (s, a.mode, a.model, t, e) not in done]
    fields = ["sigma_cm", "mode", "model", "task", "episode", "seed", "success", "subgoals", "steps", "error"]
    new = not os.path.exists(path)
    with open(path, "a", newline="") as f, Pool(a.workers, _init_worker, (a.model,)) as pool:
        w = csv.DictWriter(f, fieldnames=fields)
        if new:
            w.writeheader()
        for i, row in enumerate(pool.imap_unordered(_run, jobs, chunksize=1)):
            w.writerow(row)
            f.flush()
            print(f"{i + 1}/{len(jobs)} sigma {row['sigma_cm']} {row['task']} ep {row['episode']}: {row['success']}",
                  flush=True)
    with open(path) as f:
        rows = [r for r in csv.DictReader(f) if r["mode"] == a.mode and r["model"] == a.model
                and lo <= int(r["episode"]) <= hi]
    for s in sorted({float(r["sigma_cm"]) for r in rows}):
        k = [int(r["success"]) for r in rows if float(r["sigma_cm"]) == s]
        l, u = wilson(sum(k), len(k))
        print(f"sigma {s:g} cm per axis ({a.mode}): {sum(k)}/{len(k)} = {100 * sum(k) / len(k):.1f}% "
              f"[{100 * l:.1f}, {100 * u:.1f}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
