#!/usr/bin/env bash
# The AR-weight sweep below the seed's w = 1 (the lever that moves Jacobi iterations most here): students distilled
# from the same teacher and the same Jacobi trajectories (every training observation) with w = 0.1, 0.03, 0.01 on
# one budget (2,500 steps, 2 threads, about 7.5 min each), then their Jacobi decoding beside teacher AR and Jacobi on
# the same evaluation episodes, and the table (bench.report.ablation). Every step resumes if interrupted.
# Usage: experiments/w_sweep.sh metaworld   (about 30 min on 2 CPU cores)
set -euo pipefail
SUITE=${1:-metaworld}
EPISODES=${EPISODES:-20}
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl}
OUT=runs/w_sweep/$SUITE
TRAJ=runs/distill/$SUITE/trajectories_every1.h5
WS=(0.1 0.03 0.01)
[ -f "$TRAJ" ] || $PY -m training.distill --suite "$SUITE" --stage trajectories --every 1 --traj "$TRAJ" --threads 2
methods=('ar@teacher' 'jacobi@teacher')
for w in "${WS[@]}"; do
  name=w$w
  methods+=("jacobi@$OUT/$name")
  [ -f "$OUT/$name/config.json" ] && continue
  resume=""; [ -f "runs/distill/$SUITE/${name}_state.pt" ] && resume=--resume
  $PY -m training.distill --suite "$SUITE" --stage train --every 1 --steps 2500 --w "$w" --threads 2 --traj "$TRAJ" \
    --out "$OUT/$name" $resume
done
$PY -m bench.run --suite "$SUITE" --episodes "$EPISODES" --workers 2 --out "results/$SUITE/w_sweep" --resume \
  --methods "${methods[@]}"
$PY -m bench.report.ablation --suite "$SUITE" --run "results/$SUITE/w_sweep" --out "results/$SUITE/w_sweep/w_sweep.md" \
  --students $(for w in "${WS[@]}"; do echo "$OUT/w$w"; done)
