"""How far the teacher's action is from the demonstration's (the expert's) on each source of distillation
observations: clean demonstrations, DART demonstrations, states a student visited (training.dagger files), per task.
Reads a finished Jacobi trajectory file (training.distill stage 1) and the demonstration files it was made from.

    python -m experiments.probes.teacher_distance_by_source --teacher teacher_objects --suite libero_long \
        --traj runs/distill/libero_long/trajectories_onpolicy_teacher_objects_student_objects_w003.h5 \
        --data data/libero_long_demos_v5.hdf5,data/libero_long_dart_v5.hdf5,data/libero_long_onpolicy_student_objects_w003.hdf5 \
        --sources clean,dart,driven --out results/libero_long/teacher_distance_by_source.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from models.checkpoint import checkpoint_path, load_checkpoint
from training.data import build_samples
from suites.demos import load_demos
from training.distill import load_trajectories


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--teacher", required=True)
    ap.add_argument("--traj", required=True)
    ap.add_argument("--data", required=True, help="the comma-separated files the trajectories were made from")
    ap.add_argument("--sources", required=True, help="one name per data file, comma-separated")
    ap.add_argument("--delta", type=float, nargs="*", default=[], help="extra L1 thresholds to report shares above")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    files, names = a.data.split(","), a.sources.split(",")
    if len(files) != len(names):
        raise SystemExit(f"error: {len(files)} data files but {len(names)} source names; give one name per file")
    traj = load_trajectories(Path(a.traj))
    _, _, itok, cfg = load_checkpoint(checkpoint_path(a.suite, a.teacher), suite=a.suite)
    per_file = [load_demos(f) for f in files]                          # demo ids run on across the files
    counts = [len(d) for d in per_file]
    data = build_samples([d for ds in per_file for d in ds], cfg["model"]["chunk"], itok,
                         tuple(cfg["record"]["hyper"]["obs_keys"]))
    demo, task = data["demo"][traj["sample"]], np.asarray(data["task"])[traj["sample"]]
    source = np.searchsorted(np.cumsum(counts), demo, side="right")
    l1 = traj["teacher_l1"]
    delta_max = float(np.quantile(l1, 0.9))                           # training.distill's default delta_max
    thresholds = [delta_max, *a.delta]

    def stats(m):
        return {"observations": int(m.sum()), "median_l1": round(float(np.median(l1[m])), 4),
                "mean_l1": round(float(l1[m].mean()), 4), "teacher_passes": round(float(traj["passes"][m].mean()), 3),
                "share_above": {f"{t:.3f}": round(float((l1[m] > t).mean()), 4) for t in thresholds}}

    out = {"traj": a.traj, "teacher": a.teacher, "delta_max_q0.9": delta_max, "sources": {}}
    for k, name in enumerate(names):
        m = source == k
        out["sources"][name] = {**stats(m), "by_task": {t: stats(m & (task == t)) for t in np.unique(task[m])}}
        print(name, json.dumps(stats(m)))
    Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
