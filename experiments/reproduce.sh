#!/usr/bin/env bash
# Rebuild everything shipped for one suite from scratch, in order (each step resumes if interrupted):
#   demonstrations -> teacher (BC) -> Jacobi trajectories + student (consistency distillation) -> evaluations.
# Usage: experiments/reproduce.sh metaworld   (about 1.5 h on 2 CPU cores; libero_long takes longer)
set -euo pipefail
SUITE=${1:-metaworld}
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl}
$PY -m suites.collect --suite "$SUITE" --demos 50 --out "data/${SUITE}_demos.hdf5"
$PY -m training.train --suite "$SUITE" --threads 1
$PY -m training.distill --suite "$SUITE" --threads 1
$PY -m bench.run --suite "$SUITE" --decoder ar --model teacher --episodes 50 --out "results/$SUITE/teacher_ar" --resume
$PY -m bench.run --suite "$SUITE" --preset bench --episodes 10 --out "results/$SUITE/bench" --resume
$PY -m bench.tools.regress record --suite "$SUITE"
$PY -m bench.tools.regress baseline --suite "$SUITE"
