"""The benchmark runner: python -m bench.run --suite metaworld --decoder early_exit --sigma 8

Runs every (method, task, episode) on the same evaluation episodes (seeds from the suite, disjoint from the
demonstrations), process-parallel, and writes one folder per run: episodes.parquet, decodes.parquet, meta.json,
summary.md / summary.csv, plots, and with --trace one Rerun .rrd per episode. See --list for what exists.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import resource
import sys
import time
from pathlib import Path

from tqdm import tqdm

from .env_info import environment
from .journal import Journal
from .methods import ALIASES, checkpoint_path, make_method, parse_method, preset, shipped_checkpoints

WARMUP_CALLS = 3
_W: dict = {}      # per-worker state: config, envs by task, policies by method (built once per worker)


def _init_worker(cfg: dict) -> None:
    import torch
    torch.set_num_threads(cfg["threads_per_worker"])
    from suites import get_suite
    _W.clear()
    _W.update(cfg=cfg, suite=get_suite(cfg["suite"]), envs={}, policies={}, warm=set())


def build_policy(method, suite, check_ar: bool, seed: int, execute: int | None = None, device: str = "cpu",
                 dtype: str = "float32", action_space: str = "bins"):
    from .policy import ExpertPolicy, RandomPolicy, TokenPolicy
    if method.policy == "expert":
        return ExpertPolicy()
    if method.policy == "random":
        return RandomPolicy(suite.action_dim, chunk=4, seed=seed)
    from models.checkpoint import load_checkpoint
    from models.device import DTYPES
    # FastV reads attention probabilities: a `transformers` model is loaded with eager attention for it
    model, atok, itok, _ = load_checkpoint(checkpoint_path(suite.name, method.model), suite=suite.name,
                                           action_dim=suite.action_dim, device=device, dtype=DTYPES[dtype],
                                           attn="eager" if method.decoder == "fastv" else None)
    if getattr(model, "is_hf", False):
        model.action_space = action_space
    return TokenPolicy(model, atok, itok, method.decoder, method.opts, check_ar=check_ar, seed=seed,
                       name=method.label, execute=execute)


def run_job(job: tuple[int, str, int]) -> tuple[dict, list[dict]]:
    from .rollout import run_episode
    mi, task_name, episode = job
    cfg, suite = _W["cfg"], _W["suite"]
    method = cfg["methods"][mi]
    task = suite.task(task_name)
    if task_name not in _W["envs"]:
        _W["envs"][task_name] = task.make_env()
    if mi not in _W["policies"]:
        _W["policies"][mi] = build_policy(method, suite, cfg["check_ar"], cfg["seed"], cfg.get("execute"),
                                          cfg["device"], cfg["dtype"], cfg["action_space"])
    policy, env = _W["policies"][mi], _W["envs"][task_name]
    seed = suite.seed(task_name, "eval", episode)
    trace = None
    if cfg["trace"]:
        from .trace import EpisodeTrace
        path = Path(cfg["out"]) / "traces" / _safe(method.label) / f"{task_name}_ep{episode:03d}.rrd"
        trace = EpisodeTrace(path, f"{method.label}/{task_name}/{episode}", task.instruction,
                             {"method": method.label, "task": task_name, "episode": episode, "seed": seed},
                             has_camera=getattr(policy, "needs_image", False))
    warm = 0 if mi in _W["warm"] or method.policy != "token" else WARMUP_CALLS
    ep, decs = run_episode(env, policy, task, seed, trace, warmup_calls=warm)
    _W["warm"].add(mi)
    key = {"method": method.label, "task": task_name, "episode": episode}
    ep = {"suite": suite.name, **key, "seed": seed, "decoder": method.alias or method.decoder,
          "sigma": method.opts.get("sigma"), "model": method.model, "options": json.dumps(method.opts), **ep,
          "worker_pid": os.getpid(), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    return ep, [{**key, **d} for d in decs]


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", s)


def list_everything() -> str:
    from decoders import REGISTRY
    from suites import SUITES, get_suite
    lines = ["suites and tasks:"]
    for name in SUITES:
        try:
            s = get_suite(name)
            lines.append(f"  {name}: " + ", ".join(s.tasks))
        except Exception as e:  # noqa: BLE001  (a suite that cannot load here is listed with its reason)
            lines.append(f"  {name}: (unavailable: {type(e).__name__}: {e})")
    lines.append("decoders and options:")
    for name, d in sorted(REGISTRY.items()):
        opts = "; ".join(f"{k} ({o.valid}, default {o.default})" for k, o in d.options.items()) or "no options"
        lines.append(f"  {name}: {d.help}. Options: {opts}")
    for name, (dec, opts, model) in ALIASES.items():
        lines.append(f"  {name}: {dec} {opts or ''} on the {model} (consistency-distilled) checkpoint")
    lines.append("  expert, random: the scripted expert / uniform random actions (same policy interface)")
    lines.append("presets: bench (the comparison table), table7 (exit points x teacher/student)")
    lines.append("checkpoints shipped (--model NAME or 'METHOD@NAME'; `student` is the one consistency and ceed use):")
    lines += [f"  {suite}/{name}: {text}" for suite, name, text in shipped_checkpoints()]
    return "\n".join(lines)


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="metaworld")
    ap.add_argument("--decoder", default="ar", help="a decoder, consistency, ceed, expert or random (see --list)")
    ap.add_argument("--preset", help="a list of methods instead of one decoder: bench | table7")
    ap.add_argument("--methods", nargs="+", metavar="METHOD",
                    help="explicit methods, as the tables label them: 'ar@teacher' 'early_exit(sigma=8)@student' "
                         "'jacobi@PATH' (quote the parentheses)")
    ap.add_argument("--sigma", type=int, help="early exit point (early_exit, ceed)")
    ap.add_argument("--init", help="Jacobi initial guess: random | zeros")
    ap.add_argument("--fastv-k", type=int, help="FastV layer K")
    ap.add_argument("--fastv-ratio", type=float, help="FastV share of perception tokens pruned")
    ap.add_argument("--model", help="teacher | student | a checkpoint folder (default: see --list)")
    ap.add_argument("--tasks", help="comma-separated task names (default: all tasks of the suite)")
    ap.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task")
    ap.add_argument("--first-episode", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0, help="policy seed (Jacobi's random initial guesses)")
    ap.add_argument("--out", help="run folder (default runs/<suite>/<date>_<decoder>)")
    ap.add_argument("--workers", type=int, default=0, help="parallel episode processes (0 = all cores)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads per worker (1: several threads per process oversubscribe a loaded machine)")
    ap.add_argument("--execute", type=int, metavar="K",
                    help="execute only the first K actions of each decoded chunk, then decode again (receding "
                         "horizon; default: the whole chunk, as the seed)")
    ap.add_argument("--trace", action="store_true", help="write one Rerun .rrd per episode")
    ap.add_argument("--check-ar", action="store_true", help="also decode with AR on every prefix (agreement, L1)")
    ap.add_argument("--resume", action="store_true", help="complete an interrupted run in --out")
    ap.add_argument("--list", action="store_true", help="list suites, tasks, decoders and their options")
    ap.add_argument("--no-plots", action="store_true")
    from models.device import add_device_args
    add_device_args(ap, "every token model")
    ap.add_argument("--action-space", default="bins",
                    help="`transformers` models only: bins (logits restricted to the 256 action ids) | vocab (argmax "
                         "over the whole vocabulary as OpenVLA; non-action ids are counted per decode)")
    return ap.parse_args(argv)


def resolve_methods(a) -> list:
    if a.preset and a.methods:
        raise ValueError("pass --preset or --methods, not both")
    if a.preset:
        return preset(a.preset, a.suite, a.model)
    if a.methods:
        ms = [parse_method(a.suite, spec) for spec in a.methods]
        if len({m.label for m in ms}) < len(ms):
            raise ValueError(f"--methods names a method twice (labels {[m.label for m in ms]}); two checkpoint "
                             "folders with the same name need different names")
        return ms
    opts = {k: v for k, v in (("sigma", a.sigma), ("init", a.init), ("k", a.fastv_k), ("ratio", a.fastv_ratio))
            if v is not None}
    return [make_method(a.suite, a.decoder, opts, a.model)]


def main(argv=None) -> int:
    a = parse_args(sys.argv[1:] if argv is None else argv)
    if a.list:
        print(list_everything())
        return 0
    from suites import get_suite
    try:
        suite = get_suite(a.suite)
        tasks = a.tasks.split(",") if a.tasks else list(suite.tasks)
        for t in tasks:
            suite.task(t)
        if a.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {a.episodes}")
        for t in tasks:                                        # validates the episode range (fixed init states)
            suite.seed(t, "eval", a.first_episode)
            suite.seed(t, "eval", a.first_episode + a.episodes - 1)
        methods = resolve_methods(a)
        if a.execute is not None:
            check_execute(a.suite, methods, a.execute)
        check_model_options(a, methods)
    except (KeyError, ValueError, FileNotFoundError) as e:
        print(f"error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    out = Path(a.out or f"runs/{a.suite}/{time.strftime('%Y%m%d-%H%M%S')}_{a.preset or ('methods' if a.methods else a.decoder)}")
    if (out / "episodes.jsonl").exists() and not a.resume:
        print(f"error: {out} already holds a run; pass --resume to complete it or choose another --out",
              file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    workers = a.workers or os.cpu_count() or 1
    config = {"suite": a.suite, "tasks": tasks, "episodes": a.episodes, "first_episode": a.first_episode,
              "seed": a.seed, "methods": [m.label for m in methods], "check_ar": a.check_ar, "trace": a.trace,
              "workers": workers, "threads_per_worker": a.threads, "execute": a.execute, "device": a.device,
              "dtype": a.dtype, "action_space": a.action_space, "warmup_calls": WARMUP_CALLS, "argv": sys.argv[1:] if argv is None else argv}
    meta_path = out / "meta.json"
    if a.resume and meta_path.exists():
        old = json.loads(meta_path.read_text())["config"]
        if old["suite"] != a.suite or old["methods"] != config["methods"] or old.get("execute") != a.execute:
            print(f"error: --resume with another suite, method list or --execute than the run in {out} "
                  f"(was {old['suite']}: {old['methods']}, execute {old.get('execute')})", file=sys.stderr)
            return 2
        was = {k: old.get(k, d) for k, d in (("device", "cpu"), ("dtype", "float32"), ("action_space", "bins"))}
        if was != {k: config[k] for k in was}:      # rows of two devices or dtypes in one table would not compare
            print(f"error: --resume with another --device, --dtype or --action-space than the run in {out} "
                  f"(was {was}); valid: the same as that run", file=sys.stderr)
            return 2
    journal = Journal(out)
    done = journal.done()
    # episode-major: an interrupted run holds about as many episodes of every task for every method (a valid, smaller
    # paired comparison), not the first tasks only
    jobs = [(mi, t, e) for e in range(a.first_episode, a.first_episode + a.episodes) for t in tasks
            for mi, m in enumerate(methods) if (m.label, t, e) not in done]
    meta = {"config": config, "environment": environment(threads=a.threads, device=a.device),
            "seeds": {t: [suite.seed(t, "eval", e) for e in range(a.first_episode, a.first_episode + a.episodes)]
                      for t in tasks},
            "models": {m.label: _model_record(a.suite, m) for m in methods}, "status": "running"}
    meta_path.write_text(json.dumps(meta, indent=2, default=str))
    print(f"{out}: {len(methods)} method(s) x {len(tasks)} task(s) x {a.episodes} episode(s); "
          f"{len(done)} done, {len(jobs)} to run on {workers} worker(s)")
    for m in methods:
        print(f"  {m.label}: model {m.model} ({checkpoint_path(a.suite, m.model) if m.policy == 'token' else '-'})")
    wcfg = {**config, "methods": methods, "out": str(out)}
    status = "complete"
    t0 = time.perf_counter()
    try:
        _execute(jobs, wcfg, workers, journal)
    except KeyboardInterrupt:
        status = "interrupted"
        print("\ninterrupted: finished episodes are saved; run again with --resume to complete", file=sys.stderr)
    finally:
        journal.compact()
        meta.update(status=status, wall_s=time.perf_counter() - t0, episodes_done=len(journal.episodes))
        meta_path.write_text(json.dumps(meta, indent=2, default=str))
    if status == "complete":
        from .summary import write_summary
        print(write_summary(out, meta, with_plots=not a.no_plots))
    return 0 if status == "complete" else 130


def _execute(jobs, wcfg, workers, journal) -> None:
    bar = tqdm(total=len(jobs), desc="episodes", mininterval=1)
    if workers == 1:
        _init_worker(wcfg)
        results = map(run_job, jobs)
        for ep, decs in results:
            journal.append(ep, decs)
            bar.update()
        bar.close()
        return
    ctx = mp.get_context("spawn")         # fresh interpreters: no forked torch thread pools or MuJoCo contexts
    with ctx.Pool(workers, initializer=_init_worker, initargs=(wcfg,), maxtasksperchild=None) as pool:
        n = 0
        for ep, decs in pool.imap_unordered(run_job, jobs, chunksize=1):
            journal.append(ep, decs)
            bar.update()
            n += 1
            if n % 50 == 0:
                journal.compact()
    bar.close()


def check_execute(suite: str, methods, k: int) -> None:
    """--execute K must fit every token method's chunk; checked before any episode runs (the policy's own check,
    read from each checkpoint's config without loading its weights)."""
    from .policy import check_execute as check
    for m in methods:
        if m.policy == "token":
            check(k, json.loads((checkpoint_path(suite, m.model) / "config.json").read_text())["model"]["chunk"], m.label)


def check_model_options(a, methods) -> None:
    """--device / --dtype / --action-space, before any episode: a valid value, CUDA present when asked for, and the
    whole-vocabulary action space only on `transformers` checkpoints (ours have 256 action tokens, nothing else)."""
    from models.device import check_device
    from models.hf import ACTION_SPACES, HF_FORMAT
    check_device(a.device, a.dtype)
    if a.action_space not in ACTION_SPACES:
        raise ValueError(f"--action-space {a.action_space!r} is unknown; valid: {', '.join(ACTION_SPACES)}")
    if a.action_space == "vocab":
        for m in methods:
            if m.policy == "token" and json.loads((checkpoint_path(a.suite, m.model) / "config.json").read_text()
                                                  ).get("format") != HF_FORMAT:
                raise ValueError(f"--action-space vocab: method {m.label} is not a `transformers` checkpoint; "
                                 "valid: --action-space bins, or only models trained with --arch")


def _model_record(suite: str, m) -> dict:
    if m.policy != "token":
        return {"policy": m.policy}
    path = checkpoint_path(suite, m.model)
    rec = {"path": str(path), "decoder": m.decoder, "options": m.opts}
    try:
        cfg = json.loads((path / "config.json").read_text())
        rec.update(model=cfg["model"], record={k: v for k, v in cfg["record"].items() if k != "history"})
    except (OSError, KeyError, json.JSONDecodeError) as e:
        rec["error"] = str(e)
    return rec


if __name__ == "__main__":
    sys.exit(main())
