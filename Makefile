# vla-decode-bench. `make bench` and `make test` set everything up on a fresh clone (CPU only, no downloads at run time).
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
SUITE   ?= metaworld
EPISODES ?= 10
WORKERS ?= 0
MODEL   ?=
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup test bench reference bench-decoders bench-regress baseline gpu-check clean

$(BIN)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned to the CPU build: a plain `torch` requirement would pull a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	# hf: transformers for models/hf.py and its tests (about 30 s and 130 MB more; without it those tests skip);
	# ray: --executor ray and its tests on a local cluster (about 70 MB more; without it those tests skip)
	$(BIN)/pip install -q -e '.[test,hf,ray]'
	touch $@

setup: $(BIN)/.installed

# one pytest process per core (pytest-xdist); --dist loadfile keeps a module's tests, and its module-scoped runs, together
test: setup
	$(BIN)/python -m pytest -q -n auto --dist loadfile

# The comparison table: every decoder on every task of $(SUITE), same episodes for every method, into a new folder
# runs/$(SUITE)/<date>_bench (ignored by git, so a clone stays clean; OUT=DIR [RESUME=1] to choose or complete one).
# MODEL swaps the teacher; the student rows join beside the teacher the student was distilled from.
# `make reference` rewrites the committed references instead (results/$(SUITE)/bench and results/micro).
bench: setup
	$(BIN)/python -m bench.run --suite $(SUITE) --preset bench --episodes $(EPISODES) --workers $(WORKERS) \
		$(if $(MODEL),--model $(MODEL)) $(if $(OUT),--out $(OUT)) $(if $(RESUME),--resume)

reference: setup
	rm -rf results/$(SUITE)/bench
	$(BIN)/python -m bench.run --suite $(SUITE) --preset bench --episodes $(EPISODES) --workers $(WORKERS) \
		--out results/$(SUITE)/bench
	$(BIN)/python -m bench.tools.micro --size 3m --chunk 4 --action-dim 7 --out results/micro
	git --no-pager diff --stat -- results/$(SUITE)/bench results/micro || true

bench-decoders: setup
	$(BIN)/python -m bench.tools.micro --size 3m --chunk 4 --action-dim 7 --out runs/micro

# Speed-ratio gate: wall-clock speedups vs AR, side by side in one process, against results/regress/baseline.json
bench-regress: setup
	$(BIN)/python -m bench.tools.regress check --tolerance 0.15

# Regenerate the baseline (deterministic counts + one side-by-side wall-clock run); review it with `git diff`
baseline: setup
	$(BIN)/python -m bench.tools.regress baseline
	git --no-pager diff --stat -- results/regress/baseline.json || true

clean:
	rm -rf runs .pytest_cache

# issue 48's one-command GPU check (experiments/gpu_check.sh): CUDA exactness, bench.micro at 1 B and the OpenVLA shape in
# bfloat16, the one-pass ceiling and sigma = 1 / fused speedups, into runs/gpu_check_cuda/. DEVICE=cpu: its dry run.
gpu-check: setup
	PYTHON=$(BIN)/python bash experiments/gpu_check.sh --device $(or $(DEVICE),cuda)

