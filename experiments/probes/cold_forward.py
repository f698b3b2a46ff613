"""Why a sigma = 1 call in the loop costs more than its prefill + block timed back to back (issue 25's ceiling gap).

    python -m experiments.probes.cold_forward [--suite metaworld] [--repeats 5] > results/ceiling/cold_forward.md

On the committed regression prefixes (results/regress/), the student's sigma = 1 call (prefill + one block pass) is
timed in three conditions, interleaved call by call so that machine load affects all alike: right after the same
call (back to back, as the calibration), right after a cache flush (writing a 64 MB array, twice the L3 here), and
right after a chunk's worth of simulator steps of one of the suite's environments (as in the loop). 1 torch thread.
"""
from __future__ import annotations

import argparse
import statistics as st
import sys
import time
from pathlib import Path

import numpy as np
import torch

from common.provenance import environment
from models.checkpoint import checkpoint_path
from bench.tools.regress import _batches, load_prefixes, with_instruction_kv
from decoders import get_decoder
from models.checkpoint import load_checkpoint
from suites import get_suite


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="metaworld")
    ap.add_argument("--model", default="student")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--prefixes", type=int, default=48)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    model = load_checkpoint(checkpoint_path(a.suite, a.model), suite=a.suite)[0]
    pre = load_prefixes(a.suite)
    singles = [with_instruction_kv(model, p) for p in _batches({k: v[:a.prefixes] for k, v in pre.items()}, size=1)]
    suite = get_suite(a.suite)
    task = next(iter(suite.tasks.values()))
    env = task.make_env()
    env.reset(seed=suite.seed(task.name, "eval", 0))
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    flush = np.zeros(64 * 2**20 // 8)

    def sim_steps():
        for _ in range(model.cfg.chunk):
            *_, term, trunc, _ = env.step(rng.uniform(low, high))
            if term or trunc:                           # an episode's horizon: start another, as the loop would
                env.reset(seed=suite.seed(task.name, "eval", int(rng.integers(1000))))
    dec = get_decoder("early_exit")

    def call(prefix, seed):
        with torch.inference_mode():
            return dec.run(model, prefix, sigma=1, seed=seed)

    conditions = {
        "back to back (as the calibration)": lambda: None,
        "after a 64 MB cache flush": lambda: flush.__iadd__(1.0),
        f"after {model.cfg.chunk} simulator steps ({task.name})": sim_steps,
    }
    times = {c: {"prefill": [], "decode": [], "call": []} for c in conditions}
    for r in range(a.repeats + 1):                      # the first round is the warm-up
        for i, p in enumerate(singles):
            for name, before in conditions.items():
                call(p, i)                              # the same call first: "back to back" times the second
                before()
                t = time.perf_counter()
                _, pf, dc = call(p, i)
                el = time.perf_counter() - t
                if r:
                    times[name]["prefill"].append(pf)
                    times[name]["decode"].append(dc)
                    times[name]["call"].append(el)
    env.close()
    e = environment()
    print(f"# sigma = 1 call of `{a.model}` ({a.suite}) back to back, after a cache flush, after simulator steps\n")
    print(f"Machine: {e['device']}, 1 torch thread; {len(singles)} recorded prefixes x {a.repeats} repeats per "
          f"condition, interleaved; medians in ms. Command: `python -m experiments.probes.cold_forward --suite {a.suite}`.\n")
    print("| condition | prefill | block pass (decode) | whole call |\n|---|---|---|---|")
    for name, t in times.items():
        print(f"| {name} | {1e3 * st.median(t['prefill']):.3f} | {1e3 * st.median(t['decode']):.3f} | "
              f"{1e3 * st.median(t['call']):.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
