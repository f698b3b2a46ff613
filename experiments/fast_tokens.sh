#!/usr/bin/env bash
# Issue 47: FAST-style action tokens on Meta-World, end to end. The teacher (the bin teacher's data, size and budget:
# 5,000 steps), its CEED student (the seed's recipe: 8,000 steps, mixed labels, w = 1) and the student trained for
# one_forward's fused pass (the bin student_fused's recipe: 3,000 more steps with half of L_C's states a whole random
# guess), then the exit point chosen on episodes 0-9 per task and the table on fresh episodes 200-219 per task.
# About 35 + 30 + 12 min of training (1, 2, 2 threads) and 5 + 25 min of runs on 2 cores (AMD EPYC, 2026-12-24).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=egl
PY=.venv/bin/python
CK=models/checkpoints/metaworld
test -f data/metaworld_demos.hdf5 || $PY -m suites.collect --suite metaworld --demos 50
$PY -m training.train --suite metaworld --action-tokenizer fast --out $CK/fast_teacher --threads 1
$PY -m training.distill --suite metaworld --teacher fast_teacher --out $CK/fast_student \
    --traj runs/distill/metaworld/fast_trajectories_every1.h5 --every 1 --steps 8000 --threads 2
$PY -m training.distill --suite metaworld --teacher fast_teacher --init $CK/fast_student --out $CK/fast_student_fused \
    --stage train --traj runs/distill/metaworld/fast_trajectories_every1.h5 --every 1 --steps 3000 --fused-share 0.5 \
    --threads 2
# choose: the exit points of the FAST student beside FAST AR, on episodes 0-9 per task
$PY -m bench.run --suite metaworld --workers 2 --episodes 10 --first-episode 0 --out runs/metaworld/fast_choose_ep0_9 \
    --methods ar@fast_teacher "ceed(sigma=1)@fast_student" "ceed(sigma=2)@fast_student" "ceed(sigma=3)@fast_student" \
    "one_forward(sigma=1)@fast_student_fused" "one_forward(sigma=2)@fast_student_fused"
# claim: both tokenizations, every decoder, fresh episodes 200-219 per task (200 per method)
$PY -m bench.run --suite metaworld --preset fast --workers 2 --episodes 20 --first-episode 200 \
    --out runs/metaworld/fast_ep200_219
