"""Do two runs hold the same episodes? Compares (seed, steps, success, subgoals, error or not) per (method, task,
episode) present in both run folders, e.g. a run through --executor ray or --batch-envs B against the process
pool's run of the same grid. Prints the counts and every differing episode; exit status 1 if any differs.

Usage: python -m experiments.probes.compare_outcomes RUN_A RUN_B"""
from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

KEY = ["method", "task", "episode"]
SAME = ["seed", "steps", "success", "subgoals", "failed"]


def load(folder: str) -> pd.DataFrame:
    eps = pd.read_parquet(Path(folder) / "episodes.parquet")
    eps["failed"] = eps["error"].notna()
    return eps[KEY + SAME].set_index(KEY)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    a, b = load(argv[0]), load(argv[1])
    both = a.index.intersection(b.index)
    differ = (a.loc[both] != b.loc[both]).any(axis=1)
    print(f"{len(a)} episodes in {argv[0]}, {len(b)} in {argv[1]}, {len(both)} in both; {int(differ.sum())} differ "
          f"({int(a.loc[both, 'success'].sum())} vs {int(b.loc[both, 'success'].sum())} successes)")
    for key in both[differ.values]:
        print("  differs:", key, dict(a.loc[key]), "vs", dict(b.loc[key]))
    return 1 if differ.any() else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
