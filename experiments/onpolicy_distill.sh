#!/usr/bin/env bash
# Consistency distillation with on-policy observations (not in the seed): the seed's L_C + w L_AR, unchanged, on the
# demonstrations' observations plus the observations a low-w student visits in closed loop (training.dagger, beta = 0:
# the student drives every chunk, the scripted expert's action is recorded). On those states the mixed labels are
# the teacher's fixed point (its expert action where the teacher is farther than delta_max), so the student is taught
# the teacher's behaviour where its own drift takes it -- the states where the low-w student loses success.
# Then the student's Jacobi decoding and CEED beside teacher AR and Jacobi on the same evaluation episodes, and the
# table (bench.report.ablation). Every step resumes if interrupted.
# Usage: experiments/onpolicy_distill.sh metaworld   (55 min on a 2-core AMD EPYC; training 39 of them). Other suites or
# teachers through the variables below, e.g. LIBERO-Long-like from teacher_objects:
#   TEACHER=teacher_objects DEMOS=data/libero_long_demos_v5.hdf5,data/libero_long_dart_v5.hdf5 EVERY=8 \
#   DRIVER=<a low-w student of teacher_objects> experiments/onpolicy_distill.sh libero_long
# DRIVER may list several policies (comma-separated; a second DAgger round adds the states an on-policy student
# visits): the k-th drives the demo-split episodes from 2000 + 1000 k on, so each adds initial states of its own.
# THREADS=1 and UNTIL=train let two trainings share the machine; rerun without UNTIL to evaluate one alone.
# INIT=<a student of the same teacher> starts the training from it instead of the teacher (training.distill --init):
# STEPS more consistency steps on top of that student's, on the new observations.
set -euo pipefail
SUITE=${1:-metaworld}
DRIVER=${DRIVER:-student_w003}       # the policies whose visited states are added (shipped names or folders)
TEACHER=${TEACHER:-teacher}          # shipped name or folder of the teacher to distil
W=${W:-0.03}
STEPS=${STEPS:-8000}
DRIVE_EPISODES=${DRIVE_EPISODES:-20} # per task, demo-split initial states from --seed-offset on
EVERY=${EVERY:-1}                    # every k-th demonstration step is a training observation (driven ones too)
EPISODES=${EPISODES:-50}             # evaluation episodes per task
THREADS=${THREADS:-2}                # torch threads of the trajectory and training stages
UNTIL=${UNTIL:-table}                # train: stop after the training (evaluate later, alone on the machine)
INIT=${INIT:-}                       # empty: the student starts from the teacher (the seed's recipe)
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl}
DEFAULT_DEMOS=data/${SUITE}_demos.hdf5
DEMOS=${DEMOS:-$DEFAULT_DEMOS}       # comma-separated demonstration files
TAG=""; [ "$TEACHER" = teacher ] || TAG=_$(basename "$TEACHER")   # the default teacher keeps the first run's names
case "$UNTIL" in train|table) ;; *) echo "error: UNTIL=$UNTIL; valid: train, table" >&2; exit 2;; esac
IFS=, read -r -a DRIVERS <<< "$DRIVER"
DRIVEN_FILES=(); DTAG=""
for k in "${!DRIVERS[@]}"; do
  DRIVEN_FILES+=("data/${SUITE}_onpolicy_$(basename "${DRIVERS[$k]}").hdf5")
  [ "$k" = 0 ] || DTAG+=_plus_$(basename "${DRIVERS[$k]}")   # one driver keeps the first run's names
done
DRIVEN=$(IFS=,; echo "${DRIVEN_FILES[*]}")
STAG=""; [ "$STEPS" = 8000 ] || STAG=_s$STEPS
TRAJ=runs/distill/$SUITE/trajectories_onpolicy${TAG}_$(basename "${DRIVERS[0]}")$DTAG.h5
ITAG=""; INIT_ARG=(); [ -z "$INIT" ] || { ITAG=_from_$(basename "$INIT"); INIT_ARG=(--init "$INIT"); }
NAME=onpolicy${TAG}${DTAG}_w$W$STAG$ITAG
OUT=runs/onpolicy/$SUITE/$NAME
DEFAULT_RESULTS=results/$SUITE/$NAME; [ "$NAME" = onpolicy_w0.03 ] && DEFAULT_RESULTS=results/$SUITE/onpolicy
RESULTS=${RESULTS:-$DEFAULT_RESULTS}  # the first run keeps its folder; any other run gets its own
if [ "$DEMOS" = "$DEFAULT_DEMOS" ] && [ ! -f "$DEMOS" ]; then
  $PY -m suites.collect --suite "$SUITE" --demos 50 --out "$DEMOS"
fi
for k in "${!DRIVERS[@]}"; do
  $PY -m training.dagger --suite "$SUITE" --model "${DRIVERS[$k]}" --episodes "$DRIVE_EPISODES" --beta 0 \
    --seed-offset $((2000 + 1000 * k)) --out "${DRIVEN_FILES[$k]}"
done
$PY -m training.distill --suite "$SUITE" --stage trajectories --teacher "$TEACHER" --every "$EVERY" --data "$DEMOS,$DRIVEN" --traj "$TRAJ" --threads "$THREADS"
if [ ! -f "$OUT/config.json" ]; then
  resume=""; [ -f "runs/distill/$SUITE/${NAME}_state.pt" ] && resume=--resume
  $PY -m training.distill --suite "$SUITE" --stage train --teacher "$TEACHER" --every "$EVERY" --data "$DEMOS,$DRIVEN" --steps "$STEPS" --w "$W" \
    --threads "$THREADS" --traj "$TRAJ" --out "$OUT" "${INIT_ARG[@]}" $resume
fi
[ "$UNTIL" = train ] && exit 0
$PY -m bench.run --suite "$SUITE" --episodes "$EPISODES" --workers 2 --out "$RESULTS" --resume \
  --methods "ar@$TEACHER" "jacobi@$TEACHER" "jacobi@$OUT" "ceed(sigma=16)@$OUT"
$PY -m bench.report.ablation --suite "$SUITE" --run "$RESULTS" --out "$RESULTS/onpolicy.md" \
  --students "$OUT"
