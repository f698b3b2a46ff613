#!/usr/bin/env bash
# A student's own Jacobi states in L_C (not in the seed): continue a low-w student (INIT) of TEACHER with the seed's
# L_C + w L_AR (mixed labels), where L_C's intermediate states are the teacher's Jacobi trajectories plus INIT's own
# trajectories on the same observations (training.distill --student-states). The student's decoding is mostly right
# after one pass and held by a few translation tokens; the teacher's trajectories rarely hold such states, so L_C
# trained on them alone leaves those passes in place. Then the new student's Jacobi decoding and CEED beside teacher
# AR and Jacobi on the same evaluation episodes. Every step resumes if interrupted.
# Usage, the two students committed (times measured on a 2-core AMD EPYC, where those runs ran):
#   LIBERO-Long-like (trajectories 3.2 min, training 3,000 steps 29 min at one thread beside another training,
#   evaluation 32 min alone):
#     TEACHER=teacher_objects INIT=student_objects_w003 DATA=data/libero_long_demos_v5.hdf5,data/libero_long_dart_v5.hdf5 \
#     EVERY=8 TRAJ=runs/distill/libero_long/trajectories_objects.h5 STEPS=3000 EPISODES=20 \
#     OUT=models/checkpoints/libero_long/student_states experiments/student_states.sh libero_long
#   Meta-World (student trajectories 2.8 min, training 2,000 steps 17 min at one thread beside an evaluation,
#   evaluation 8 min alone):
#     INIT=student_onpolicy DATA=data/metaworld_demos.hdf5,data/metaworld_onpolicy_student_w003.hdf5 \
#     TRAJ=runs/distill/metaworld/trajectories_onpolicy_student_w003.h5 STEPS=2000 \
#     OUT=runs/ckpt/student_states experiments/student_states.sh metaworld
# INIT must exist first: on LIBERO-Long-like the README's student_objects_w003 command (5,000 steps; 55 min at one thread beside another training), on
# Meta-World experiments/onpolicy_distill.sh metaworld (student_onpolicy). UNTIL=train stops after the training.
set -euo pipefail
SUITE=${1:?usage: experiments/student_states.sh SUITE (with TEACHER, INIT, DATA, TRAJ, ... as above)}
TEACHER=${TEACHER:-teacher}
INIT=${INIT:?INIT: the student to continue (a shipped name or a folder)}
DATA=${DATA:-data/${SUITE}_demos.hdf5}
EVERY=${EVERY:-1}
TRAJ=${TRAJ:-runs/distill/$SUITE/trajectories.h5}
W=${W:-0.03}
STEPS=${STEPS:-3000}
THREADS=${THREADS:-2}
EPISODES=${EPISODES:-50}
UNTIL=${UNTIL:-eval}
OUT=${OUT:-runs/ckpt/${SUITE}_states_w${W}_s${STEPS}_from_$(basename "$INIT")}
RESULTS=${RESULTS:-results/$SUITE/states_$(basename "$OUT")}
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl}
case "$UNTIL" in train|eval) ;; *) echo "error: UNTIL=$UNTIL; valid: train, eval" >&2; exit 2;; esac
ARGS=(--suite "$SUITE" --teacher "$TEACHER" --data "$DATA" --every "$EVERY" --traj "$TRAJ" --student-states "$INIT"
      --threads "$THREADS")
$PY -m training.distill --stage trajectories "${ARGS[@]}"
if [ ! -f "$OUT/config.json" ]; then
  resume=""; [ -f "runs/distill/$SUITE/$(basename "$OUT")_state.pt" ] && resume=--resume
  $PY -m training.distill --stage train "${ARGS[@]}" --init "$INIT" --w "$W" --steps "$STEPS" --out "$OUT" $resume
fi
[ "$UNTIL" = train ] && exit 0
$PY -m bench.run --suite "$SUITE" --episodes "$EPISODES" --workers 2 --out "$RESULTS" --resume \
  --methods "ar@$TEACHER" "jacobi@$TEACHER" "jacobi@$OUT" "ceed(sigma=16)@$OUT"
