#!/usr/bin/env bash
# The seed's label and weight ablations (its Tables 4 and 5) on one suite: students distilled from the same teacher
# and the same Jacobi trajectories with AR labels mixed | teacher | gt (w = 1) and mixed with w = 10, then every
# student's Jacobi decoding (= CEED sigma=16 wherever sigma never binds) beside teacher AR and Jacobi, on the same
# evaluation episodes. All four students share models.distill's default budget (every 2nd training observation,
# 2,500 steps, one thread); the shipped student (README) is trained longer, so the ablation trains its own mixed,
# w = 1 row. Every step resumes if interrupted.
# Usage: scripts/ablation.sh metaworld   (about 70 min on 2 CPU cores: four 16-min distillations + evaluation)
set -euo pipefail
SUITE=${1:-metaworld}
EPISODES=${EPISODES:-20}
WORKERS=${WORKERS:-0}
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl}
OUT=runs/ablation/$SUITE
train() {  # name, distill args...
  local name=$1; shift
  [ -f "$OUT/$name/config.json" ] && return
  local resume=""; [ -f "runs/distill/$SUITE/${name}_state.pt" ] && resume=--resume
  $PY -m models.distill --suite "$SUITE" --out "$OUT/$name" --threads 1 $resume "$@"
}
train labels_mixed --labels mixed
train labels_teacher --labels teacher
train labels_gt --labels gt
train w10 --w 10
$PY -m bench.run --suite "$SUITE" --episodes "$EPISODES" --workers "$WORKERS" --out "results/$SUITE/ablation" --resume --methods \
  'ar@teacher' 'jacobi@teacher' "jacobi@$OUT/labels_mixed" "jacobi@$OUT/labels_teacher" "jacobi@$OUT/labels_gt" \
  "jacobi@$OUT/w10"
$PY -m bench.ablation --suite "$SUITE" --students "$OUT/labels_mixed" "$OUT/labels_teacher" "$OUT/labels_gt" "$OUT/w10" \
  --run "results/$SUITE/ablation" --out "results/$SUITE/ablation/ablation.md"
