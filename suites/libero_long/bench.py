"""Throughput of the suite: python -m suites.libero_long.bench [--task NAME] [--steps 300]

Measures env steps/s driven by the expert without rendering, with a 64x64 group-0 frame every step, and with a
full-mesh frame every step, plus the cost of one frame alone. Writes results/libero_long/bench.json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from suites.libero_long import make_suite


def rollout_rate(task, env, steps, touch_image):
    expert = task.make_expert()
    obs, _ = env.reset(options={"init_state": 0})
    expert.reset()
    t0, n = time.perf_counter(), 0
    while n < steps:
        if touch_image:
            obs["image"]
        obs, _, term, trunc, _ = env.step(expert.act(obs))
        n += 1
        if term or trunc:
            obs, _ = env.reset(options={"init_state": n % 50})
            expert.reset()
    return n / (time.perf_counter() - t0)


def frame_ms(env, n=50):
    env.reset(options={"init_state": 0})
    env.render_obs_image()                       # first frame builds the GL context
    t0 = time.perf_counter()
    for _ in range(n):
        env.render_obs_image()
    return 1000 * (time.perf_counter() - t0) / n


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="can_and_milk_in_bin")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--out", default="results/libero_long/bench.json")
    args = ap.parse_args()
    suite = make_suite()
    task = suite.task(args.task)
    res = {"task": args.task}
    t0 = time.perf_counter()
    env = task.make_env()
    res["env_create_s"] = time.perf_counter() - t0
    rollout_rate(task, env, 100, False)          # warm-up (numba JIT in robosuite's controller)
    res["steps_per_s_no_render"] = rollout_rate(task, env, args.steps, False)
    res["steps_per_s_render_group0_64"] = rollout_rate(task, env, args.steps, True)
    res["frame_ms_group0_64"] = frame_ms(env)
    env.close()
    for size in (128, 256):
        env = task.make_env(image_size=size)
        res[f"frame_ms_group0_{size}"] = frame_ms(env)
        env.close()
    env = task.make_env(full_mesh=True)
    res["steps_per_s_render_full_64"] = rollout_rate(task, env, args.steps // 3, True)
    res["frame_ms_full_64"] = frame_ms(env, 20)
    env.close()
    print(json.dumps(res, indent=1))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
