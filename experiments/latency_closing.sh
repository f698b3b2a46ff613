#!/usr/bin/env bash
# the closing's latency sweeps, one after another (deterministic: latency profiles, not wall time)
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=egl
PY=.venv/bin/python
MW_METHODS=(ar@teacher "jacobi(init=prev)@teacher" "speculative(draft=prev)@teacher" "ceed(sigma=1)@student" "one_forward(sigma=1)@student_fused" parallel@diffusion "mask_predict(steps=2)@diffusion")
$PY -m bench.tools.latency_sweep --suite metaworld --methods "${MW_METHODS[@]}" --profiles openvla-7b-h100 --scales 0 0.25 0.5 1 2 --execution async --episodes 10 --first-episode 200 --workers 2 --out runs/latency/metaworld_h100
$PY -m bench.tools.latency_sweep --suite metaworld --methods "${MW_METHODS[@]}" --profiles openvla-7b-rtx4090 openvla-7b-rtx4090-users cpu-epyc2-metaworld --scales 0 1 --execution async --episodes 10 --first-episode 200 --workers 2 --out runs/latency/metaworld_profiles
$PY -m bench.tools.latency_sweep --suite libero_long --methods "${MW_METHODS[@]}" --profiles openvla-7b-h100 --scales 0 0.5 1 2 --execution async --episodes 3 --first-episode 30 --workers 2 --out runs/latency/libero_long_h100
$PY -m bench.tools.latency_sweep --suite libero_long --methods "${MW_METHODS[@]}" --profiles openvla-7b-rtx4090 openvla-7b-rtx4090-users cpu-epyc2-libero_long --scales 0 1 --execution async --episodes 3 --first-episode 30 --workers 2 --out runs/latency/libero_long_profiles
echo ALL DONE
