#!/usr/bin/env bash
# The one-command GPU check (issue 48), about 5 minutes on one H100 (at most 8):
#   1. exactness on CUDA in float32 and bfloat16, counted (bench.tools.hf_check): our transformer, the Llama adapter
#      (models/hf.py) and a VLM family (models/hf_vlm.py, llava): AR against generate, Jacobi against AR, batch 1 and 8;
#      and the GPU tests that assert it (AR == generate in float32 for the Llama adapter, llava and qwen2_vl);
#   2. bench.tools.micro in bfloat16 (every timed call between CUDA synchronisations) on a Llama at TinyLlama-1.1B's
#      shape and on a VLM at OpenVLA-7B's shape (llava: Llama 2 7B + a ViT-L/14, 256 image tokens), random weights;
#   3. summary.md: per model AR tok/s, the ideal one-pass ceiling (n-1) t_1 / t_(n-1), and the measured speedups of
#      early exit at sigma = 1 (prefill + one block: DESIGN.md's one-pass ceiling) and of the fused one_forward.
# Every figure lands in one folder (default runs/gpu_check_<device>/), with the command lines and timings.
#
#   bash experiments/gpu_check.sh [--device cuda|cpu] [--out DIR]    (from the repository root or anywhere; PYTHON=... picks python)
#
# --device cpu is the dry run: the same steps at tiny sizes and small counts on the CPU (a few minutes on 2 cores), to
# show that every piece runs end to end where no GPU is at hand. Needs torch (with CUDA for the real run) and
# transformers; nothing is downloaded (every model is built from a config).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
DEVICE=cuda
OUT=""
while [ $# -gt 0 ]; do
  if [ $# -lt 2 ] && [ "$1" != "${1#--}" ]; then
    echo "error: $1 needs a value — valid: --device cuda|cpu, --out DIR" >&2; exit 2
  fi
  case "$1" in
    --device) DEVICE=${2:-}; shift 2 ;;
    --out) OUT=${2:-}; shift 2 ;;
    *) echo "error: unknown argument '$1' — valid: --device cuda|cpu, --out DIR" >&2; exit 2 ;;
  esac
done
case "$DEVICE" in
  cuda)  # the real check: the sizes users run, enough calls for medians
    SIZE_1B=1b; SIZE_VLA=openvla; DTYPE=bfloat16; PREFIXES=64
    MICRO=(--prefixes 5 --repeats 2 --warmup 2 --block-repeats 10) ;;
  cpu)   # the dry run: the same commands, tiny models, few calls
    SIZE_1B=tiny; SIZE_VLA=tiny; DTYPE=float32; PREFIXES=8
    MICRO=(--prefixes 1 --repeats 1 --warmup 1 --block-repeats 2) ;;
  *) echo "error: --device '$DEVICE' is unknown — valid: cuda, cpu (the dry run)" >&2; exit 2 ;;
esac
if [ "$DEVICE" = cuda ] && ! "$PY" -c "import torch, sys; sys.exit(not torch.cuda.is_available())"; then
  echo "error: --device cuda: $("$PY" -c 'import torch; print("torch", torch.__version__)') sees no CUDA device here" \
       "— valid: a machine with one, or --device cpu (the dry run)" >&2
  exit 2
fi
OUT=${OUT:-runs/gpu_check_$DEVICE}
mkdir -p "$OUT"
: > "$OUT/commands.txt"

step() {  # step NAME COMMAND...: run it, its output into NAME.md, its command line, wall time and exit status into
          # commands.txt; returns the command's status
  local name=$1; shift
  local t0=$SECONDS rc=0
  echo "== $name: $*"
  "$@" > "$OUT/$name.md" || rc=$?
  echo "$name ($((SECONDS - t0)) s, exit $rc): $*" >> "$OUT/commands.txt"
  return $rc
}

METHODS=ar,jacobi,early_exit:sigma=1,one_forward:sigma=1
step exactness "$PY" -m bench.tools.hf_check --families ours,llama --vlm-families llava --dtypes float32,bfloat16 \
  --batches 1,8 --prefixes "$PREFIXES" --action-spaces bins --device "$DEVICE"
if "$PY" -c "import pytest" 2> /dev/null; then   # the asserted GPU tests (they skip, saying why, without CUDA)
  step gpu_tests "$PY" -m pytest -q -rs tests/models/test_hf.py tests/models/test_hf_vlm.py -k on_gpu \
    || echo "gpu_tests FAILED: see $OUT/gpu_tests.md (the timings below still run)" >&2
fi
step "micro_llama_$SIZE_1B" "$PY" -m bench.tools.micro --hf llama --size "$SIZE_1B" --device "$DEVICE" \
  --dtype "$DTYPE" --methods "$METHODS" "${MICRO[@]}" --out "$OUT/micro_llama_$SIZE_1B"
step "micro_llava_$SIZE_VLA" "$PY" -m bench.tools.micro --hf-vlm llava --size "$SIZE_VLA" --device "$DEVICE" \
  --dtype "$DTYPE" --methods "$METHODS" "${MICRO[@]}" --out "$OUT/micro_llava_$SIZE_VLA"

"$PY" - "$OUT" "micro_llama_$SIZE_1B" "micro_llava_$SIZE_VLA" <<'EOF' > "$OUT/summary.md"
import json, sys
from pathlib import Path
out, runs = Path(sys.argv[1]), sys.argv[2:]
print("| model | parameters | device, dtype | AR tok/s | ideal one-pass ceiling | early_exit sigma=1 vs AR | "
      "one_forward sigma=1 (fused) vs AR |\n|---|---|---|---|---|---|---|")
for run in runs:
    m = json.loads((out / run / "micro.json").read_text())
    rows, b, n = {r["method"]: r for r in m["methods"]}, m["block_costs_s"], m["n"]
    print(f"| {run.removeprefix('micro_')} | {m['params'] / 1e6:,.1f} M | {m['environment']['device']}, "
          f"{m['config']['dtype']} | {rows['ar']['tok_s_median']:.0f} | {(n - 1) * b[0] / b[n - 2]:.2f}x | "
          f"{rows['early_exit:sigma=1']['speedup']:.2f}x | {rows['one_forward:sigma=1']['speedup']:.2f}x |")
print("\nRandom weights. ideal = (n-1) t_1 / t_(n-1) from the block costs; the two speedups are measured tok/s "
      "(prefill included) against AR in the same run. Exactness counts: exactness.md; commands and wall times: "
      "commands.txt; each model's whole table: its micro.md.")
EOF
echo "summary ($SECONDS s in all): $OUT/summary.md"
cat "$OUT/summary.md"
