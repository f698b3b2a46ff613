"""The harness: policy interface, runner, metrics, tables, traces, plots and the CLI (`python -m bench.run`)."""
