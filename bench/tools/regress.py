"""Speed-regression baselines on recorded prefixes:  python -m bench.tools.regress {record,baseline,check}

- `record`: run the teacher (AR) on evaluation episodes and store the observations it decoded on (the prefixes) in
  results/regress/<suite>_prefixes.npz, so every later measurement uses the same, committed inputs.
- `baseline` (`make baseline`): recompute, per suite and method, the deterministic decode figures on those prefixes
  (mean and max iterations, mean fixed tokens, agreement with AR, and the iteration speedup = AR's forward passes
  (n-1) / the method's) and one side-by-side wall-clock speedup vs AR; write results/regress/baseline.json.
- `check` (`make bench-regress`): measure the wall-clock ratios again, side by side in one process, and fail when
  one falls more than --tolerance below the baseline.
"""
from __future__ import annotations

import argparse
import json
import statistics as st
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bench.execution.metrics import agreement, decode_metrics
from bench.execution.policy import TokenPolicy
from bench.methods import checkpoint_path, has_student, student_teacher
from common.cli import Parser, Refused, command, int_at_least, number_in, refusing
from common.paths import ROOT
from common.provenance import environment
from decoders import get_decoder
from models.checkpoint import load_checkpoint
from models.prefix import to_prefix
from suites import SUITES, get_suite

REGRESS = ROOT / "results" / "regress"
BASELINE = REGRESS / "baseline.json"
# (label, decoder, options, model): the methods every baseline holds. Exit points 1 and 2 are where ours bind (our
# chunks converge in <= 7 passes); init=prev is left out: these prefixes are every 5th call, not consecutive chunks.
METHODS = [("ar", "ar", {}, "teacher"), ("jacobi", "jacobi", {}, "teacher")] + \
    [(f"early_exit(sigma={s})", "early_exit", {"sigma": s}, "teacher") for s in (1, 2, 4, 8, 12, 16)] + \
    [("fastv(k=2,ratio=0.5)", "fastv", {"k": 2, "ratio": 0.5}, "teacher"),
     ("one_forward(sigma=1)", "one_forward", {"sigma": 1}, "teacher"), ("relaxed(tau=2)", "relaxed", {"tau": 2}, "teacher")]
STUDENT_METHODS = [("consistency", "jacobi", {}, "student"), ("ceed(sigma=16)", "early_exit", {"sigma": 16}, "student"),
                   ("ceed(sigma=8)", "early_exit", {"sigma": 8}, "student"),
                   ("ceed(sigma=2)", "early_exit", {"sigma": 2}, "student"),
                   ("ceed(sigma=1)", "early_exit", {"sigma": 1}, "student"),
                   ("one_forward(sigma=1)@student", "one_forward", {"sigma": 1}, "student"),
                   ("one_forward(sigma=2)@student", "one_forward", {"sigma": 2}, "student"),
                   ("relaxed(tau=2)@student", "relaxed", {"tau": 2}, "student")]
# the student trained for one_forward's fused pass (issue 25 item 5), where one is shipped for the suite's teacher
FUSED_METHODS = [("one_forward(sigma=1)@student_fused", "one_forward", {"sigma": 1}, "student_fused")]
# the discrete-diffusion policy (issue 45), where the suite ships one: its agreement is with the teacher's AR
DIFFUSION_METHODS = [("parallel@diffusion", "parallel", {}, "diffusion"),
                     ("mask_predict(steps=2)@diffusion", "mask_predict", {"steps": 2}, "diffusion"),
                     ("mask_predict(steps=4)@diffusion", "mask_predict", {"steps": 4}, "diffusion"),
                     ("block_diffusion(block=1,steps=1)@diffusion", "block_diffusion", {"block": 1, "steps": 1},
                      "diffusion")]
BATCH = 16


def prefixes_path(suite: str) -> Path:
    return REGRESS / f"{suite}_prefixes.npz"


def load_prefixes(suite: str) -> dict[str, np.ndarray]:
    p = prefixes_path(suite)
    if not p.is_file():
        raise FileNotFoundError(f"no recorded prefixes {p}; valid: record them first with "
                                f"`python -m bench.tools.regress record --suite {suite}`")
    return dict(np.load(p, allow_pickle=False))


def record_prefixes(suite_name: str, episodes: int, every: int) -> Path:
    """Observations of AR-teacher rollouts on evaluation episodes (every k-th policy call)."""
    suite = get_suite(suite_name)
    model, atok, itok, _ = load_checkpoint(checkpoint_path(suite_name, "teacher"), suite=suite_name)
    pol = TokenPolicy(model, atok, itok, "ar")
    rows: dict[str, list] = {"instruction": []}
    keys = pol.keys
    for k in keys:
        rows[k] = []
    for task in suite.tasks.values():
        env = task.make_env()
        for e in range(episodes):
            obs, _ = env.reset(seed=suite.seed(task.name, "eval", e))
            pol.reset(task)
            for step in range(0, task.max_steps, model.cfg.chunk):
                if (step // model.cfg.chunk) % every == 0:
                    rows["instruction"].append(itok.encode(task.instruction))
                    for k in keys:
                        rows[k].append(np.asarray(obs[k]))
                info = {}
                for a in pol.act(obs):
                    obs, _, term, trunc, info = env.step(a)
                    if info.get("success") or term or trunc:
                        break
                if info.get("success") or term or trunc:
                    break
        env.close()
    REGRESS.mkdir(parents=True, exist_ok=True)
    out = prefixes_path(suite_name)
    np.savez_compressed(out, **{k: np.stack(v) for k, v in rows.items()})
    return out


def _batches(pre: dict[str, np.ndarray], size: int = BATCH):
    for s in range(0, len(pre["instruction"]), size):
        yield to_prefix({k: v[s:s + size] for k, v in pre.items()})


def with_instruction_kv(model, prefix: dict) -> dict:
    """The prefix as a policy passes it: with the instruction's keys and values when the model can cache them (a
    policy computes them once per episode, so they are computed here outside any timing)."""
    if not hasattr(model, "encode_instruction"):
        return prefix
    with torch.inference_mode():
        return {**prefix, "instruction_kv": model.encode_instruction(prefix["instruction"])}


def methods_for(suite: str):
    # the prefixes are the teacher's observations: the student rows need a student distilled from that teacher
    of_teacher = [rows for name, rows in (("student", STUDENT_METHODS), ("student_fused", FUSED_METHODS))
                  if has_student(suite, name) and student_teacher(suite, name) == "teacher"]
    return METHODS + [m for rows in of_teacher for m in rows] + (DIFFUSION_METHODS if has_student(suite, "diffusion")
                                                                  else [])


def deterministic_figures(suite: str) -> dict[str, dict]:
    """Per method: mean/max iterations, mean fixed tokens, agreement with AR, iteration speedup (n-1)/iterations."""
    pre = load_prefixes(suite)
    models = {}
    out, ar_tokens = {}, None
    for label, dec, opts, model in methods_for(suite):
        if model not in models:
            models[model] = load_checkpoint(checkpoint_path(suite, model), suite=suite)[0]
        m = models[model]
        its, fixed, fixed_in, toks = [], [], [], []
        for b, batch in enumerate(_batches(pre)):
            o = dict(opts, **({"seed": b} if get_decoder(dec).iterative else {}))
            with torch.inference_mode():
                res, _, _ = get_decoder(dec).run(m, with_instruction_kv(m, batch), **o)
            mt = decode_metrics(res)
            its.append(mt["iterations"])
            fixed.append(mt["fixed_tokens"])
            fixed_in.append(mt["fixed_by_input"])
            toks.append(res.tokens)
        its, fixed, fixed_in, toks = np.concatenate(its), np.concatenate(fixed), np.concatenate(fixed_in), torch.cat(toks)
        if label == "ar":
            ar_tokens = toks
        n = m.tokens_per_chunk
        out[label] = {"model": model, "n": n, "iterations_mean": float(its.mean()), "iterations_max": int(its.max()),
                      "fixed_tokens_mean": float(fixed.mean()), "fixed_by_input_mean": float(fixed_in.mean()),
                      "agreement_ar": float(agreement(toks, ar_tokens).mean()),
                      "iteration_speedup": float((n - 1) / its.mean())}
    return out


def wall_speedups(suite: str, repeats: int = 3) -> dict[str, float]:
    """Median-latency speedup vs AR at batch 1 over the recorded prefixes, all methods in one process, interleaved
    call by call so that machine load affects every method alike."""
    torch.set_num_threads(1)
    pre = load_prefixes(suite)
    n_pre = min(len(pre["instruction"]), 48)
    singles = list(_batches({k: v[:n_pre] for k, v in pre.items()}, size=1))
    models = {mdl: load_checkpoint(checkpoint_path(suite, mdl), suite=suite)[0]
              for mdl in {m[3] for m in methods_for(suite)}}
    cached = {mdl: [with_instruction_kv(m, p) for p in singles] for mdl, m in models.items()}
    lat: dict[str, list[float]] = {m[0]: [] for m in methods_for(suite)}
    for r in range(repeats + 1):                       # the first round is the warm-up
        for i in range(len(singles)):
            for label, dec, opts, model in methods_for(suite):
                o = dict(opts, **({"seed": i} if get_decoder(dec).iterative else {}))
                t = time.perf_counter()
                with torch.inference_mode():           # as TokenPolicy.act runs every decoder
                    get_decoder(dec).run(models[model], cached[model][i], **o)
                if r:
                    lat[label].append(time.perf_counter() - t)
    ar = st.median(lat["ar"])
    return {label: ar / st.median(v) for label, v in lat.items()}


def make_baseline(suites: list[str]) -> dict:
    base = {"environment": environment(threads=1), "batch": BATCH, "suites": {}}
    for s in suites:
        figs = deterministic_figures(s)
        for label, sp in wall_speedups(s).items():
            figs[label]["wall_speedup"] = sp
        base["suites"][s] = figs
    REGRESS.mkdir(parents=True, exist_ok=True)
    BASELINE.write_text(json.dumps(base, indent=2) + "\n")
    return base


def baseline_table(base: dict) -> str:
    lines = ["| suite | method | model | iterations mean | max | fixed tokens | fixed by input | agreement ar | iteration speedup | "
             "wall speedup |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s, figs in base["suites"].items():
        for label, f in figs.items():
            lines.append(f"| {s} | {label} | {f['model']} | {f['iterations_mean']:.2f} | {f['iterations_max']} | "
                         f"{f['fixed_tokens_mean']:.2f} | {f.get('fixed_by_input_mean', float('nan')):.2f} | {f['agreement_ar']:.3f} | {f['iteration_speedup']:.2f}x | "
                         f"{f.get('wall_speedup', float('nan')):.2f}x |")
    return "\n".join(lines)


def check_wall(suites: list[str], tolerance: float) -> int:
    base = json.loads(BASELINE.read_text())
    bad = []
    for s in suites:
        now = wall_speedups(s)
        for label, sp in now.items():
            if label not in base["suites"].get(s, {}):
                bad.append(f"{s}/{label}: not in the baseline; regenerate it with `python -m bench.tools.regress baseline`")
                continue
            ref = base["suites"][s][label]["wall_speedup"]
            ok = sp >= ref * (1 - tolerance)
            print(f"{s:12s} {label:30s} baseline {ref:5.2f}x  now {sp:5.2f}x  {'ok' if ok else 'REGRESSED'}")
            if not ok:
                bad.append(f"{s}/{label}: {sp:.2f}x < {ref:.2f}x - {100 * tolerance:.0f}%")
    if bad:
        print("wall-clock speed regression:\n  " + "\n  ".join(bad), file=sys.stderr)
        return 1
    return 0


def parse_args(argv):
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=("record", "baseline", "check"))
    ap.add_argument("--suite", action="append", help="suite(s); default: every suite with a shipped teacher")
    ap.add_argument("--episodes", type=int_at_least(1), default=2, help="record: evaluation episodes per task")
    ap.add_argument("--every", type=int_at_least(1), default=5, help="record: keep every k-th policy call")
    ap.add_argument("--tolerance", type=number_in(0, 1, hi_open=True), default=0.15)
    return ap.parse_args(argv)


def check_suites(a) -> list[str]:
    """The suites to work on, each with what the command needs: a teacher (record), and recorded prefixes (baseline,
    check) and a baseline holding the suite (check)."""
    shipped = [s for s in SUITES if (checkpoint_path(s, "teacher") / "config.json").is_file()]
    for s in a.suite or []:
        if s not in shipped:
            raise Refused(f"--suite {s!r} is not a suite with a shipped teacher", ", ".join(shipped))
    # record needs only a teacher; baseline and check also need the recorded prefixes
    suites = a.suite or [s for s in shipped if a.command == "record" or prefixes_path(s).is_file()]
    for s in suites if a.command != "record" else []:
        if not prefixes_path(s).is_file():
            load_prefixes(s)                                        # refuses, saying how to record them
    if a.command == "check":
        if not BASELINE.is_file():
            raise Refused(f"no baseline at {BASELINE}", "make one with `python -m bench.tools.regress baseline`")
        held = json.loads(BASELINE.read_text()).get("suites", {})
        for s in suites:
            if s not in held:
                raise Refused(f"the baseline {BASELINE} holds no suite {s!r}", f"{', '.join(held) or 'none'}, or "
                              "regenerate it with `python -m bench.tools.regress baseline`")
    return suites


@command
def main(argv=None) -> int:
    a = parse_args(argv)
    with refusing():
        suites = check_suites(a)
    if a.command == "record":
        for s in suites:
            print(f"recorded {record_prefixes(s, a.episodes, a.every)}")
        return 0
    if a.command == "baseline":
        base = make_baseline(suites)
        print(baseline_table(base))
        return 0
    return check_wall(suites, a.tolerance)


if __name__ == "__main__":
    sys.exit(main())
