#!/usr/bin/env bash
# The per-object-token teacher for LIBERO-Long-like (training.train --config objects), end to end, each step resuming
# if interrupted: the shipped state teacher's demonstrations collected afresh (they now store obs["objects"]; 500
# clean + 500 DART, two processes, ~25 min), behaviour cloning on the `state` budget (10,000 steps, ~70 min at two
# threads, alone on the machine), then AR on 50 evaluation episodes per task (~25 min) beside nothing else.
# Usage: experiments/libero_objects_teacher.sh   (about 2 h on 2 CPU cores)
set -euo pipefail
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl}
DEMOS=data/libero_long_demos_v5.hdf5
DART=data/libero_long_dart_v5.hdf5
CK=runs/ckpt/teacher_objects
$PY -m suites.collect --suite libero_long --demos 50 --no-images --out "$DEMOS" --no-progress & p1=$!
$PY -m suites.collect --suite libero_long --demos 50 --no-images --seed-offset 1000 --noise 0.3,0.3,0.3,0,0,0.1,0 \
  --out "$DART" --no-progress & p2=$!
wait $p1; wait $p2
resume=""; [ -f "runs/train/libero_long_$(basename $CK).pt" ] && resume=--resume
done_training() {  # a finished checkpoint's record has no "partial" entry
  [ -f "$CK/config.json" ] && $PY -c "import json, sys; sys.exit('partial' in json.load(open('$CK/config.json'))['record'])"
}
done_training || $PY -m training.train --suite libero_long --config objects --data "$DEMOS,$DART" --threads 2 --out "$CK" $resume
$PY -m bench.run --suite libero_long --methods "ar@$CK" --episodes 50 --workers 2 --resume \
  --out results/libero_long/teacher_objects_ar
