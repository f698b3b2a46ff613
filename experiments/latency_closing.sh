#!/usr/bin/env bash
# Issue 46's latency sweeps, one after another (deterministic: latency profiles, not wall time): Meta-World at the
# OpenVLA-7B H100 profile x 0 / 0.25 / 0.5 / 1 / 2 and at the RTX 4090 and CPU profiles, LIBERO-Long-like at the
# H100 profile x 0 / 0.5 / 1 (3 states per task). About 15 + 15 + 20 min on 2 cores (AMD EPYC, 2026-12-24).
# The report of each: runs/latency/<name>/latency.md, .csv, .png (committed copies under results/<suite>/).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=egl
PY=.venv/bin/python
MW_METHODS=(ar@teacher "jacobi(init=prev)@teacher" "speculative(draft=prev)@teacher" "ceed(sigma=1)@student" "one_forward(sigma=1)@student_fused" parallel@diffusion "mask_predict(steps=2)@diffusion")
$PY -m bench.tools.latency_sweep --suite metaworld --methods "${MW_METHODS[@]}" --profiles openvla-7b-h100 --scales 0 0.25 0.5 1 2 --execution async --episodes 10 --first-episode 200 --workers 2 --out runs/latency/metaworld_h100
$PY -m bench.tools.latency_sweep --suite metaworld --methods "${MW_METHODS[@]}" --profiles openvla-7b-rtx4090 openvla-7b-rtx4090-users cpu-epyc2-metaworld --scales 0 1 --execution async --episodes 10 --first-episode 200 --workers 2 --out runs/latency/metaworld_profiles
$PY -m bench.tools.latency_sweep --suite libero_long --methods "${MW_METHODS[@]}" --profiles openvla-7b-h100 --scales 0 0.5 1 --execution async --episodes 3 --first-episode 30 --workers 2 --out runs/latency/libero_long_h100
echo ALL DONE
