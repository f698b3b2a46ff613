"""Collect scripted-expert demonstrations for any suite into a robomimic/LIBERO-style HDF5 file.

    python -m suites.collect --suite metaworld --demos 50 [--tasks a,b] [--out data/metaworld_demos.hdf5]

Layout (robomimic/LIBERO conventions, readable by their loaders):
    data/                         attrs: total (transitions), env_args (JSON), suite, post_success_steps
    data/demo_<i>/obs/<key>       (T, ...) one entry per observation key the env returns (state, proprio, eef_pos,
                                  image when present); obs[t] is the observation the action at t was taken from
    data/demo_<i>/actions         (T, action_dim) float32, exactly what was sent to env.step
    data/demo_<i>/rewards, dones  (T,) float32 / uint8 (dones[-1] = 1)
                                  attrs: task, instruction, seed, episode, success, num_samples, success_step,
                                  complete (written last: a demo without it was interrupted and is discarded)
    mask/<task>                   demo names per task (robomimic "filter keys")
    collect_stats                 JSON string: per-task progress (kept outside data/, whose keys robomimic's
                                  loader expects to be demos only)
    file attrs                    suite, env_info (JSON), date, date_modified
Next to it, <out stem>.expert.json: per-task attempts, successes, rate, mean steps of successful episodes.

Episodes are seeded from the DEMO split (suite.seed(task, "demo", episode)), so no demo layout is ever evaluated.
Only successful episodes are kept, truncated at the first success step (inclusive) plus `post_success_steps`
(default 0: the runner ends an episode at its first success, so later states are never seen at evaluation).
Failed episodes count as attempts; a task stops at n_demos successes or max_attempts_factor * n_demos attempts.
Resumable: per-task progress is stored in the file after every episode; rerunning continues where it stopped.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import sys
from pathlib import Path
from typing import Any, Iterable

os.environ.setdefault("OMP_NUM_THREADS", "1")

import h5py
import numpy as np

from suites import get_suite
from suites.base import DEFAULT_IMAGE_SIZE
from common.cli import Parser, Refused, command, int_at_least, number_in, output_path, refusing


def stats_path(out_path: str | os.PathLike) -> Path:
    return Path(out_path).with_suffix(".expert.json")


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version
    out = {}
    for pkg in ("metaworld", "mujoco", "robosuite", "libero", "gymnasium", "numpy", "h5py"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    return out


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


def write_demo(data: h5py.Group, name: str, obs_l, act_l, rew_l, attrs: dict) -> int:
    g = data.create_group(name)
    og = g.create_group("obs")
    for key in obs_l[0]:
        arr = np.stack([np.asarray(o[key]) for o in obs_l])
        # images dominate the file size; low-dim arrays are tiny and faster uncompressed
        kw = {"compression": "gzip", "compression_opts": 4} if arr.dtype == np.uint8 and arr.ndim >= 3 else {}
        og.create_dataset(key, data=arr, **kw)
    g.create_dataset("actions", data=np.stack(act_l).astype(np.float32))
    g.create_dataset("rewards", data=np.asarray(rew_l, dtype=np.float32))
    dones = np.zeros(len(act_l), dtype=np.uint8)
    dones[-1] = 1
    g.create_dataset("dones", data=dones)
    for k, v in attrs.items():
        g.attrs[k] = v
    g.attrs["num_samples"] = len(act_l)
    g.attrs["complete"] = True            # last: marks the demo as fully written
    return len(act_l)


def demo_names(data: h5py.Group) -> list[str]:
    names = [k for k in data.keys() if k.startswith("demo_")]
    return sorted(names, key=lambda k: int(k.split("_", 1)[1]) if k.split("_", 1)[1].isdigit() else 1 << 62)


def _read_stats(f: h5py.File) -> dict:
    return json.loads(f["collect_stats"][()].tobytes().decode()) if "collect_stats" in f else {}


def _write_stats(f: h5py.File, stats: dict) -> None:
    # A resizable byte dataset rewritten in place: deleting and recreating an object every episode would leak
    # file space (HDF5 does not reclaim it across sessions).
    b = np.frombuffer(json.dumps(stats).encode(), dtype=np.uint8)
    if "collect_stats" not in f:
        f.create_dataset("collect_stats", shape=(0,), maxshape=(None,), dtype=np.uint8, chunks=(4096,))
    ds = f["collect_stats"]
    ds.resize((len(b),))
    ds[:] = b


def check_resumable(out: Path, suite, post_success_steps: int, noise=None, images: bool = True,
                    image_size: int | None = None, wrist: bool = False) -> None:
    """An existing output file is resumed only if it is a collection of this suite made the same way; read-only,
    so a refusal leaves it as it was."""
    if not h5py.is_hdf5(out):
        raise ValueError(f"{out} exists and is not an HDF5 file; valid: a collection to resume, --overwrite, or "
                         "another --out")
    with h5py.File(out, "r") as f:
        if f.attrs.get("suite") != suite.name or "data" not in f:
            raise ValueError(f"{out} holds suite {f.attrs.get('suite')!r}, not {suite.name!r}; "
                             f"valid: another --out or --overwrite")
        data = f["data"]
        old = int(data.attrs.get("post_success_steps", post_success_steps))
        if old != post_success_steps:
            raise ValueError(f"{out} was collected with post_success_steps={old}; valid: the same value to resume, "
                             f"or --overwrite")
        old_noise = json.loads(data.attrs.get("action_noise", "null"))
        if old_noise != (None if noise is None else list(noise)):
            raise ValueError(f"{out} was collected with action noise {old_noise}; valid: the same --noise to resume, "
                             f"or another --out")
        old_images = bool(data.attrs.get("images", True))
        if old_images != images:
            raise ValueError(f"{out} was collected {'with' if old_images else 'without'} camera images; valid: "
                             f"{'no --no-images' if old_images else '--no-images'} to resume, or another --out")
        old_size = int(data.attrs.get("image_size", DEFAULT_IMAGE_SIZE))
        if images and old_size != (image_size or DEFAULT_IMAGE_SIZE):
            raise ValueError(f"{out} holds {old_size} px frames; valid: --image-size {old_size} to resume, or "
                             "another --out")
        old_wrist = bool(data.attrs.get("wrist", False))
        if images and old_wrist != wrist:
            raise ValueError(f"{out} was collected {'with' if old_wrist else 'without'} the wrist camera; valid: "
                             f"{'--wrist' if old_wrist else 'no --wrist'} to resume, or another --out")


def open_output(out: Path, suite, overwrite: bool, post_success_steps: int, noise=None,
                 images: bool = True, image_size: int | None = None, wrist: bool = False) -> h5py.File:
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists() and overwrite:
        out.unlink()
    if out.exists():
        check_resumable(out, suite, post_success_steps, noise, images, image_size, wrist)
        f = h5py.File(out, "a")
        data = f["data"]
        for name in demo_names(data):   # drop demos whose writing was interrupted
            if not data[name].attrs.get("complete", False):
                del data[name]
        return f
    f = h5py.File(out, "w")
    f.attrs["suite"] = suite.name
    f.attrs["env_info"] = json.dumps({"suite": suite.name, "action_dim": suite.action_dim,
                                      "binary_action_dims": list(suite.binary_action_dims),
                                      "has_image": suite.has_image, "versions": _versions()})
    f.attrs["date"] = _dt.datetime.now().isoformat(timespec="seconds")
    data = f.create_group("data")
    data.attrs["suite"] = suite.name
    data.attrs["env_args"] = json.dumps({"env_name": suite.name, "type": "vla-decode-bench", "env_kwargs": {}})
    data.attrs["post_success_steps"] = post_success_steps
    data.attrs["action_noise"] = json.dumps(None if noise is None else list(noise))   # DART std per action dim
    data.attrs["images"] = images       # False: --no-images, low-dim observations only
    if images and suite.has_image:
        data.attrs["image_size"] = image_size or DEFAULT_IMAGE_SIZE
        data.attrs["wrist"] = wrist          # obs/wrist_image: the hand camera's frame, the same size
    data.attrs["total"] = 0
    _write_stats(f, {})
    return f


def finalize(f: h5py.File, stats: dict) -> None:
    data = f["data"]
    names = demo_names(data)
    data.attrs["total"] = int(sum(int(data[n].attrs["num_samples"]) for n in names))
    if "mask" in f:
        del f["mask"]
    by_task: dict[str, list[str]] = {}
    for n in names:
        by_task.setdefault(str(data[n].attrs["task"]), []).append(n)
    mask = f.create_group("mask")
    for task, ns in by_task.items():
        mask.create_dataset(task, data=np.array(ns, dtype="S"))
    f.attrs["date_modified"] = _dt.datetime.now().isoformat(timespec="seconds")
    _write_stats(f, stats)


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
    from tqdm import tqdm

    out = Path(out_path or f"data/{suite_name}_demos.hdf5")
    suite, task_names, noise = check_collect(suite_name, tasks, out, overwrite, post_success_steps, noise, images,
                                             image_size, wrist)
    max_attempts = int(np.ceil(max_attempts_factor * n_demos))

    f = open_output(out, suite, overwrite, post_success_steps, noise, images, image_size, wrist)
    try:
        data = f["data"]
        stats = _read_stats(f)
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
            task = suite.task(tname)
            s = stats.setdefault(tname, _new_stats(seed_offset))
            if have[tname] >= n_demos or s["attempts"] >= max_attempts:
                continue
            cam = {k: v for k, v in (("image_size", image_size), ("wrist", wrist)) if v}
            env = task.make_env(use_image=False) if not images else task.make_env(**cam)
            if images and hasattr(env, "render_settings"):        # what the frames are made of, for the checkpoint
                data.attrs["render"] = json.dumps(env.render_settings)
            expert = task.make_expert()
            try:
                while have[tname] < n_demos and s["attempts"] < max_attempts:
                    episode = s["next_episode"]
                    seed = suite.seed(tname, "demo", episode)
                    ok, sstep, obs_l, act_l, rew_l = _run_episode(env, expert, seed, task.max_steps,
                                                                  post_success_steps, noise)
                    s["attempts"] += 1
                    s["next_episode"] = episode + 1
                    if ok:
                        write_demo(data, f"demo_{next_idx}", obs_l, act_l, rew_l,
                                    {"task": tname, "instruction": task.instruction, "seed": seed,
                                     "episode": episode, "success": True, "success_step": sstep})
                        next_idx += 1
                        have[tname] += 1
                        s["successes"] = have[tname]
                        s["success_steps"].append(sstep)
                        bar.update(1)
                    else:
                        s["failed_seeds"].append(seed)
                    _write_stats(f, stats)
                    f.flush()   # a kill loses at most the current episode
                    bar.set_postfix_str(f"{tname} {have[tname]}/{s['attempts']}", refresh=False)
            finally:
                rs = env.render_stats() if images and hasattr(env, "render_stats") else {}
                if rs.get("frames"):
                    # median ms per frame (every camera) of this task's rendering in this collection call
                    ms = json.loads(data.attrs.get("render_ms", "{}"))
                    data.attrs["render_ms"] = json.dumps({**ms, tname: round(rs["render_ms"], 2)})
                env.close()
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


def check_demo_file(path, obs_keys=None) -> int:
    """A demonstration file a command is about to read: there, HDF5, with demos under data/ and the observation
    keys the model perceives (checked on the first demo; raises with what is valid). -> how many demos it holds."""
    path = Path(path)
    made_by = f"an HDF5 file of demonstrations (`python -m suites.collect --suite <suite> --out {path}` writes one)"
    if not path.is_file():
        raise FileNotFoundError(f"demonstration file {path} does not exist; valid: {made_by}")
    if not h5py.is_hdf5(path):
        raise ValueError(f"{path} is not an HDF5 file; valid: {made_by}")
    with h5py.File(path, "r") as f:
        names = demo_names(f["data"]) if isinstance(f.get("data"), h5py.Group) else []
        if not names:
            raise ValueError(f"{path} holds no demonstrations (no data/demo_* groups); valid: {made_by}")
        have = sorted(f["data"][names[0]]["obs"].keys()) if "obs" in f["data"][names[0]] else []
    missing = [k for k in (obs_keys or ()) if k != "prev_action" and k not in have]
    if missing:
        raise KeyError(f"{path}: its demonstrations have no observation {', '.join(missing)}; valid: keys "
                       f"it has ({', '.join(have)}), or demonstrations collected with them")
    return len(names)


def load_demos(path: str | os.PathLike | list, tasks: Iterable[str] | None = None,
               obs_keys: Iterable[str] | None = None) -> list[dict[str, Any]]:
    """Read demos as [{name, obs: {key: array}, actions, task, instruction, seed, success}].

    `path` may be several files (a list, or one string with comma-separated paths, e.g. collections run in
    parallel on disjoint task sets); their demos are concatenated in the order given.
    Also reads plain robomimic/LIBERO files: a missing task falls back to the file name (LIBERO's
    "<task>_demo.hdf5"), a missing instruction to data.attrs["problem_info"]["language_instruction"]."""
    if isinstance(path, (list, tuple)) or "," in str(path):
        parts = list(path) if isinstance(path, (list, tuple)) else [q for q in str(path).split(",") if q]
        return [d for q in parts for d in load_demos(q, tasks, obs_keys)]
    path = Path(path)
    check_demo_file(path)
    want_tasks = set(tasks) if tasks is not None else None
    keys = list(obs_keys) if obs_keys is not None else None
    out = []
    with h5py.File(path, "r") as f:
        data = f["data"]
        default_task = path.stem.removesuffix("_demo")
        default_instr = ""
        if "problem_info" in data.attrs:
            try:
                default_instr = json.loads(data.attrs["problem_info"]).get("language_instruction", "")
            except (TypeError, ValueError):
                pass
        if not default_instr:
            default_instr = default_task.replace("_", " ")
        for name in demo_names(data):
            g = data[name]
            if "complete" in g.attrs and not g.attrs["complete"]:
                continue
            task = _attr_str(g.attrs.get("task", default_task))
            if want_tasks is not None and task not in want_tasks:
                continue
            og = g["obs"] if "obs" in g else {}
            obs = {k: og[k][()] for k in og.keys() if keys is None or k in keys}
            seed = g.attrs.get("seed")
            succ = g.attrs.get("success")
            out.append({"name": name, "file": str(path), "obs": obs,
                        "actions": np.asarray(g["actions"][()], dtype=np.float32),
                        "task": task, "instruction": _attr_str(g.attrs.get("instruction", default_instr)),
                        "seed": int(seed) if seed is not None else None,
                        "success": bool(succ) if succ is not None else None})
    return out


def _attr_str(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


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
    import time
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
