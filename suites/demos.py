"""The demonstration file: robomimic/LIBERO-style HDF5, written by suites.collect and training.dagger, read by
training (training.data) and the probes.

Layout (robomimic/LIBERO conventions, readable by their loaders):
    data/                         attrs: total (transitions), env_args (JSON), suite, post_success_steps,
                                  action_noise (JSON), images, image_size and wrist (camera collections),
                                  render and render_ms (JSON, where the renderer reports them); DAgger files
                                  (training.dagger) add dagger (JSON: the run), relabelled copies relabelled_from
    data/demo_<i>/obs/<key>       (T, ...) one entry per observation key the env returns (state, proprio, eef_pos,
                                  image when present); obs[t] is the observation the action at t was taken from
    data/demo_<i>/actions         (T, action_dim) float32, exactly what was sent to env.step
    data/demo_<i>/rewards, dones  (T,) float32 / uint8 (dones[-1] = 1)
                                  attrs: task, instruction, seed, episode, success, num_samples, success_step,
                                  complete (written last: a demo without it was interrupted and is discarded);
                                  DAgger's add policy_share and expert_disagreement
    mask/<task>                   demo names per task (robomimic "filter keys")
    collect_stats                 JSON string: per-task progress (kept outside data/, whose keys robomimic's
                                  loader expects to be demos only)
    file attrs                    suite, env_info (JSON), date, date_modified
"""
from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any, Iterable

import h5py
import numpy as np

from common.provenance import versions
from suites.base import DEFAULT_IMAGE_SIZE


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


def read_stats(f: h5py.File) -> dict:
    return json.loads(f["collect_stats"][()].tobytes().decode()) if "collect_stats" in f else {}


def write_stats(f: h5py.File, stats: dict) -> None:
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
    """The file to append demos to: a new one with the collection's attrs, or one made the same way to resume
    (demos whose writing was interrupted are dropped)."""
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
                                      "has_image": suite.has_image, "versions": versions()})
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
    write_stats(f, {})
    return f


def finalize(f: h5py.File, stats: dict) -> None:
    """The file's totals, per-task masks and modification date, and `stats` as its collect_stats."""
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
    write_stats(f, stats)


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
    """Read demos as [{name, file, obs: {key: array}, actions, task, instruction, seed, success}].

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
