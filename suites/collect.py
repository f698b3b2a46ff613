"""Collect scripted-expert demonstrations for any suite into a robomimic/LIBERO-style HDF5 file.

    python -m suites.collect --suite metaworld --demos 50 [--tasks a,b] [--out data/metaworld_demos.hdf5]

The file's layout (robomimic/LIBERO conventions) is suites/demos.py's; this module runs the expert and fills it.
Next to it, <out stem>.expert.json: per-task attempts, successes, rate, mean steps of successful episodes.

Episodes are seeded from the DEMO split (suite.seed(task, "demo", episode)), so no demo layout is ever evaluated.
Only successful episodes are kept, truncated at the first success step (inclusive) plus `post_success_steps`
(default 0: the runner ends an episode at its first success, so later states are never seen at evaluation).
Failed episodes count as attempts; a task stops at n_demos successes or max_attempts_factor * n_demos attempts.
Resumable: per-task progress is stored in the file after every episode; rerunning continues where it stopped.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Iterable

os.environ.setdefault("OMP_NUM_THREADS", "1")

import h5py
import numpy as np
from tqdm import tqdm

from common.cli import Parser, Refused, command, int_at_least, number_in, output_path, refusing
from suites import get_suite
from suites.base import DEFAULT_IMAGE_SIZE
from suites.demos import check_resumable, demo_names, finalize, open_output, read_stats, write_demo, write_stats


def stats_path(out_path: str | os.PathLike) -> Path:
    return Path(out_path).with_suffix(".expert.json")


def _run_episode(env, expert, seed: int, max_steps: int, post_success_steps: int, noise=None):
    """One expert rollout. Returns (success, success_step or None, obs list, actions, rewards).

    `noise` (per-dimension standard deviations) is DART-style noise injection: the environment executes the expert's
    action plus Gaussian noise, the demo records the expert's own action, so the data shows the expert correcting
    from states slightly off its path -- the states a cloned policy drifts into. Seeded by the episode seed."""
    obs, _ = env.reset(seed=seed)
    expert.reset()
    rng = np.random.default_rng([seed, 1]) if noise is not None else None
    obs_l, act_l, rew_l = [], [], []
    success_step = None
    for t in range(max_steps):
        a = np.asarray(expert.act(obs), dtype=np.float32)
        obs_l.append(obs)
        act_l.append(a)
        if rng is not None:
            a = np.clip(a + rng.normal(0.0, noise).astype(np.float32), -1.0, 1.0)
        obs, r, terminated, truncated, info = env.step(a)
        rew_l.append(float(r))
        if success_step is None and info.get("success", False):
            success_step = t + 1          # number of steps taken when success first held
        if success_step is not None and t + 1 >= success_step + post_success_steps:
            break
        if terminated or truncated:
            break
    return success_step is not None, success_step, obs_l, act_l, rew_l


def _new_stats(first_episode: int) -> dict:
    return {"attempts": 0, "successes": 0, "success_steps": [], "failed_seeds": [], "next_episode": first_episode}


def _reconcile(stats: dict, data: h5py.Group, names: list[str], seed_offset: int) -> None:
    """Make the stats agree with the demos actually in the file (a kill can land between writing a demo and
    writing the stats, and interrupted demos were dropped)."""
    per_task: dict[str, list] = {}
    for n in names:
        a = data[n].attrs
        per_task.setdefault(str(a["task"]), []).append((int(a["episode"]), int(a["success_step"])))
    for task in set(stats) | set(per_task):
        s = stats.setdefault(task, _new_stats(seed_offset))
        eps = per_task.get(task, [])
        s["successes"] = len(eps)
        s["success_steps"] = [st for _, st in sorted(eps)]
        if eps:
            s["next_episode"] = max(s["next_episode"], max(e for e, _ in eps) + 1)
        s["attempts"] = max(s["attempts"], s["successes"] + len(s["failed_seeds"]))


def _summary(stats: dict) -> dict:
    out = {}
    for task, s in stats.items():
        steps = s["success_steps"]
        out[task] = {"attempts": s["attempts"], "successes": s["successes"],
                     "rate": s["successes"] / s["attempts"] if s["attempts"] else 0.0,
                     "mean_steps": float(np.mean(steps)) if steps else None,
                     "failed_seeds": s["failed_seeds"]}
    return out


def format_table(summary: dict) -> str:
    lines = [f"{'task':24s} {'attempts':>8s} {'successes':>9s} {'rate':>6s} {'mean steps':>10s}"]
    for task, s in summary.items():
        ms = f"{s['mean_steps']:.1f}" if s["mean_steps"] is not None else "-"
        lines.append(f"{task:24s} {s['attempts']:8d} {s['successes']:9d} {s['rate']:6.2f} {ms:>10s}")
    return "\n".join(lines)


def collect(suite_name: str, tasks: Iterable[str] | None = None, n_demos: int = 50,
            out_path: str | os.PathLike | None = None, seed_offset: int = 0, max_attempts_factor: float = 3.0,
            post_success_steps: int = 0, overwrite: bool = False, progress: bool = True,
            noise: Iterable[float] | None = None, images: bool = True,
            image_size: int | None = None, wrist: bool = False) -> dict[str, Any]:
    """Collect up to n_demos successful expert demos per task; returns the per-task expert summary
    ({task: {attempts, successes, rate, mean_steps, failed_seeds}}) and writes it to stats_path(out_path).
    `noise`: per-action-dimension std of DART noise injection (see _run_episode), or None.
    `images=False` builds the envs without a camera (about twice as fast on robosuite: no frame rendered per step),
    for policies on object state; the file records it and resumes only the same way. `image_size`: the camera
    frames' side in pixels (default the suite's 64), recorded in the file as well; `wrist`: also the hand
    camera's frame (obs "wrist_image")."""
    out = Path(out_path or f"data/{suite_name}_demos.hdf5")
    suite, task_names, noise = check_collect(suite_name, tasks, out, overwrite, post_success_steps, noise, images,
                                             image_size, wrist)
    max_attempts = int(np.ceil(max_attempts_factor * n_demos))

    f = open_output(out, suite, overwrite, post_success_steps, noise, images, image_size, wrist)
    try:
        data = f["data"]
        stats = read_stats(f)
        names = demo_names(data)
        next_idx = (max(int(n.split("_")[1]) for n in names) + 1) if names else 0
        have = {t: 0 for t in task_names}
        for n in names:
            t = str(data[n].attrs["task"])
            if t in have:
                have[t] += 1
        _reconcile(stats, data, names, seed_offset)
        bar = tqdm(total=n_demos * len(task_names), initial=sum(min(h, n_demos) for h in have.values()),
                   unit="demo", disable=not progress, mininterval=2.0, dynamic_ncols=True)
        for tname in task_names:
            s = stats.setdefault(tname, _new_stats(seed_offset))
            if have[tname] >= n_demos or s["attempts"] >= max_attempts:
                continue
            cam = {k: v for k, v in (("image_size", image_size), ("wrist", wrist)) if v}
            next_idx, have[tname] = _collect_task(f, suite, suite.task(tname), stats, have[tname], next_idx, n_demos,
                                                  max_attempts, post_success_steps, noise, images, cam, bar)
        bar.close()
        finalize(f, stats)
    finally:
        f.close()

    summary = {t: v for t, v in _summary(stats).items() if t in task_names}
    full = _summary(stats)
    stats_path(out).write_text(json.dumps({"suite": suite_name, "hdf5": str(out), "n_demos": n_demos,
                                           "post_success_steps": post_success_steps, "action_noise": noise,
                                           "tasks": full}, indent=2))
    return summary


def _collect_task(f: h5py.File, suite, task, stats: dict, have: int, next_idx: int, n_demos: int, max_attempts: int,
                  post_success_steps: int, noise, images: bool, cam: dict, bar) -> tuple[int, int]:
    """Expert episodes of one task until it has `n_demos` demos or `max_attempts` attempts: each success written as
    the next demo, the stats after every episode (a kill loses at most the current one). -> (next demo index, the
    task's demos)"""
    data, tname = f["data"], task.name
    s = stats[tname]
    env = task.make_env(use_image=False) if not images else task.make_env(**cam)
    if images and hasattr(env, "render_settings"):        # what the frames are made of, for the checkpoint
        data.attrs["render"] = json.dumps(env.render_settings)
    expert = task.make_expert()
    try:
        while have < n_demos and s["attempts"] < max_attempts:
            episode = s["next_episode"]
            seed = suite.seed(tname, "demo", episode)
            ok, sstep, obs_l, act_l, rew_l = _run_episode(env, expert, seed, task.max_steps, post_success_steps, noise)
            s["attempts"] += 1
            s["next_episode"] = episode + 1
            if ok:
                write_demo(data, f"demo_{next_idx}", obs_l, act_l, rew_l,
                           {"task": tname, "instruction": task.instruction, "seed": seed,
                            "episode": episode, "success": True, "success_step": sstep})
                next_idx += 1
                have += 1
                s["successes"] = have
                s["success_steps"].append(sstep)
                bar.update(1)
            else:
                s["failed_seeds"].append(seed)
            write_stats(f, stats)
            f.flush()   # a kill loses at most the current episode
            bar.set_postfix_str(f"{tname} {have}/{s['attempts']}", refresh=False)
    finally:
        rs = env.render_stats() if images and hasattr(env, "render_stats") else {}
        if rs.get("frames"):
            # median ms per frame (every camera) of this task's rendering in this collection call
            ms = json.loads(data.attrs.get("render_ms", "{}"))
            data.attrs["render_ms"] = json.dumps({**ms, tname: round(rs["render_ms"], 2)})
        env.close()
    return next_idx, have


def check_collect(suite_name: str, tasks, out: Path, overwrite: bool, post_success_steps: int, noise=None,
                  images: bool = True, image_size: int | None = None, wrist: bool = False):
    """Everything `collect` checks before it writes: -> (suite, task names, noise as floats or None)."""
    suite = get_suite(suite_name)
    if noise is not None:
        noise = [float(x) for x in noise]
        if len(noise) != suite.action_dim or min(noise) < 0:
            raise ValueError(f"noise {noise} ({len(noise)} value(s)); valid: {suite.action_dim} non-negative stds "
                             "(one per action dimension)")
    if not images and not suite.has_image:
        raise ValueError(f"suite {suite_name!r} has no camera images; valid: no --no-images")
    for flag, on in ((f"--image-size {image_size}", image_size is not None), ("--wrist", wrist)):
        if on and (not suite.has_image or not images):
            raise ValueError(f"{flag}: this collection renders no camera "
                             f"({'--no-images' if suite.has_image else f'suite {suite_name!r} has none'}); valid: "
                             f"{flag.split()[0]} only with the camera of a suite that has one")
    if image_size is not None and (image_size < 8 or image_size % 8):
        raise ValueError(f"--image-size {image_size}; valid: a multiple of 8 pixels (the models' patch), e.g. 64 or 128")
    task_names = [suite.task(t).name for t in tasks] if tasks else list(suite.tasks)   # aliases too
    for t in task_names:
        suite.task(t)                       # KeyError listing valid names before any work
    if len(set(task_names)) < len(task_names):
        raise ValueError(f"tasks {','.join(task_names)} name a task twice; valid: each task once")
    output_path("--out", out, kind="file")
    if out.exists() and not overwrite:
        check_resumable(out, suite, post_success_steps, noise, images, image_size, wrist)
    return suite, task_names, noise


@command
def main(argv: list[str] | None = None) -> int:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", required=True)
    p.add_argument("--demos", type=int_at_least(1), default=50, help="successful demos per task")
    p.add_argument("--tasks", default="", help="comma-separated task names (default: all)")
    p.add_argument("--out", default=None, help="output HDF5 (default data/<suite>_demos.hdf5)")
    p.add_argument("--seed-offset", type=int_at_least(0), default=0,
                   help="first demo-split episode index for new tasks")
    p.add_argument("--max-attempts-factor", type=number_in(0, lo_open=True), default=3.0,
                   help="give up after factor*demos attempts")
    p.add_argument("--post-success-steps", type=int_at_least(0), default=0,
                   help="extra steps kept after first success")
    p.add_argument("--overwrite", action="store_true", help="delete an existing output file instead of resuming")
    p.add_argument("--noise", help="DART noise injection: comma-separated std per action dimension, added to the "
                                   "executed action only (the demo records the expert's action)")
    p.add_argument("--no-images", action="store_true",
                   help="no camera observations (object-state policies; roughly halves robosuite collection time)")
    p.add_argument("--image-size", type=int_at_least(8),
                   help=f"camera frames' side in pixels (default {DEFAULT_IMAGE_SIZE}; recorded in the file)")
    p.add_argument("--wrist", action="store_true",
                   help="also record the wrist camera's frame (obs wrist_image, the same size; recorded in the file)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        noise = [float(x) for x in a.noise.split(",")] if a.noise else None
    except ValueError:
        raise Refused(f"--noise {a.noise!r}", "comma-separated numbers, one std per action dimension") from None
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()] or None
    out = a.out or f"data/{a.suite}_demos.hdf5"
    with refusing():                    # before the output file is created or opened for writing
        check_collect(a.suite, tasks, Path(out), a.overwrite, a.post_success_steps, noise, not a.no_images,
                      a.image_size, a.wrist)
    t0 = time.time()
    summary = collect(a.suite, tasks, a.demos, out, seed_offset=a.seed_offset,
                      max_attempts_factor=a.max_attempts_factor, post_success_steps=a.post_success_steps,
                      overwrite=a.overwrite, progress=not a.no_progress, noise=noise,
                      images=not a.no_images, image_size=a.image_size, wrist=a.wrist)
    print(format_table(summary))
    print(f"wrote {out} and {stats_path(out)} in {time.time() - t0:.1f} s")
    short = [t for t, s in summary.items() if s["successes"] < a.demos]
    if short:
        print(f"WARNING: fewer than {a.demos} demos for: {', '.join(short)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
