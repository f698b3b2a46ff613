"""The benchmark runner: python -m bench.run --suite metaworld --decoder early_exit --sigma 8

Runs every (method, task, episode) on the same evaluation episodes (seeds from the suite, disjoint from the
demonstrations), process-parallel (--workers, --batch-envs; --executor ray on a cluster), and writes one folder per run: episodes.parquet, decodes.parquet, meta.json,
summary.md / summary.csv, plots, and with --trace one Rerun .rrd per episode. See --list for what exists.

Exit status: 0 the run is complete; 2 bad input, refused in one line before anything is written (a folder another
run holds, a checkpoint changed since the run being resumed started); 1 a fault stopped the run (worker processes
that keep dying, a checkpoint changed under it, a full disk): one line says what, the finished episodes are kept and
--resume completes it; 130 interrupted (Ctrl-C), --resume completes it.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from bench.execution.executors import EXECUTORS, WorkersLost, connect, execute, make_units
from bench.execution.journal import Journal, hold_run_folder, is_disk_full
from bench.execution.latency import ALIGNS, EXECUTIONS, load_profiles
from bench.execution.worker import WARMUP_CALLS, CheckpointChanged
from bench.methods import PRESETS, checkpoint_path, make_method, parse_method, preset, shipped_checkpoints
from bench.report.summary import write_summary
from bench.report.tokens import write_tokens
from bench.validate import (
    check_args,
    check_checkpoints_unchanged,
    check_clock_args,
    check_executor,
    check_models,
    check_run_folder,
    checkpoint_hashes,
)
from common.cli import Parser, command, int_at_least, number_in, one_line, refusing
from common.files import atomic_write_text
from common.provenance import environment
from decoders import REGISTRY
from models.checkpoint import suite_names
from models.device import add_device_args, check_device
from models.hf import ACTION_SPACES, HF_FORMAT
from suites import SUITES, get_suite
from suites.quiet import set_verbose


def list_everything() -> str:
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
    lines.append("  consistency: jacobi on the suite's `student` (CEED without exit); ceed: early_exit on the `student`, "
                 "at the suite's default exit point (below; the seed's is 16)")
    lines.append("  expert, random: the scripted expert / uniform random actions (same policy interface)")
    lines.append("presets: bench (the comparison table), frontier (every decoder family at 1, 2 and 4 forward calls "
                 "per chunk, beside AR), table7 (exit points x teacher/student)")
    lines.append("latency profiles (--latency profile:NAME; bench/execution/latency_profiles.json):")
    for name, prof in load_profiles().items():
        lines.append(f"  {name}{f' ({prof.suite} only)' if prof.suite else ''}: prefill {1e3 * prof.prefill_s:.1f} "
                     f"ms, step {1e3 * prof.step_s:.1f} ms, block {1e3 * prof.block_s:.1f} ms; "
                     f"{prof.source[:90]}...")
    lines.append("checkpoints shipped (--model NAME or 'METHOD@NAME'):")
    shipped = shipped_checkpoints()
    for suite in SUITES:
        names = suite_names(suite)
        lines += [f"  {s}/{name}: {text}" for s, name, text in shipped if s == suite]
        for role, why in names.get("defaults", {}).items():
            lines.append(f"  {suite} default {role}: {why}")
        if "ceed_sigma" in names:
            lines.append(f"  {suite} ceed exit point: sigma={names['ceed_sigma']}: {names.get('ceed_sigma_why', '')}")
        if names.get("aliases"):
            lines.append(f"  {suite} other names (former or shared): "
                         + ", ".join(f"{a} = {b}" for a, b in names["aliases"].items()))
    return "\n".join(lines)


def parse_args(argv):
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="metaworld")
    ap.add_argument("--decoder", help="a decoder, consistency, ceed, expert or random (see --list; default ar)")
    ap.add_argument("--preset", help="a list of methods instead of one decoder: " + " | ".join(PRESETS))
    ap.add_argument("--methods", nargs="+", metavar="METHOD",
                    help="explicit methods, as the tables label them: 'ar@teacher' 'early_exit(sigma=8)@student' "
                         "'jacobi@PATH' (quote the parentheses)")
    ap.add_argument("--sigma", type=int, help="early exit point (early_exit, ceed)")
    ap.add_argument("--init", help="Jacobi initial guess: random | zeros")
    ap.add_argument("--fastv-k", type=int, help="FastV layer K")
    ap.add_argument("--fastv-ratio", type=float,
                    help="FastV share of visual tokens pruned (image tokens, or all perception tokens without a camera)")
    ap.add_argument("--model", help="teacher | student | a checkpoint folder (default: see --list)")
    ap.add_argument("--tasks", help="comma-separated task names (default: all tasks of the suite)")
    ap.add_argument("--episodes", type=int_at_least(1), default=10, help="evaluation episodes per task")
    ap.add_argument("--first-episode", type=int_at_least(0), default=0)
    ap.add_argument("--seed", type=int, default=0, help="policy seed (Jacobi's random initial guesses)")
    ap.add_argument("--out", help="run folder (default runs/<suite>/<date>_<decoder>)")
    ap.add_argument("--workers", type=int_at_least(0, " (0: one per core)"), default=0,
                    help="parallel episode processes (0 = all cores); with --executor ray --address, how many units "
                         "the episodes of one (method, task) are split into at --batch-envs > 1")
    ap.add_argument("--batch-envs", type=int_at_least(1), default=1, metavar="B",
                    help="environments each worker steps in lockstep, their prefixes decoded as one batch (default 1)")
    ap.add_argument("--executor", choices=EXECUTORS, default="pool",
                    help="pool: processes on this machine; ray: Ray tasks (needs the [ray] extra)")
    ap.add_argument("--address", help="--executor ray: an existing cluster's address (default: a local cluster "
                                      "started for the run with --workers CPUs)")
    ap.add_argument("--threads", type=int_at_least(1), default=1,
                    help="torch threads per worker (1: several threads per process oversubscribe a loaded machine)")
    ap.add_argument("--execute", type=int_at_least(1, ", at most the chunk of every method"), metavar="K",
                    help="execute only the first K actions of each decoded chunk, then decode again (receding "
                         "horizon; default: the whole chunk, as the seed)")
    ap.add_argument("--latency", default="none", metavar="MODEL",
                    help="how long a call takes in simulated time: none (the world waits, no clock: default) | "
                         "measured (its wall time) | profile:NAME (from its forward calls at a named model and "
                         "device's costs: bench/execution/latency_profiles.json)")
    ap.add_argument("--latency-scale", type=number_in(0), metavar="S",
                    help="multiply every call's latency by S (default 1; 0: zero latency)")
    ap.add_argument("--control-hz", type=number_in(0, lo_open=True), metavar="F",
                    help="control rate, env steps per second (default: the suite's own: metaworld 80, libero_long 20)")
    ap.add_argument("--execution", choices=EXECUTIONS, default="sync",
                    help="sync: the world waits for each call (default) | async: it executes the previous chunk, "
                         "then holds, while the next is computed (needs --latency)")
    ap.add_argument("--align", choices=ALIGNS,
                    help="--execution async: a new chunk starts at its first action (start, default) or with its "
                         "first d stale actions dropped (time)")
    ap.add_argument("--trace", action="store_true", help="write one Rerun .rrd per episode")
    ap.add_argument("--check-ar", action="store_true", help="also decode with AR on every prefix (agreement, L1)")
    ap.add_argument("--resume", action="store_true", help="complete an interrupted run in --out")
    ap.add_argument("--list", action="store_true", help="list suites, tasks, decoders and their options")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--verbose", action="store_true",
                    help="also show robosuite's INFO and WARNING lines (dropped by default; its errors always show)")
    add_device_args(ap, "every token model")
    ap.add_argument("--action-space", default="bins",
                    help="`transformers` models only: bins (logits restricted to the 256 action ids) | vocab (argmax "
                         "over the whole vocabulary as OpenVLA; non-action ids are counted per decode)")
    return ap.parse_args(argv)


def resolve_methods(a) -> list:
    if a.preset and a.methods:
        raise ValueError("--preset with --methods; valid: one of them, not both")
    if a.preset:
        return preset(a.preset, a.suite, a.model)
    if a.methods:
        ms = [parse_method(a.suite, spec) for spec in a.methods]
        if len({m.label for m in ms}) < len(ms):
            raise ValueError(f"--methods names a method twice (labels {[m.label for m in ms]}); valid: each method "
                             "once (two checkpoint folders with the same name need different names)")
        return ms
    opts = {k: v for k, v in (("sigma", a.sigma), ("init", a.init), ("k", a.fastv_k), ("ratio", a.fastv_ratio))
            if v is not None}
    return [make_method(a.suite, a.decoder or "ar", opts, a.model)]


@command
def main(argv=None) -> int:
    a = parse_args(sys.argv[1:] if argv is None else argv)
    if a.verbose:          # for this process and the workers it starts (suites.quiet: they inherit the environment)
        set_verbose()
    if a.list:
        print(list_everything())
        return 0
    # everything checkable is checked before the run folder exists (bench.validate); a refusal is one line, exit 2
    suite, tasks = check_args(a)
    clock = check_clock_args(a, suite)
    with refusing():
        methods = resolve_methods(a)
    with refusing():
        check_model_options(a, methods)
    out = Path(a.out or f"runs/{a.suite}/{time.strftime('%Y%m%d-%H%M%S')}_{a.preset or ('methods' if a.methods else a.decoder or 'ar')}")
    check_executor(a)
    check_run_folder(a, out, [m.label for m in methods], clock)
    checkpoints = check_models(suite, methods, a.execute)
    hashes = checkpoint_hashes(checkpoints)            # each folder once, however many methods share it
    if a.resume:
        check_checkpoints_unchanged(out, checkpoints, hashes)
    workers = a.workers or os.cpu_count() or 1
    disconnect = connect(a.executor, a.address, workers, a.threads)    # a cluster that is not there: refused here
    try:
        out.mkdir(parents=True, exist_ok=True)
        lock = hold_run_folder(out)        # a second run into this folder is refused here, before it writes anything
        try:
            return _run(a, argv, out, suite, tasks, methods, checkpoints, hashes, workers, clock)
        except OSError as e:
            if not is_disk_full(e):
                raise
            return _stopped(*_disk_full(out, e))
        finally:
            lock.release()
    finally:
        disconnect()


def _run(a, argv, out: Path, suite, tasks, methods, checkpoints: dict, hashes: dict, workers: int,
         clock: dict | None = None) -> int:
    """The run itself, in a folder this process holds: the journal, meta.json, the episodes, Parquet, summary. A
    fault during the run (workers that keep dying, a checkpoint changed under it, a full disk) stops it with one
    line and exit status 1; what was journalled is kept and `--resume` completes it."""
    config = {"suite": a.suite, "tasks": tasks, "episodes": a.episodes, "first_episode": a.first_episode,
              "seed": a.seed, "methods": [m.label for m in methods], "check_ar": a.check_ar, "trace": a.trace,
              "workers": workers, "threads_per_worker": a.threads, "execute": a.execute, "device": a.device,
              "dtype": a.dtype, "action_space": a.action_space, "warmup_calls": WARMUP_CALLS,
              "batch_envs": a.batch_envs, "executor": a.executor, "address": a.address,
              "clock": clock,          # the latency model and execution mode (bench.execution.latency); None: none
              "argv": sys.argv[1:] if argv is None else argv}
    meta_path = out / "meta.json"
    journal = Journal(out)
    done = journal.done()
    # episode-major: an interrupted run holds about as many episodes of every task for every method (a valid, smaller
    # paired comparison), not the first tasks only
    jobs = [(mi, t, e) for e in range(a.first_episode, a.first_episode + a.episodes) for t in tasks
            for mi, m in enumerate(methods) if (m.label, t, e) not in done]
    meta = {"config": config, "environment": environment(threads=a.threads, device=a.device),
            "seeds": {t: [suite.seed(t, "eval", e) for e in range(a.first_episode, a.first_episode + a.episodes)]
                      for t in tasks},
            "models": {m.label: _model_record(a.suite, m) for m in methods}, "checkpoint_sha256": hashes,
            "cluster": {}, "status": "running"}
    atomic_write_text(meta_path, json.dumps(meta, indent=2, default=str))
    print(f"{out}: {len(methods)} method(s) x {len(tasks)} task(s) x {a.episodes} episode(s); "
          f"{len(done)} done, {len(jobs)} to run on {workers} worker(s)"
          + (f" x {a.batch_envs} environments" if a.batch_envs > 1 else "") + f" ({a.executor})")
    for m in methods:
        print(f"  {m.label}: model {m.model} ({checkpoint_path(a.suite, m.model) if m.policy == 'token' else '-'})")
    # run_id: a Ray worker process outlives a run and rebuilds its state for the next; test_crash: tests only
    # (bench.execution.worker._crash_for_test), carried in the config so that it reaches workers of any executor
    wcfg = {**config, "methods": methods, "out": str(out), "checkpoints": checkpoints, "checkpoint_sha256": hashes,
            "run_id": f"{out.resolve()}@{time.time()}", "test_crash": os.environ.get("VLA_TEST_CRASH")}
    status, fault = "error", None          # what meta.json says when a bug stops the run
    t0 = time.perf_counter()
    try:
        execute(make_units(jobs, a.batch_envs, workers), wcfg, workers, journal, len(jobs), meta["cluster"],
                a.executor, a.address)
        status = "complete"
    except KeyboardInterrupt:
        status = "interrupted"
        print("\ninterrupted: finished episodes are saved; run again with --resume to complete", file=sys.stderr)
    except WorkersLost as e:
        status, fault = "workers_lost", (str(e), AFTER_WORKERS_LOST)
    except CheckpointChanged as e:
        status, fault = "checkpoint_changed", (str(e), AFTER_CHECKPOINT_CHANGED)
    except OSError as e:
        if not is_disk_full(e):
            raise
        status, fault = "disk_full", _disk_full(out, e)
    finally:
        # the Parquet copy and meta.json, after a bug too; on a full disk they may not fit, the journal has the rows
        try:
            journal.compact()
            meta.update(status=status, wall_s=time.perf_counter() - t0, episodes_done=len(journal.episodes))
            atomic_write_text(meta_path, json.dumps(meta, indent=2, default=str))
        except OSError as e:
            if not is_disk_full(e):
                raise
            status, fault = "disk_full", fault or _disk_full(out, e)
    if fault is not None:
        return _stopped(*fault, len(journal.episodes))
    if status == "complete":
        print(write_summary(out, meta, with_plots=not a.no_plots))
        tokens = write_tokens(out, meta)             # a run with FAST rows: both tokenizations side by side
        if tokens is not None:
            print(f"\n{tokens.read_text()}")
    return 0 if status == "complete" else 130


AFTER_WORKERS_LOST = ("--resume to complete it (workers that keep dying: look for why, e.g. memory (dmesg) or a "
                      "crashing simulator)")
AFTER_CHECKPOINT_CHANGED = "the checkpoint the run started with, then --resume; or another --out"


def _disk_full(out: Path, e: OSError) -> tuple[str, str]:
    return (f"cannot write in {out} ({os.strerror(e.errno)})",
            "free space there (or copy the folder to a larger disk), then --resume")


def _stopped(what: str, valid: str, saved: int | None = None) -> int:
    """A fault during the run, in one line: what happened, what is kept, what to do; exit status 1 (2 is bad input,
    found before any work)."""
    kept = f"; the run stops, its {saved} finished episode(s) are saved" if saved is not None else "; the run stops"
    print(f"error: {one_line(what)}{kept} — valid: {valid}", file=sys.stderr)
    return 1


def check_model_options(a, methods) -> None:
    """--device / --dtype / --action-space, before any episode: a valid value, CUDA present when asked for, and the
    whole-vocabulary action space only on `transformers` checkpoints (ours have 256 action tokens, nothing else)."""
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
