"""From demonstrations (suites/demos.py: robomimic/LIBERO HDF5 layout) to training tensors: one sample per time step,
holding the prefix inputs at that step and the next `chunk` actions (the last action repeated past the end of a
demo); and which demonstrations a training holds out for validation."""
from __future__ import annotations

import json

import h5py
import numpy as np
import torch

from models.prefix import IMAGE_KEYS, pad_features
from models.tokenizers import InstructionTokenizer
from suites.demos import load_demos


def split_demos(n_demos: int, val_share: float, seed: int) -> np.ndarray:
    """The demonstrations held out for validation: a `val_share` of `n_demos` (at least one), drawn with `seed`."""
    rng = np.random.default_rng(seed)
    return rng.permutation(n_demos)[: max(1, int(round(val_share * n_demos)))] if val_share > 0 else np.array([], int)


def chunk_actions(actions: np.ndarray, chunk: int) -> np.ndarray:
    """(T, A) -> (T, chunk, A): the actions a_t .. a_{t+chunk-1}, padded with the last action."""
    T = len(actions)
    idx = np.minimum(np.arange(T)[:, None] + np.arange(chunk)[None], T - 1)
    return actions[idx]


def previous_actions(actions: np.ndarray) -> np.ndarray:
    """(T, A) -> (T, A): the action executed before each step (zeros before the first), the "prev_action" input."""
    actions = np.asarray(actions, dtype=np.float32)
    return np.concatenate([np.zeros_like(actions[:1]), actions[:-1]], 0)


def build_samples(demos: list[dict], chunk: int, instr_tok: InstructionTokenizer, obs_keys=("state", "proprio")):
    """-> dict of numpy arrays: instruction (N, L), one array per obs key, actions (N, chunk, A), demo (N,), task.
    The key "prev_action" is derived from the demo's actions (see previous_actions), not read from its observations."""
    out = {k: [] for k in ("instruction", "actions", "demo", "task", *obs_keys)}
    for i, d in enumerate(demos):
        T = len(d["actions"])
        out["instruction"].append(np.repeat(instr_tok.encode(d["instruction"])[None], T, 0))
        out["actions"].append(chunk_actions(np.asarray(d["actions"], dtype=np.float32), chunk))
        out["demo"].append(np.full(T, i))
        out["task"] += [d["task"]] * T
        for k in obs_keys:
            if k == "prev_action":
                out[k].append(previous_actions(d["actions"]))
                continue
            if k not in d["obs"]:
                raise KeyError(f"demo {d.get('name', i)} has no observation {k!r}; it has {sorted(d['obs'])}")
            out[k].append(np.asarray(d["obs"][k]))
    for k in ("state", "proprio"):          # per-task object states differ in length: zero-pad to the longest
        if k in obs_keys:
            width = max(v.shape[1] for v in out[k])
            out[k] = [pad_features(v, width) for v in out[k]]
    return {k: (np.array(v) if k == "task" else np.concatenate(v)) for k, v in out.items()}


def load_samples(path, chunk: int, instr_tok: InstructionTokenizer, obs_keys) -> tuple[dict, int]:
    """build_samples of the demonstrations in `path` (one file or comma-separated files) -> (samples, demos). Camera
    frames are read from the files straight into one preallocated array per key, not loaded per demo and then
    concatenated: at 128 px with the wrist camera that copy alone was 13.5 GB for 556 demonstrations."""
    frames = [k for k in obs_keys if k in IMAGE_KEYS]
    demos = load_demos(path, obs_keys=[k for k in obs_keys if k not in IMAGE_KEYS])
    data = build_samples(demos, chunk, instr_tok, [k for k in obs_keys if k not in IMAGE_KEYS])
    if not frames:
        return data, len(demos)
    lengths = [len(d["actions"]) for d in demos]
    ends = np.cumsum(lengths)
    out, handles = {}, {}
    try:
        for d, end, T in zip(demos, ends, lengths):
            if d["file"] not in handles:
                handles[d["file"]] = h5py.File(d["file"], "r")
            obs = handles[d["file"]]["data"][d["name"]]["obs"]
            for k in frames:
                if k not in obs:
                    raise KeyError(f"demo {d['name']} of {d['file']} has no observation {k!r}; it has {sorted(obs)}")
                ds = obs[k]
                if ds.shape[0] != T:
                    raise ValueError(f"demo {d['name']} of {d['file']}: {ds.shape[0]} {k} frames for {T} actions")
                if k not in out:
                    out[k] = np.empty((int(ends[-1]), *ds.shape[1:]), dtype=ds.dtype)
                ds.read_direct(out[k], dest_sel=np.s_[end - T:end])
    finally:
        for f in handles.values():
            f.close()
    data.update(out)
    return data, len(demos)


def render_record(path) -> dict:
    """Per demonstration file: how its camera frames were rendered (frame size, wrist camera, the renderer's
    settings and median ms per frame where the collection recorded them), for a camera checkpoint's record."""
    out = {}
    for q in [q for q in str(path).split(",") if q]:
        with h5py.File(q, "r") as f:
            a = f["data"].attrs
            out[q] = {k: (json.loads(a[k]) if k in ("render", "render_ms") else a[k].item())
                      for k in ("image_size", "wrist", "render", "render_ms") if k in a}
    return out


def object_stats(objects) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, std) float64 of the numbers of obs["objects"] rows (N, slots, 1 + cols) over the occupied slots only
    (kind index > 0), std floored at 1e-3: the object tokens' input normalisation and the object probe's target's."""
    o = torch.as_tensor(objects, dtype=torch.float64)
    x = o[o[..., 0] > 0][:, 1:]
    if not len(x):
        raise ValueError("no occupied object slot (kind index > 0) in the training samples; valid: demonstrations "
                         "recorded with obs['objects'] (LIBERO-Long-like collections hold it)")
    return x.mean(0), x.std(0).clamp_min(1e-3)


def random_shift(images: np.ndarray, pad: int, g) -> np.ndarray:
    """DrQ's random-shift augmentation: (B, H, W, 3) uint8 frames, each padded by `pad` pixels (edge replicated) and
    cropped back to H x W at an offset drawn from the torch generator `g`, so a policy learned from few
    demonstrations cannot key on exact pixel positions. pad 0 returns the frames unchanged."""
    if pad <= 0:
        return images
    B, H, W = images.shape[:3]
    padded = np.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    off = torch.randint(0, 2 * pad + 1, (B, 2), generator=g).numpy()
    return np.stack([padded[i, y:y + H, x:x + W] for i, (y, x) in enumerate(off)])
