#!/usr/bin/env bash
# Issue 25, item 3: the per-call time of AR and of one pass (sigma = 1) before and after the exact speed-ups
# (instruction KV cache, inference_mode, functional layers, cached masks, table detokenizer), same machine, same
# episodes, same checkpoints (the trees are identical; LIBERO's teacher/student were teacher_objects/student_objects).
# BEFORE = c13055a, the last commit before the speed-ups (09ba139). The two revisions alternate, REPS times each, so
# that a drift in the machine's speed falls on both alike. 1 worker, 1 torch thread.
#   experiments/ceiling_before_after.sh [OUT=runs/ceiling] [REPS=2] [MW_EPS=3] [LB_EPS=1]
#   then: python -m experiments.probes.ceiling_before_after runs/ceiling > results/ceiling_before_after.md
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/ceiling}; REPS=${REPS:-2}; MW_EPS=${MW_EPS:-3}; LB_EPS=${LB_EPS:-1}
PY=${PY:-$(pwd)/.venv/bin/python}
BEFORE=c13055a
WT=$(mktemp -d)/before
git worktree add --detach "$WT" "$BEFORE" >/dev/null
trap 'git worktree remove --force "$WT"' EXIT
AFTER=$(pwd)
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
run() {   # rev dir, label, suite, episodes, methods...
  local dir=$1 label=$2 suite=$3 eps=$4; shift 4
  (cd "$dir" && "$PY" -m bench.run --suite "$suite" --episodes "$eps" --workers 1 --threads 1 --no-plots \
     --methods "$@" --out "$OUT/${label}_${suite}") > "$OUT/${label}_${suite}.log" 2>&1
}
for r in $(seq 1 "$REPS"); do
  run "$WT" "before$r" metaworld "$MW_EPS" 'ar@teacher' 'early_exit(sigma=1)@student'
  run "$AFTER" "after$r" metaworld "$MW_EPS" 'ar@teacher' 'early_exit(sigma=1)@student' 'one_forward(sigma=1)@student'
  run "$WT" "before$r" libero_long "$LB_EPS" 'ar@teacher_objects' 'early_exit(sigma=1)@student_objects'
  run "$AFTER" "after$r" libero_long "$LB_EPS" 'ar@teacher' 'early_exit(sigma=1)@student' 'one_forward(sigma=1)@student'
done
echo "wrote $OUT"
