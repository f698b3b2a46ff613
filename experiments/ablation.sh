#!/usr/bin/env bash
# The seed's label and weight ablations (its Tables 4 and 5) on one suite: students distilled from the same teacher
# and the same Jacobi trajectories with AR labels mixed | teacher | gt (w = 1) and mixed with w = 10, then every
# student's Jacobi decoding (= CEED sigma=16 wherever sigma never binds) beside teacher AR and Jacobi, on the same
# evaluation episodes. All four students share one budget (STEPS, default 2,500 steps, one thread each); the shipped
# student (README) is trained longer, so the ablation trains its own mixed, w = 1 row. Every step resumes if
# interrupted.
#   metaworld:   the shipped teacher, data/metaworld_demos.hdf5, every 2nd training observation.
#   libero_long: the shipped teacher (TEACHER=... for another: the committed results/libero_long/ablation was made
#                from teacher_state, no longer shipped; docs/research-log.md has its command), the demonstrations it
#                was trained on (collected here first if missing: 500 clean + 500 DART, two processes, ~25 min), every
#                8th observation, as the shipped LIBERO-Long-like student.
# STAGE=train stops after the four students (e.g. to train beside another job and evaluate later, alone, with a
# second call, which skips the finished students).
# Usage: experiments/ablation.sh metaworld     (about 70 min on 2 CPU cores: four 16-min distillations + evaluation)
#        experiments/ablation.sh libero_long   (about 2 h: collection, trajectories, four ~17-min distillations, 10 eps/task)
set -euo pipefail
SUITE=${1:-metaworld}
PY=${PY:-.venv/bin/python}
STEPS=${STEPS:-2500}
WORKERS=${WORKERS:-0}
STAGE=${STAGE:-all}
case "$STAGE" in all|train) ;; *) echo "experiments/ablation.sh: unknown STAGE '$STAGE'; valid: all, train" >&2; exit 2 ;; esac
export MUJOCO_GL=${MUJOCO_GL:-egl}
OUT=runs/ablation/$SUITE
case "$SUITE" in
  metaworld)
    EPISODES=${EPISODES:-20}; TEACHER=teacher; DISTILL=() ;;
  libero_long)
    EPISODES=${EPISODES:-10}; TEACHER=${TEACHER:-teacher}
    DEMOS=data/libero_long_demos_v5.hdf5; DART=data/libero_long_dart_v5.hdf5
    # suites.collect resumes an existing file, so a complete one costs nothing
    $PY -m suites.collect --suite libero_long --demos 50 --no-images --out "$DEMOS" --no-progress & p1=$!
    $PY -m suites.collect --suite libero_long --demos 50 --no-images --seed-offset 1000 \
      --noise 0.3,0.3,0.3,0,0,0.1,0 --out "$DART" --no-progress & p2=$!
    wait $p1; wait $p2
    DISTILL=(--teacher "$TEACHER" --data "$DEMOS,$DART" --every 8) ;;
  *) echo "experiments/ablation.sh: unknown suite '$SUITE'; valid: metaworld, libero_long" >&2; exit 2 ;;
esac
train() {  # name, distill args...
  local name=$1; shift
  [ -f "$OUT/$name/config.json" ] && return
  local resume=""; [ -f "runs/distill/$SUITE/${name}_state.pt" ] && resume=--resume
  $PY -m training.distill --suite "$SUITE" --out "$OUT/$name" --steps "$STEPS" --threads 1 $resume "${DISTILL[@]}" "$@"
}
train labels_mixed --labels mixed
train labels_teacher --labels teacher
train labels_gt --labels gt
train w10 --w 10
[ "$STAGE" = train ] && exit 0
$PY -m bench.run --suite "$SUITE" --episodes "$EPISODES" --workers "$WORKERS" --out "results/$SUITE/ablation" --resume --methods \
  "ar@$TEACHER" "jacobi@$TEACHER" "jacobi@$OUT/labels_mixed" "jacobi@$OUT/labels_teacher" "jacobi@$OUT/labels_gt" \
  "jacobi@$OUT/w10"
$PY -m bench.report.ablation --suite "$SUITE" --students "$OUT/labels_mixed" "$OUT/labels_teacher" "$OUT/labels_gt" "$OUT/w10" \
  --run "results/$SUITE/ablation" --out "results/$SUITE/ablation/ablation.md"
