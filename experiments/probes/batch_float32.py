"""How often batching changes a token in float32 (--batch-envs B): on Meta-World prefixes from the scripted expert's
own states (every task, a few evaluation seeds), each method decodes every prefix as row i of a batch of B and alone
(batch 1), each time from the same per-episode policy state (same initial-guess seed); rows and tokens that differ
are counted. In float64 they never differ (tests/test_batched.py); in float32 a batched matmul may round in another
order than a batch-1 one, and a near-tie argmax can flip. Writes results/batch/float32_difference.{md,json}.

Usage: python -m experiments.probes.batch_float32 [--seeds 3] [--steps 64] [--every 4] [--out results/batch]"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from common.provenance import environment, footer
from bench.methods import parse_method
from bench.execution.policy import act_batch
from bench.execution.worker import build_policy
from suites import get_suite

METHODS = ("ar@teacher", "jacobi@teacher", "early_exit(sigma=1)@student")
BATCHES = (4, 16)


def prefixes(suite, seeds: int, steps: int, every: int) -> list[tuple]:
    """(task, episode seed, observation) on the expert's trajectories, every `every` steps."""
    bank = []
    for name in suite.tasks:
        task = suite.task(name)
        env = task.make_env()
        for e in range(seeds):
            seed = suite.seed(name, "eval", e)
            obs, _ = env.reset(seed=seed)
            expert = task.make_expert()
            expert.reset()
            for t in range(steps):
                if t % every == 0:
                    bank.append((task, seed, obs))
                obs, *_ = env.step(np.asarray(expert.act(obs), dtype=np.float32))
        env.close()
    return bank


def compare(policy, bank, b: int) -> dict:
    rows = tokens = rows_diff = tokens_diff = 0
    for start in range(0, len(bank) - b + 1, b):
        group = bank[start:start + b]
        slots = [policy.spawn() for _ in group]
        for p, (task, seed, _) in zip(slots, group):
            p.reset(task, seed)
        act_batch(slots, [obs for _, _, obs in group])
        batched = [p.last["token_ids"] for p in slots]
        for p, (task, seed, obs), ids in zip(slots, group, batched):
            p.reset(task, seed)
            p.act(obs)
            diff = int((p.last["token_ids"] != ids).sum())
            rows, tokens = rows + 1, tokens + ids.size
            rows_diff, tokens_diff = rows_diff + bool(diff), tokens_diff + diff
    return {"batch": b, "prefixes": rows, "tokens": tokens, "prefixes_differing": rows_diff,
            "tokens_differing": tokens_diff, "token_rate": tokens_diff / max(tokens, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=64)
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--out", default="results/batch")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    suite = get_suite("metaworld")
    t0 = time.time()
    bank = prefixes(suite, a.seeds, a.steps, a.every)
    results = {}
    for spec in METHODS:
        method = parse_method("metaworld", spec)
        policy = build_policy(method, suite, False, seed=0)
        results[method.label] = [compare(policy, bank, b) for b in BATCHES]
        print(method.label, results[method.label], file=sys.stderr, flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"command": "python -m experiments.probes.batch_float32 " + " ".join(argv if argv is not None else sys.argv[1:]),
              "prefixes": len(bank), "dtype": "float32", "results": results, "wall_s": time.time() - t0,
              "environment": environment(threads=1, device="cpu")}
    (out / "float32_difference.json").write_text(json.dumps(record, indent=2, default=str))
    lines = ["# Batched vs batch-1 decoding in float32 (Meta-World, shipped checkpoints)", "",
             f"{len(bank)} prefixes from the scripted expert's states ({a.seeds} evaluation seeds x every "
             f"{a.every}th of {a.steps} steps, all {len(suite.tasks)} tasks); each decoded as a row of a batch of B "
             "and alone, from the same policy state. In float64 no token differs (tests/test_batched.py).", "",
             "| method | B | prefixes | prefixes differing | tokens differing | token rate |", "|---|---|---|---|---|---|"]
    for label, rs in results.items():
        lines += [f"| {label} | {r['batch']} | {r['prefixes']} | {r['prefixes_differing']} | {r['tokens_differing']}"
                  f" / {r['tokens']} | {r['token_rate']:.4%} |" for r in rs]
    lines += ["", f"Command: `{record['command']}` ({record['wall_s']:.0f} s). {footer(record['environment'])}"]
    (out / "float32_difference.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
