#!/usr/bin/env bash
# Issue 27: a LIBERO-Long-like policy that sees only pixels (agent view + wrist camera at 128 px), proprioception and
# the instruction, then every decoder and the visual-token methods on its image tokens. Every step resumes if
# interrupted (collection, training, runs).
# Live checkpoints: perception_pixels_v5, teacher_perceived_v5(_img), student_perceived_v5(_img) (V5=1). The earlier
# stages' checkpoints are out of the tree (docs/reproduce.md, "Checkpoints removed from the tree"): teacher_pixels
# (this script's default OUT), teacher_pixels_long, perception_pixels and its v2-v4, the composed and fine-tuned
# policies of v1-v3. A stage that reads one needs it restored first: STAGE=perception with V3/V4/V5 (its --init is
# the previous version), finetune, compose and images without V5, and eval and methods with the default OUT:
#   git checkout abba21c -- models/checkpoints/libero_long/NAME     (e.g. NAME=perception_pixels_v4 for V5=1)
#   STAGE=collect  scripted-expert demonstrations with both cameras: 30 clean and 20 DART per task, two processes on
#                  disjoint task halves: 500 demonstrations, 51 min on a 2-core AMD EPYC (22 min on 2026-12-20 on a
#                  machine of the same name; the first collection held
#                  556: 20 + 20 + 16 more clean ones of three tasks, made before the count was lowered to 30)
#   STAGE=more     the same collection on fresh layouts (seeds from 2000 / 3000), files ${D}_more_*.hdf5
#   STAGE=layouts  50 clean demonstrations per task on layouts no earlier stage saw (seeds from 4000), three
#                  processes, files ${D}_layouts_{a,b,c}.hdf5, for V3's perception stage (35 min on that machine)
#   STAGE=heldout  3 clean demonstrations per task from seed 7000, files ${D}_heldout_*.hdf5: no stage trains on
#                  them (experiments/probes/perception_error.py --demos; 2 min)
#   STAGE=train    behaviour cloning: conv stem of stride 16 (64 tokens per camera), random shifts of 8 px, the
#                  object-pose probe as a training-only loss (weight 1), 4,000 steps of batch 64 at two threads
#                  (about 70 min alone on that machine; 13.5 GB of frames in memory). A continuation from it:
#                  INIT=models/checkpoints/libero_long/teacher_pixels LR=5e-4 OUT=models/checkpoints/libero_long/teacher_pixels_long
#                  (a fresh one-cycle schedule at the lower peak; the object-pose probe starts again, see training/aux_objects.py)
#   STAGE=perception  a perception stage on the same frames (training/perception.py): every object's pose from both
#                  cameras through stride-4 spatial-softmax keypoints, trained on the object rows alone (6,000 steps of
#                  batch 64, every 2nd frame, about 55 min alone at two threads)
#                  V2=1: on the 1,056 demonstrations of both collections (the 8 files of collect and more), 8,000
#                  steps, models/checkpoints/libero_long/perception_pixels_v2
#                  V3=1: perception_pixels_v2 trained further on the 500 demonstrations of collect and the 500 of
#                  layouts (2,500 steps at lr 2e-4; frames loaded in 212 s, 1,068 s of training at two threads),
#                  models/checkpoints/libero_long/perception_pixels_v3
#                  V4=1: perception_pixels_v3 with an agent-view heatmap per (task, object slot) trained to the
#                  object's projected position (--slot-maps), 3,000 steps on the same 1,000 demonstrations (new
#                  parameters at lr 1e-3, inherited at 2e-4), models/checkpoints/libero_long/perception_pixels_v4
#                  V5=1: perception_pixels_v4 with a per-slot correction of its head's pose from the slot's keypoint
#                  and that keypoint's ray read back onto the table (--slot-head, starting at zero), 1,500 steps
#   STAGE=compose  the object teacher and its CEED student with that stage inside them:
#                  models/checkpoints/libero_long/{teacher,student}_perceived (V2=1: with perception_pixels_v2, *_v2)
#   STAGE=finetune the composed policy trained further on the rows the stage perceives (stage frozen):
#                  models/checkpoints/libero_long/teacher_perceived_ft
#   STAGE=images   the composed policy with both cameras' image tokens added to its prefix (train --init adds them,
#                  their encoders starting at zero), trained on the rows its frozen stage perceives, no random shifts
#                  (the stage reads the same frames and was trained unshifted): teacher_perceived${V}_img, so that
#                  FastV and token reuse prune pixels on a policy that succeeds (2,000 steps: 59 min alone)
#                  V5=1: 1,000 steps with --keep 4 (a KL term to teacher_perceived_v5 as it was, so the 500 camera
#                  demonstrations add the image tokens without undoing what the object teacher learnt from its
#                  1,000: v2_img and finetune, trained without it, lost 18 and 24 points)
#   STAGE=distill  V5=1: the CEED student of teacher_perceived_v5_img, student_perceived_v5_img (training.distill: the
#                  seed's recipe, w = 1, lr 1e-3, every 8th observation of the 500 camera demonstrations, its stage
#                  frozen; 1,000 steps instead of the object student's 2,500, for time: a step reads 128 image tokens)
#   STAGE=student  the student's rows beside the teacher's AR on the methods episodes (FIRST, EPISODES as methods)
#   STAGE=eval     AR over the 500 evaluation episodes (states 0-49 per task)
#   STAGE=methods  the decoder table, FastV sweep and token-reuse sweep on states EPISODES from FIRST (paired;
#                  TASKS=a,b to run only those tasks)
set -euo pipefail
STAGE=${STAGE:?STAGE: collect | more | layouts | heldout | train | perception | compose | finetune | images | distill | student | eval | methods}
export MUJOCO_GL=${MUJOCO_GL:-egl}
T1=can_and_milk_in_bin,cube_and_lemon_on_plate,stack_red_on_green_and_bread_in_bin,stack_three_cubes,open_drawer_and_put_cube_in
T2=put_cube_in_drawer_and_close,open_box_and_put_lemon_in,close_drawer_and_put_can_on_plate,bread_on_plate_and_milk_in_bin,red_cube_on_plate_and_blue_on_red
D=data/libero_long_cam128_wrist
DATA=$D"_a.hdf5,"$D"_b.hdf5,"$D"_dart_a.hdf5,"$D"_dart_b.hdf5"
OUT=${OUT:-models/checkpoints/libero_long/teacher_pixels}
PINIT=; PLR=1e-3; PFLAGS=
if [ -n "${V5:-}" ]; then V=_v5; PDATA=$DATA,$D"_layouts_a.hdf5,"$D"_layouts_b.hdf5,"$D"_layouts_c.hdf5"; PSTEPS=1500; PLR=2e-4
  PINIT=models/checkpoints/libero_long/perception_pixels_v4; PFLAGS="--slot-maps --slot-head --lr-new 1e-3"
elif [ -n "${V4:-}" ]; then V=_v4; PDATA=$DATA,$D"_layouts_a.hdf5,"$D"_layouts_b.hdf5,"$D"_layouts_c.hdf5"; PSTEPS=3000; PLR=2e-4
  PINIT=models/checkpoints/libero_long/perception_pixels_v3; PFLAGS="--slot-maps --lr-new 1e-3"
elif [ -n "${V3:-}" ]; then V=_v3; PDATA=$DATA,$D"_layouts_a.hdf5,"$D"_layouts_b.hdf5,"$D"_layouts_c.hdf5"; PSTEPS=2500; PLR=2e-4
  PINIT=models/checkpoints/libero_long/perception_pixels_v2
elif [ -n "${V2:-}" ]; then V=_v2; PDATA=$DATA,${DATA//wrist_/wrist_more_}; PSTEPS=8000; else V=; PDATA=$DATA; PSTEPS=6000; fi
P=models/checkpoints/libero_long/perception_pixels$V
ISTEPS=2000; IFLAGS=; if [ -n "${V5:-}" ]; then ISTEPS=1000; IFLAGS="--keep 4"; fi   # STAGE=images
M=$(basename "$OUT")
FIRST=${FIRST:-40}; EPISODES=${EPISODES:-10}   # STAGE=methods and student; the suite has 50 fixed initial states (0-49)
cam="--suite libero_long --image-size 128 --wrist --no-progress"   # the camera collections
case $STAGE in
  collect|more)
    # more: the same recipe on fresh layouts (demo-split seeds from 2000 and 3000) into ${D}_more_*.hdf5, for the
    # perception stage, whose held-out error is over-fitting to 53 layouts per task (docs/research-log.md)
    if [ "$STAGE" = more ]; then S=_more; clean="--seed-offset 2000"; off=3000; else S=; clean=; off=1000; fi
    dart="--seed-offset $off --noise 0.3,0.3,0.3,0,0,0.1,0"
    ( python -m suites.collect $cam $clean --demos 30 --tasks $T1 --out $D$S"_a.hdf5" &&
      python -m suites.collect $cam --demos 20 --tasks $T1 $dart --out $D$S"_dart_a.hdf5" ) &
    ( python -m suites.collect $cam $clean --demos 30 --tasks $T2 --out $D$S"_b.hdf5" &&
      python -m suites.collect $cam --demos 20 --tasks $T2 $dart --out $D$S"_dart_b.hdf5" ) &
    wait ;;
  layouts|heldout)
    if [ "$STAGE" = heldout ]; then
      python -m suites.collect $cam --seed-offset 7000 --demos 3 --tasks $T1 --out $D"_heldout_a.hdf5" &
      python -m suites.collect $cam --seed-offset 7000 --demos 3 --tasks $T2 --out $D"_heldout_b.hdf5" &
    else   # three files: T1's first three tasks take as long as T2's five, its last two run beside them
      python -m suites.collect $cam --seed-offset 4000 --demos 50 --tasks ${T1%,stack_three_cubes*} --out $D"_layouts_a.hdf5" &
      python -m suites.collect $cam --seed-offset 4000 --demos 50 --tasks $T2 --out $D"_layouts_b.hdf5" &
      python -m suites.collect $cam --seed-offset 4000 --demos 50 --tasks stack_three_cubes,open_drawer_and_put_cube_in \
        --out $D"_layouts_c.hdf5" &
    fi
    wait ;;
  train)
    python -m training.train --suite libero_long --data "$DATA" --obs image,wrist_image,proprio --image-encoder conv \
      --patch 16 --aug-shift 8 --aux-objects 1 --steps ${STEPS:-4000} --batch 64 --lr ${LR:-1e-3} --threads 2 \
      --val-share 0.05 --eval-every 500 --save-every 250 --out "$OUT" ${INIT:+--init "$INIT"} ${RESUME:+--resume} ;;
  perception)
    python -m training.perception --data "$PDATA" --out $P ${PINIT:+--init $PINIT} $PFLAGS \
      --steps ${STEPS:-$PSTEPS} --lr $PLR --batch 64 --every 2 --threads 2 --save-every 250 --resume ;;
  compose)
    for m in teacher student; do
      python -m training.perception compose --teacher models/checkpoints/libero_long/$m \
        --perception $P --out models/checkpoints/libero_long/${m}_perceived$V
    done ;;
  finetune)
    python -m training.train --suite libero_long --data "$DATA" --obs objects,proprio \
      --perceive models/checkpoints/libero_long/perception_pixels --init models/checkpoints/libero_long/teacher_perceived \
      --steps ${STEPS:-2000} --batch 64 --lr ${LR:-3e-4} --threads 2 --val-share 0.05 --eval-every 500 --save-every 250 \
      --out models/checkpoints/libero_long/teacher_perceived_ft ${RESUME:+--resume} ;;
  images)
    python -m training.train --suite libero_long --data "$DATA" --obs objects,proprio,image,wrist_image \
      --image-encoder conv --patch 16 --perceive $P --init models/checkpoints/libero_long/teacher_perceived$V \
      --steps ${STEPS:-$ISTEPS} --batch 64 --lr ${LR:-1e-4} --threads 2 --val-share 0.05 --eval-every 500 $IFLAGS \
      --save-every 250 --out models/checkpoints/libero_long/teacher_perceived${V}_img ${RESUME:+--resume} ;;
  distill)
    python -m training.distill --suite libero_long --teacher models/checkpoints/libero_long/teacher_perceived${V}_img \
      --data "$DATA" --every 8 --steps ${STEPS:-1000} --threads 2 --traj runs/distill/libero_long/trajectories${V}_img.h5 \
      --out models/checkpoints/libero_long/student_perceived${V}_img ${RESUME:+--resume} ;;
  student)
    S=student_perceived${V}_img; T=teacher_perceived${V}_img
    python -m bench.run --suite libero_long --episodes $EPISODES --first-episode $FIRST --workers 2 --check-ar \
      --out results/libero_long/${S}_methods_ep${FIRST}_$((FIRST + EPISODES - 1)) ${RESUME:+--resume} --methods \
      "ar@$T" "jacobi@$S" "early_exit(sigma=2)@$S" "early_exit(sigma=1)@$S" ;;
  eval)
    python -m bench.run --suite libero_long --methods "ar@$M" --episodes 50 --workers 2 \
      --out results/libero_long/${M}_ar ${RESUME:+--resume} ;;
  methods)
    python -m bench.run --suite libero_long --episodes $EPISODES --first-episode $FIRST --workers 2 --check-ar \
      ${TASKS:+--tasks $TASKS} \
      --out results/libero_long/${M}_methods_ep${FIRST}_$((FIRST + EPISODES - 1)) ${RESUME:+--resume} --methods \
      "ar@$M" "jacobi@$M" "early_exit(sigma=8)@$M" "early_exit(sigma=4)@$M" "early_exit(sigma=2)@$M" \
      "early_exit(sigma=1)@$M" "fastv(k=1,ratio=0.25)@$M" "fastv(k=1,ratio=0.5)@$M" "fastv(k=1,ratio=0.75)@$M" \
      "fastv(k=2,ratio=0.25)@$M" "fastv(k=2,ratio=0.5)@$M" "fastv(k=2,ratio=0.75)@$M" \
      "token_reuse(exact=True)@$M" "token_reuse(threshold=0.0)@$M" "token_reuse(threshold=2.0)@$M" \
      "token_reuse(threshold=8.0)@$M" ;;
  *) echo "STAGE: collect | more | layouts | heldout | train | perception | compose | finetune | images | distill | student | eval | methods, not $STAGE" >&2; exit 2 ;;
esac
