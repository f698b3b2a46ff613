"""experiments/gpu_check.sh (issue 48's GPU check) runs end to end in its CPU dry run: every step exits 0 and the
summary holds a row per model; a bad argument is refused with what is valid. (The GPU run itself needs a GPU.)"""
import os
import subprocess
import sys

import pytest

from tests.conftest import importorskip_extra

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(*args, tmp_path):
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    return subprocess.run(["bash", os.path.join(ROOT, "experiments", "gpu_check.sh"), *args], capture_output=True,
                          text=True, env=env, cwd=tmp_path, timeout=900)


@pytest.mark.slow
def test_the_dry_run_finishes_with_its_summary(tmp_path):
    importorskip_extra("transformers")
    out = tmp_path / "gpu_check"
    proc = run("--device", "cpu", "--out", str(out), tmp_path=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    commands = (out / "commands.txt").read_text().splitlines()
    assert commands and all("exit 0" in line for line in commands if not line.startswith("gpu_tests")), commands
    summary = (out / "summary.md").read_text()
    assert "| llama_tiny |" in summary and "| llava_tiny |" in summary
    # float32: no token differs, AR from generate (where the model has one) nor Jacobi from AR, for every family
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in (out / "exactness.md").read_text().splitlines()
            if "| float32 |" in ln]
    assert {r[0] for r in rows} == {"ours", "llama", "llava"} and len(rows) == 6
    assert all(r[6] in ("-",) or r[6].startswith("0 (") for r in rows) and all(r[7].startswith("0 (") for r in rows)


def test_bad_arguments_are_refused_with_what_is_valid(tmp_path):
    proc = run("--device", "tpu", tmp_path=tmp_path)
    assert proc.returncode == 2 and "valid: cuda, cpu" in proc.stderr
    proc = run("--colour", "red", tmp_path=tmp_path)
    assert proc.returncode == 2 and "valid: --device cuda|cpu, --out DIR" in proc.stderr
