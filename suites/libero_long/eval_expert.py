"""Expert success over the fixed initial states: python -m suites.libero_long.eval_expert [--n 50] [--tasks a,b]

Writes results/libero_long/expert_success.json (per task: successes, mean steps, mean sub-goals, wall time per
episode, failing initial-state indices). Single process; set OMP_NUM_THREADS=1 on shared machines.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from suites.libero_long import make_suite


def run_episode(suite, task, env, expert, index, split="eval"):
    obs, info = env.reset(seed=suite.seed(task.name, split, index))
    expert.reset()
    steps = 0
    for steps in range(1, task.max_steps + 1):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    return bool(info["success"]), steps, int(info["subgoals"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--tasks", default="")
    ap.add_argument("--out", default="results/libero_long/expert_success.json")
    args = ap.parse_args()
    suite = make_suite()
    names = args.tasks.split(",") if args.tasks else list(suite.tasks)
    results = {}
    for name in names:
        task = suite.task(name)
        env, expert = task.make_env(), task.make_expert()
        rows, t0 = [], time.time()
        for i in range(args.n):
            rows.append(run_episode(suite, task, env, expert, i))
        wall = time.time() - t0
        ok = [r[0] for r in rows]
        results[name] = {"instruction": task.instruction, "episodes": args.n, "successes": int(sum(ok)),
                         "success_rate": float(np.mean(ok)),
                         "mean_steps_success": float(np.mean([r[1] for r in rows if r[0]])) if any(ok) else None,
                         "mean_subgoals": float(np.mean([r[2] for r in rows])),
                         "wall_s_per_episode": wall / args.n,
                         "steps_per_s": sum(r[1] for r in rows) / wall,
                         "failed_init_states": [i for i, r in enumerate(rows) if not r[0]]}
        env.close()
        print(name, json.dumps(results[name]), flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"suite": suite.name, "split": "eval", "tasks": results}, indent=1))


if __name__ == "__main__":
    main()
