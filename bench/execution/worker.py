"""What runs in a worker process (a pool process or a Ray worker): its state, built once per process (the suite,
environments by task, policies by method), and `run_unit`, which runs one unit of work and yields one
(episode row, decode rows) pair as each of its episodes finishes.

A unit is (method index, task, episodes). With --batch-envs 1 it is one episode, rolled out alone; with B > 1 it is
a share of one (method, task)'s episodes, stepped by B environments in lockstep (bench.execution.batched) whose prefixes are
decoded as one batch. Either way an episode's seed is suite.seed(task, 'eval', episode), so outcomes do not depend
on the executor, the worker or the batch. The run's control clock (config "clock", bench.execution.latency), when it
has one, is built once per worker and steps every episode the same way.
"""
from __future__ import annotations

import json
import os
import re
import resource
import signal
from pathlib import Path

import torch

from bench.execution.batched import run_lockstep
from bench.execution.latency import make_clock
from bench.execution.policy import ExpertPolicy, RandomPolicy, TokenPolicy
from bench.execution.rollout import run_episode
from common.files import folder_sha256
from decoders import get_decoder
from models.checkpoint import checkpoint_path, load_checkpoint
from models.device import DTYPES
from suites import get_suite

WARMUP_CALLS = 3
_W: dict = {}      # per-worker state: config, envs by (task, env kwargs), policies by method (built once per worker)


def init_worker(cfg: dict) -> None:
    torch.set_num_threads(cfg["threads_per_worker"])
    _W.clear()
    suite = get_suite(cfg["suite"])
    _W.update(cfg=cfg, suite=suite, envs={}, policies={}, slots={}, warm=set(),
              clock=make_clock(cfg.get("clock"), suite))


def ensure_worker(cfg: dict) -> None:
    """A Ray worker process runs tasks of any run: (re)build the state when the run is another than the last."""
    if _W.get("cfg", {}).get("run_id") != cfg["run_id"]:
        init_worker(cfg)


def second_key(label: str, option: str) -> str:
    """The key of a method's second model (speculative's draft) beside the method's own label in the checkpoint
    folders and hashes the driver hands the workers (and meta.json's checkpoint_sha256): 'LABEL OPTION'."""
    return f"{label} {option}"


def named_models(method) -> dict[str, str]:
    """Option -> model name of the second models the method's decoder names (defaults included)."""
    if method.policy != "token":
        return {}
    dec = get_decoder(method.decoder)
    return dec.named_models(dec.resolve(None, **method.opts))


def build_policy(method, suite, check_ar: bool, seed: int, execute: int | None = None, folder: str | None = None,
                 device: str = "cpu", dtype: str = "float32", action_space: str = "bins",
                 second_folders: dict[str, str] | None = None):
    if method.policy == "expert":
        return ExpertPolicy()
    if method.policy == "random":
        return RandomPolicy(suite.action_dim, chunk=4, seed=seed)
    # the folder the driver validated (bench.validate), else the method's own name for it; FastV reads attention
    # probabilities, so a `transformers` model is loaded with eager attention for it
    model, atok, itok, _ = load_checkpoint(folder or checkpoint_path(suite.name, method.model), suite=suite.name,
                                           action_dim=suite.action_dim, device=device, dtype=DTYPES[dtype],
                                           attn="eager" if method.decoder == "fastv" else None)
    if getattr(model, "is_hf", False):
        model.action_space = action_space
    # a second model the decoder names (speculative's draft) goes to it loaded, in place of its name; loaded once per
    # worker and folder, however many methods share it (as the method's own model is, once per method)
    second = {}
    for option, name in named_models(method).items():
        where = (second_folders or {}).get(option) or str(checkpoint_path(suite.name, name))
        cache = _W.setdefault("second_models", {})
        if (where, device, dtype, action_space) not in cache:
            other = load_checkpoint(where, suite=suite.name, action_dim=suite.action_dim, device=device,
                                    dtype=DTYPES[dtype])[0]
            if getattr(other, "is_hf", False):
                other.action_space = action_space
            cache[(where, device, dtype, action_space)] = other
        second[option] = cache[(where, device, dtype, action_space)]
    return TokenPolicy(model, atok, itok, method.decoder, {**method.opts, **second}, check_ar=check_ar, seed=seed,
                       name=method.label, execute=execute)


class CheckpointChanged(RuntimeError):
    """A worker found a method's checkpoint other than the one the driver hashed at the run's start: the run stops
    (its rows would mix two models under one label)."""


def _check_checkpoint(key: str, folder: str | None, who: str) -> None:
    """The checkpoint folder this worker is about to load (a method's, key its label; or a second model's, key
    second_key(label, option)) has the sha256 the driver recorded (meta.json); each folder is hashed once per worker
    process and run, however many methods share it."""
    expected = _W["cfg"].get("checkpoint_sha256", {}).get(key)
    if not expected or not folder:
        return
    hashes = _W.setdefault("hashes", {})
    if folder not in hashes:
        hashes[folder] = folder_sha256(folder)
    if hashes[folder] != expected:
        raise CheckpointChanged(f"the checkpoint of {who} ({folder}) changed on disk after the run "
                                f"started (sha256 {expected[:12]} then, {hashes[folder][:12]} now)")


def _policy(mi: int):
    cfg, method = _W["cfg"], _W["cfg"]["methods"][mi]
    if mi not in _W["policies"]:
        folders = cfg.get("checkpoints", {})
        second = {option: folders.get(second_key(method.label, option)) for option in named_models(method)}
        if method.policy == "token":
            _check_checkpoint(method.label, folders.get(method.label), f"method {method.label}")
            for option, folder in second.items():
                _check_checkpoint(second_key(method.label, option), folder, f"the {option} of method {method.label}")
        _W["policies"][mi] = build_policy(method, _W["suite"], cfg["check_ar"], cfg["seed"], cfg.get("execute"),
                                          folders.get(method.label), cfg["device"], cfg["dtype"], cfg["action_space"],
                                          {k: v for k, v in second.items() if v})
    return _W["policies"][mi]


def _env_kwargs(policy) -> dict:
    """What the policy needs its environments built with (a camera policy: its frame size and cameras), {} for the
    defaults; environments are kept per (task, these), so methods with other frames get their own."""
    return dict(getattr(policy, "env_kwargs", None) or {})


def _env_key(task_name: str, kwargs: dict) -> tuple:
    return task_name, tuple(sorted(kwargs.items()))


def _slots(mi: int, task_name: str, b: int) -> list[tuple]:
    """b (environment, policy) pairs for lockstep rollouts: one environment instance and one per-episode policy
    state per slot; token policies share one model (TokenPolicy.spawn), the others are cheap to build again."""
    base = _policy(mi)
    envs = _W["slot_envs"] = _W.get("slot_envs", {})
    task, kw = _W["suite"].task(task_name), _env_kwargs(base)
    have = envs.setdefault(_env_key(task_name, kw), [])
    have += [task.make_env(**kw) for _ in range(b - len(have))]
    pols = _W["slots"].setdefault(mi, [base])
    while len(pols) < b:
        pols.append(base.spawn() if hasattr(base, "spawn") else build_policy(
            _W["cfg"]["methods"][mi], _W["suite"], False, _W["cfg"]["seed"]))
    return list(zip(have[:b], pols[:b]))


def run_unit(unit: tuple[int, str, tuple[int, ...]]):
    """Yield (episode row, decode rows) for each episode of the unit, as each finishes."""
    mi, task_name, episodes = unit
    cfg, suite = _W["cfg"], _W["suite"]
    method, task = cfg["methods"][mi], suite.task(task_name)
    b = min(cfg.get("batch_envs", 1), len(episodes))
    warm = 0 if mi in _W["warm"] or method.policy != "token" else WARMUP_CALLS
    if b == 1:
        policy = _policy(mi)
        kw = _env_kwargs(policy)
        key = _env_key(task_name, kw)
        if key not in _W["envs"]:
            _W["envs"][key] = task.make_env(**kw)
        env = _W["envs"][key]
        for e in episodes:
            seed = suite.seed(task_name, "eval", e)
            ep, decs = run_episode(env, policy, task, seed, _trace(mi, task, e, seed, policy), warmup_calls=warm,
                                   clock=_W["clock"])
            _W["warm"].add(mi)
            warm = 0
            yield _rows(mi, task_name, e, seed, ep, decs, 1)
        return
    runs = run_lockstep(_slots(mi, task_name, b), task, list(episodes), lambda e: suite.seed(task_name, "eval", e),
                        lambda e, seed, policy: _trace(mi, task, e, seed, policy), warm, clock=_W["clock"])
    for e, seed, ep, decs in runs:
        _W["warm"].add(mi)
        yield _rows(mi, task_name, e, seed, ep, decs, b)


def _trace(mi: int, task, episode: int, seed: int, policy):
    cfg = _W["cfg"]
    if not cfg["trace"]:
        return None
    from bench.execution.trace import EpisodeTrace  # rerun-sdk: about 0.5 s, imported only with --trace
    method = cfg["methods"][mi]
    path = Path(cfg["out"]) / "traces" / _safe(method.label) / f"{task.name}_ep{episode:03d}.rrd"
    return EpisodeTrace(path, f"{method.label}/{task.name}/{episode}", task.instruction,
                        {"method": method.label, "task": task.name, "episode": episode, "seed": seed},
                        has_camera=getattr(policy, "needs_image", False))


def _rows(mi, task_name, episode, seed, ep, decs, batch_envs):
    _crash_for_test(task_name, episode)
    method = _W["cfg"]["methods"][mi]
    key = {"method": method.label, "task": task_name, "episode": episode}
    ep = {"suite": _W["suite"].name, **key, "seed": seed, "decoder": method.alias or method.decoder,
          "family": get_decoder(method.decoder).family if method.policy == "token" else method.policy,
          "sigma": _sigma(method), "model": method.model, "options": json.dumps(method.opts),
          "action_tokens": _action_tokens(mi), **ep,
          "batch_envs": batch_envs, "decode_rows": len(decs), "worker_pid": os.getpid(),
          "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    return ep, [{**key, **d} for d in decs]


def _action_tokens(mi: int) -> str:
    """The method's action tokens: bins (256 per dimension and step) or fast (models/fast.py); "-" for a policy of
    no tokens (expert, random). Speedups divide by the AR row of the same tokens (bench.report.summary)."""
    pol = _W["policies"].get(mi)
    if pol is None or not hasattr(pol, "action_tok"):
        return "-"
    return pol.action_tok.kind


def _crash_for_test(task_name: str, episode: int) -> None:
    """Tests only (tests/bench/test_faults.py, tests/bench/test_executors.py): VLA_TEST_CRASH=TASK:EPISODE:MARKER
    SIGKILLs this worker process the first time that episode finishes (before its rows are returned), leaving the
    file MARKER so that its rerun goes through: how a lost worker is simulated. MARKER `always` kills it every time
    (workers that keep dying)."""
    spec = _W["cfg"].get("test_crash")        # the driver's VLA_TEST_CRASH, carried in the config to any executor
    if not spec:
        return
    task, ep, marker = spec.split(":", 2)
    if (task, int(ep)) == (task_name, episode) and (marker == "always" or not os.path.exists(marker)):
        if marker != "always":
            Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)


def _sigma(method) -> int | None:
    """The method's exit point with the decoder's default filled in (early_exit without sigma= runs at 16)."""
    if method.policy != "token":
        return None
    return get_decoder(method.decoder).resolve(None, **method.opts).get("sigma")


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", s)
